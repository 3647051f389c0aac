"""What a `--model` reference names: the one rule every command follows.

In this order: 'default' (the shipped model), an existing checkpoint folder or model.json, a preset
name (only where a shape without weights will do: sizes, layer lists; it is built on the meta device),
a model name recorded in the registry (the caller passes the registry's name -> checkpoint path map,
so this module never reads the registry).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from mbq.errors import ConfigError, UnknownNameError
from mbq.model.checkpoint import SHIPPED_MODELS, build_model, load_model, shipped_model_path
from mbq.model.config import PRESETS
from mbq.model.world import WorldModelNet


@dataclass(frozen=True, eq=False)
class ModelChoice:
    """A resolved model reference.

    model: the network (on the meta device for a preset); name: what the registry records it as;
    path: its checkpoint folder (None for a preset); label: how to show it.
    """

    model: WorldModelNet
    name: str
    path: str | None
    label: str

    @property
    def is_preset(self) -> bool:
        return self.path is None


def resolve_model_ref(
    ref: str,
    known: Mapping[str, str] | Callable[[], Mapping[str, str]] = (lambda: {}),
    *,
    allow_preset: bool = False,
    hint: str = "or a checkpoint folder / model.json written by `mbq train`",
    hashes: Mapping[str, tuple[str, str]] | Callable[[], Mapping[str, tuple[str, str]]] = (lambda: {}),
) -> ModelChoice:
    """Load the model `ref` names (module docstring for the order).

    known: recorded model name -> checkpoint path, or a function returning it (called only when the
    reference is none of the others, so a registry is opened only when needed). allow_preset: accept a
    preset name (meta device, no weights); otherwise a preset name is refused with what to give instead.
    Unknown references raise UnknownNameError listing the valid names.
    """
    if ref in SHIPPED_MODELS:  # 'default' (the Wall's), 'pusht': mbq/assets/<name>
        return ModelChoice(load_model(ref), ref, str(shipped_model_path(ref)), ref)
    if Path(ref).exists():
        path = Path(ref).resolve()
        folder = path.parent if path.is_file() else path  # a checkpoint folder, or its model.json
        return ModelChoice(load_model(path), folder.name, str(folder), ref)
    if allow_preset and ref in PRESETS:
        return ModelChoice(build_model(ref, device="meta"), ref, None, f"preset {ref} (meta device, no weights)")
    paths = dict(known() if callable(known) else known)
    if ref in paths:
        return ModelChoice(load_model(paths[ref]), ref, paths[ref], ref)
    from mbq.records import is_hash_prefix

    by_hash = dict(hashes() if callable(hashes) else hashes)
    hits = [(h, np) for h, np in by_hash.items() if is_hash_prefix(ref, h)]
    if len(hits) == 1:
        name, path = hits[0][1]
        return ModelChoice(load_model(path), name, path, f"{name} ({hits[0][0][:12]})")
    if len(hits) > 1:
        raise UnknownNameError("model", ref, [f"{n} ({h[:12]})" for h, (n, _) in hits],
                               "the hash prefix names several models; give more of it")
    if ref in PRESETS:
        raise ConfigError(
            f"preset {ref!r} has a shape but no weights, so it cannot be used here; give a checkpoint "
            f"(or 'default'), or use --list-layers / 'mbq variants show VARIANT --model {ref}' for sizes"
        )
    # each name once: a registry records the shipped models under their own names too
    valid = list(dict.fromkeys([*sorted(SHIPPED_MODELS), *sorted(paths), *(sorted(PRESETS) if allow_preset else [])]))
    raise UnknownNameError("model", ref, valid, hint)
