"""Registry <-> sensitivity and allocation orchestration (the layer between mbq.quant and the CLI/study).

- `sensitivity_for`: a model's sensitivity under given settings, from the registry when stored
  (key: model weight hash x settings), else measured and stored.
- `write_allocation`: an allocation written as a named custom variant: its bit-map TOML file and a
  registry entry (variant + size on the model), so `mbq plan --variant FILE` plans it like any other.
- Allocation names in study files: `alloc_<objective>_at_<variant>` (objective planning | output)
  allocates under the paper-convention size of `<variant>` on the study's model, e.g.
  `alloc_planning_at_uniform_int4`; `resolve_allocation_name` turns one into a bit-map file.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

from mbq.errors import ConfigError

def _study_settings() -> Any:
    from mbq.quant.sensitivity import SensitivitySettings  # noqa: PLC0415

    return SensitivitySettings(bits=(2, 3, 4, 6, 8, 16), units="block")


ALLOC_NAME_RE = re.compile(r"^alloc_(?P<objective>planning|output)_at_(?P<target>[A-Za-z0-9_]+)$")


def sensitivity_key(weight_hash: str, settings: Any) -> str:
    """The registry key of a measurement: sha256 of the model weight hash and the settings."""
    doc = {"model": weight_hash, "settings": settings.to_dict(), "format": 1}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def model_weight_hash(model: Any) -> str:
    info = getattr(model, "info", None) or {}
    if info.get("weight_hash"):
        return info["weight_hash"]
    from mbq.model import weight_hash  # noqa: PLC0415

    return weight_hash(model.state_dict())


def sensitivity_for(reg: Any, model: Any, model_name: str, model_path: str | None, settings: Any, *,
                    progress: Callable[[int, int, str], None] | None = None) -> tuple[Any, bool]:
    """(SensitivityResult, True if it was read from the registry). reg may be None (measure only)."""
    from mbq.quant.sensitivity import measure_sensitivity, result_from_dict  # noqa: PLC0415

    whash = model_weight_hash(model)
    key = sensitivity_key(whash, settings)
    if reg is not None:
        stored = reg.find_sensitivity(key)
        if stored is not None:
            return result_from_dict(stored), True
    res = measure_sensitivity(model, settings, progress=progress)
    if reg is not None:
        info = getattr(model, "info", None) or {}
        mid = reg.upsert_model(model_name, whash, model_path, info.get("config"))
        reg.store_sensitivity(mid, key, settings.to_dict(), res.to_dict(), res.seconds)
    return res, False


def register_variant(reg: Any, model: Any, model_name: str, model_path: str | None, rv: Any) -> int:
    """Record a resolved variant and its size on the model; returns the variant id."""
    from mbq.quant import size_report  # noqa: PLC0415

    whash = model_weight_hash(model)
    info = getattr(model, "info", None) or {}
    mid = reg.upsert_model(model_name, whash, model_path, info.get("config"))
    vid = reg.upsert_variant(rv.content_hash, rv.name, bitmap=dict(rv.bitmap), method=rv.method,
                             options=dict(rv.options), family=rv.family, encoder_bits=rv.encoder_bits,
                             predictor_bits=rv.predictor_bits, config=rv.to_dict())
    rep = size_report(model, rv)
    reg.set_variant_size(vid, mid, size_mib=rep.total_mib, groups={g: rep.mib(g) for g in rep.groups})
    return vid


def write_allocation(folder: Path, model: Any, alloc: Any, name: str, method: str = "rtn",
                     method_options: dict | None = None) -> tuple[Any, Path]:
    """Write the allocation's bit-map file `<folder>/<name>.toml`; returns (ResolvedVariant, path)."""
    from mbq.quant.allocate import allocation_variant  # noqa: PLC0415

    rv, text = allocation_variant(model, alloc, name, method, method_options)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return replace(rv, source=str(path), content_hash=""), path


def resolve_allocation_name(name: str, model: Any, reg: Any, folder: Path, *, model_name: str = "default",
                            model_path: str | None = None, settings: Any = None,
                            progress: Callable[[int, int, str], None] | None = None) -> Path:
    """The bit-map file of a study's `alloc_<objective>_at_<variant>` name (see the module docstring)."""
    from mbq.quant import resolve_variant, size_report  # noqa: PLC0415
    from mbq.quant.allocate import allocate  # noqa: PLC0415
    from mbq.quant.sensitivity import SensitivitySettings  # noqa: PLC0415

    m = ALLOC_NAME_RE.match(name)
    if not m:
        raise ConfigError(f"{name!r} is not an allocation name (alloc_planning_at_<variant> or alloc_output_at_<variant>)")
    target = resolve_variant(m.group("target"), model)
    budget = size_report(model, target).paper_bytes
    settings = settings or _study_settings()
    sens, _ = sensitivity_for(reg, model, model_name, model_path, settings, progress=progress)
    alloc = allocate(model, sens, size_bytes=budget, objective=m.group("objective"), widths=settings.bits)
    _, path = write_allocation(folder, model, alloc, name)
    return path
