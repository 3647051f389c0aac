"""Module groups of a world model, resolved from module names.

The study quantizes only the Linear layers of the visual encoder and of the predictor; everything
else (proprio/action Conv1d encoders, the decoder, embeddings, norms, buffers) stays at full precision
but counts toward the model size. Groups come from the top-level submodule name, so any model with
the `WorldModelNet` layout (or a synthetic stand-in with the same names) works.
"""

from __future__ import annotations

import re

from torch import nn

# Top-level name prefix -> group. Order is the display order of size tables.
GROUP_PREFIXES: dict[str, str] = {
    "encoder": "encoder",
    "predictor": "predictor",
    "proprio_encoder": "proprio",
    "action_encoder": "action",
    "decoder": "decoder",
}
GROUPS: tuple[str, ...] = ("encoder", "predictor", "proprio", "action", "decoder", "other")
# Only Linear layers in these groups are ever quantized.
QUANT_GROUPS: tuple[str, ...] = ("encoder", "predictor")

_BLOCK_RE = re.compile(r"^encoder\.blocks\.(\d+)\.")


def group_of(name: str) -> str:
    """Group of a module or tensor name ('encoder.blocks.3.attn.qkv.weight' -> 'encoder')."""
    head = name.split(".", 1)[0]
    return GROUP_PREFIXES.get(head, "other")


def encoder_block_of(name: str) -> int | None:
    """Encoder block index of a module name ('encoder.blocks.7.mlp.fc1' -> 7), else None."""
    m = _BLOCK_RE.match(name + ".")
    return int(m.group(1)) if m else None


def quantizable_linears(model: nn.Module) -> dict[str, nn.Linear]:
    """Every nn.Linear of the encoder and predictor groups, by module name, in module order.

    Works on meta-device models (only names and shapes are read).
    """
    return {
        name: mod
        for name, mod in model.named_modules()
        if isinstance(mod, nn.Linear) and group_of(name) in QUANT_GROUPS
    }


def all_linears(model: nn.Module) -> dict[str, nn.Linear]:
    """Every nn.Linear of the model by module name (including ones that are never quantized)."""
    return {name: mod for name, mod in model.named_modules() if isinstance(mod, nn.Linear)}


def n_encoder_blocks(model: nn.Module) -> int:
    """Number of encoder blocks: len(model.encoder.blocks) when present, else inferred from names."""
    enc = getattr(model, "encoder", None)
    blocks = getattr(enc, "blocks", None) if enc is not None else None
    if isinstance(blocks, (nn.ModuleList, nn.Sequential)):
        return len(blocks)
    idx = [encoder_block_of(n) for n, _ in model.named_modules()]
    idx = [i for i in idx if i is not None]
    return max(idx) + 1 if idx else 0
