"""What a world model's parts do, measured on the task's own frames (pure: torch and numpy only).

- `block_share`: how much of the encoder's output its blocks make. The encoder's residual stream
  before the final norm is h = e + r: e the embedding path (patch embedding + position embedding),
  r the sum of what the blocks add. The share is sum ||r|| / (sum ||e|| + sum ||r||) over the patch
  tokens of the frames (0: the blocks add nothing; 0.5: as much as the embedding path). Also the
  output displacement ||norm(h) - norm(e)|| / ||norm(h)||: how far the output moves if the blocks
  were skipped.
- `rtn_errors`: per module group, the relative error that round-to-nearest quantization of that
  group alone (the study's RTN, per output channel, symmetric) causes at each width: in the visual
  latents the encoder makes, and in the predictor's 1-step and k-step open-loop predictions from the
  same (full-precision) latents and actions.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

BITS = (8, 6, 4, 3, 2)


@dataclass(frozen=True)
class BlockShare:
    """The encoder's block share (see the module docstring), its output displacement, frames used."""

    share: float
    displacement: float
    embed_norm: float  # mean ||e|| per patch token
    blocks_norm: float  # mean ||r|| per patch token
    frames: int


@dataclass(frozen=True)
class Inspection:
    """Everything `inspect_model` measures; errors are relative (0.01 = 1 %), by group then width."""

    block_share: BlockShare
    bits: tuple[int, ...]
    encoder_latent: dict[int, float]  # encoder quantized: visual latents
    encoder_rollout: dict[int, float]  # encoder quantized: the predictor's k-step prediction from them
    predictor_1step: dict[int, float]  # predictor quantized: 1-step prediction
    predictor_kstep: dict[int, float]  # predictor quantized: k-step open-loop prediction
    k: int
    weight_hash: str = ""
    name: str = ""
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        for key in ("encoder_latent", "encoder_rollout", "predictor_1step", "predictor_kstep"):
            d[key] = {str(b): v for b, v in d[key].items()}
        return d


@torch.no_grad()
def block_share(encoder: nn.Module, x: torch.Tensor, batch: int = 512) -> BlockShare:
    """The block share of a DinoViT-shaped encoder on x (N, 3, H, W), already preprocessed."""
    se = sr = disp_num = out_den = 0.0
    for lo in range(0, len(x), batch):
        xb = x[lo : lo + batch]
        B, _, H, W = xb.shape
        tok = encoder.patch_embed(xb)
        tok = torch.cat([encoder.cls_token.expand(B, -1, -1), tok], dim=1)
        e = tok + encoder.pos_embedding(H // encoder.patch_size, W // encoder.patch_size)
        h = e
        for blk in encoder.blocks:
            h = blk(h)
        e, h = e[:, 1:], h[:, 1:]
        r = h - e
        se += float(e.norm(dim=-1).sum())
        sr += float(r.norm(dim=-1).sum())
        out, out_e = encoder.norm(h), encoder.norm(e)
        disp_num += float((out - out_e).square().sum())
        out_den += float(out.square().sum())
    n_tok = len(x) * (x.shape[-1] // encoder.patch_size) ** 2
    return BlockShare(
        share=sr / (se + sr), displacement=(disp_num / out_den) ** 0.5, embed_norm=se / n_tok,
        blocks_norm=sr / n_tok, frames=len(x),
    )


def _rtn_copy(model: nn.Module, group: str, bits: int) -> nn.Module:
    """A copy of `model` whose `group` Linear weights went through the study's RTN at `bits`."""
    from mbq.quant.groups import quantizable_linears
    from mbq.quant.methods import dequantize, get_method

    out = copy.deepcopy(model)
    rtn = get_method("rtn")
    for name, lin in quantizable_linears(out).items():
        if name.split(".", 1)[0] == group:
            qw = rtn.quantize(lin.weight.detach(), bits, {})
            lin.weight.data.copy_(dequantize(qw).to(lin.weight.dtype))
    return out


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """||a - b|| / ||b|| over everything."""
    return float((a - b).norm() / b.norm())


@torch.no_grad()
def inspect_model(
    model: nn.Module, images: torch.Tensor, proprio: torch.Tensor, actions: torch.Tensor,
    bits: tuple[int, ...] = BITS,
) -> Inspection:
    """Measure a WorldModelNet on task trajectories.

    images: (N, T, H, W, 3) uint8 frames of N trajectories; proprio (N, T, 2) raw; actions
    (N, k * frameskip, 2) raw env actions from each trajectory's first frame (k model steps).
    The block share uses every frame; the latent errors use the first frames as starts.
    """
    model.eval()
    N, T = images.shape[:2]
    frames = images.reshape(N * T, *images.shape[2:])
    share = block_share(model.encoder, model.preprocess(frames))
    acts = model.normalize_actions(actions.float())
    k = acts.shape[1]
    z0 = model.encode(images[:, 0], proprio[:, 0].float())
    ref = model.rollout(z0, acts)
    enc_lat, enc_roll, p1, pk = {}, {}, {}, {}
    for b in bits:
        qe = _rtn_copy(model, "encoder", b)
        zq = qe.encode(images[:, 0], proprio[:, 0].float())
        enc_lat[b] = _rel(zq.visual, z0.visual)
        enc_roll[b] = _rel(qe.rollout(zq, acts).visual[:, -1], ref.visual[:, -1])
        qp = _rtn_copy(model, "predictor", b)
        out = qp.rollout(z0, acts)
        p1[b] = _rel(out.visual[:, 1], ref.visual[:, 1])
        pk[b] = _rel(out.visual[:, -1], ref.visual[:, -1])
    info = getattr(model, "info", {}) or {}
    return Inspection(
        block_share=share, bits=tuple(bits), encoder_latent=enc_lat, encoder_rollout=enc_roll,
        predictor_1step=p1, predictor_kstep=pk, k=k, weight_hash=str(info.get("weight_hash", "")),
        name=str(info.get("name", getattr(model.config, "name", ""))),
    )


def task_trajectories(img_size: int, n: int = 64, steps: int = 5, frameskip: int = 5, seed: int = 16,
                      task: str = "wall"):
    """(images (n, T, S, S, 3) uint8, proprio (n, T, Dp), actions (n, steps * frameskip, 2)) torch
    tensors, for `inspect_model`: random walks of mbq.env.data in the task's layout (seeded), or for
    task "pusht" mbq.env.pusht_data's random and scripted-pushing trajectories (Dp = 4)."""
    if task == "pusht":
        from mbq.env.pusht_data import generate_dataset as pusht_dataset

        ds = pusht_dataset(episodes=n, length=steps * frameskip, seed=seed, img_size=img_size)
        return (
            torch.from_numpy(np.ascontiguousarray(ds.visual)), torch.from_numpy(ds.proprio).float(),
            torch.from_numpy(ds.actions.astype(np.float32)),
        )
    from mbq.env.data import generate_dataset

    ds = generate_dataset(episodes=n, length=steps * frameskip, seed=seed, img_size=img_size, door_share=0.4)
    return (
        torch.from_numpy(np.ascontiguousarray(ds.visual)), torch.from_numpy(ds.proprio).float(),
        torch.from_numpy(ds.actions.astype(np.float32)),
    )


__all__ = ["BITS", "BlockShare", "Inspection", "block_share", "inspect_model", "task_trajectories"]
