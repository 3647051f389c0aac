"""Packed artifacts: a folder with `weights.safetensors` and `variant.json`.

weights.safetensors holds, for every Linear at 2..8 bits, `<layer>.weight:codes` (uint8, the codes
bit-packed tightly by `pack.py`, row-major over (O, I)), `<layer>.weight:scales` (float32 (O, G)) and,
for asymmetric variants, `<layer>.weight:zeros` (uint8, zero points packed at the same width); every
other state-dict tensor is stored once (a tensor shared by several names is stored under its first
name, the others are listed as aliases) at its storage width: float16 where the variant says 16
(all floats under `fp16`), else unchanged. variant.json holds the resolved variant, the per-layer
shapes, the aliases, the paper-convention sizes and the sha256 of the weights file, which
`load_artifact` verifies before reading anything (IntegrityError on a tampered or truncated file).
Loading never unpickles.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from mbq.errors import ConfigError, IntegrityError, InputError
from mbq.quant.apply import _check_layers, act_params_of, fake_quant_copy, finalize, float_width, quantize_with_overrides
from mbq.quant.methods import QuantizedWeight, apply_affine, get_method, n_groups, qmax_of
from mbq.quant.pack import pack_codes, unpack_codes, unpack_levels
from mbq.quant.size import SizeReport, size_report
from mbq.quant.variants import ResolvedVariant

WEIGHTS_FILE = "weights.safetensors"
JSON_FILE = "variant.json"
ARTIFACT_FORMAT = "mbq.artifact"
ARTIFACT_VERSION = 1


@dataclass(frozen=True)
class ArtifactInfo:
    """A written artifact. disk_bytes = weights file + JSON file; sha256 = of the weights file."""

    folder: Path
    weights_path: Path
    json_path: Path
    weights_bytes: int
    disk_bytes: int
    sha256: str
    sizes: SizeReport


def _dtype_name(dt: torch.dtype) -> str:
    return str(dt).removeprefix("torch.")


def _to_numpy_u8(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().contiguous().numpy().astype(np.uint8, copy=False)


@torch.no_grad()
def write_artifact(
    model: nn.Module,
    resolved: ResolvedVariant,
    folder: Path,
    *,
    extra_meta: dict[str, Any] | None = None,
    calib: Any = None,
) -> ArtifactInfo:
    """Quantize `model` under `resolved` and write the packed artifact into `folder` (created).

    model: real-device nn.Module. extra_meta: JSON-able facts to record (e.g. the model's weight hash).
    calib: per-layer calibration data for calibrated methods (see `quantize_layers`).
    """
    folder = Path(folder)
    qweights, overrides = quantize_with_overrides(model, resolved, calib)
    tensors: dict[str, torch.Tensor] = {}
    layers: dict[str, dict[str, Any]] = {}
    for name, qw in qweights.items():
        key = f"{name}.weight"
        tensors[f"{key}:codes"] = torch.from_numpy(pack_codes(_to_numpy_u8(qw.codes), qw.bits))
        tensors[f"{key}:scales"] = qw.scales.to(device="cpu", dtype=torch.float32).contiguous()
        if qw.zeros is not None:
            tensors[f"{key}:zeros"] = torch.from_numpy(pack_codes(_to_numpy_u8(qw.zeros), qw.bits))
        layers[name] = {"shape": list(qw.shape), "bits": qw.bits, "group_size": qw.group_size,
                        "symmetric": qw.symmetric}
    quantized = {f"{n}.weight" for n in qweights}
    first_key: dict[int, str] = {}
    aliases: dict[str, str] = {}
    dtypes: dict[str, str] = {}
    for key, t in model.state_dict(keep_vars=True).items():
        if t.is_meta:
            raise ConfigError("cannot write an artifact of a meta-device model; load real weights first")
        if id(t) in first_key:
            aliases[key] = first_key[id(t)]
            continue
        first_key[id(t)] = key
        dtypes[key] = _dtype_name(t.dtype)
        if key in quantized:
            continue
        data = overrides[key] if key in overrides else t.detach()
        if data.is_floating_point() and float_width(key, resolved) == 16:
            data = data.to(torch.float16)
        tensors[key] = data.to("cpu").contiguous().clone()  # the file is written from the CPU whatever the device
    blob = st_save(tensors, metadata={"format": ARTIFACT_FORMAT, "variant_hash": resolved.content_hash})
    sha = hashlib.sha256(blob).hexdigest()
    folder.mkdir(parents=True, exist_ok=True)
    wpath, jpath = folder / WEIGHTS_FILE, folder / JSON_FILE
    tmp = wpath.with_suffix(".tmp")
    tmp.write_bytes(blob)
    tmp.replace(wpath)
    sizes = size_report(model, resolved)
    doc = {
        "format": ARTIFACT_FORMAT,
        "version": ARTIFACT_VERSION,
        "weights_file": WEIGHTS_FILE,
        "weights_sha256": sha,
        "weights_bytes": len(blob),
        "variant": resolved.to_dict(),
        "layers": layers,
        "dtypes": dtypes,
        "aliases": aliases,
        "sizes": sizes.to_dict(),
        "meta": extra_meta or {},
    }
    if resolved.act_bits:
        # the activation ranges (calibrated from the variant's recipe where it has one), so that
        # loading never recalibrates; floats in JSON round-trip exactly
        doc["act_params"] = act_params_of(fake_quant_copy(model, resolved, qweights, overrides), resolved)
    text = json.dumps(doc, indent=1, sort_keys=True)
    jpath.write_text(text, encoding="utf-8")
    disk = len(blob) + len(text.encode())
    sizes = SizeReport(sizes.variant, sizes.content_hash, sizes.groups, disk)
    return ArtifactInfo(folder, wpath, jpath, len(blob), disk, sha, sizes)


def read_artifact_json(folder: Path) -> dict[str, Any]:
    """The artifact's variant.json, checked for format and version."""
    jpath = Path(folder) / JSON_FILE
    try:
        doc = json.loads(jpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{folder} is not an mbq artifact folder ({JSON_FILE} is missing)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise IntegrityError(f"{jpath} is malformed: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != ARTIFACT_FORMAT:
        raise IntegrityError(f"{jpath} is not an mbq artifact description")
    if doc.get("version") != ARTIFACT_VERSION:
        raise IntegrityError(f"{jpath}: artifact version {doc.get('version')!r} is not supported (expected 1)")
    return doc


def _stored_codes(stored: dict[str, torch.Tensor], name: str, spec: dict[str, Any]):
    """(packed codes, scales (O, G), zero points (O, G) or None) of one packed layer, checked."""
    key = f"{name}.weight"
    o, i = (int(x) for x in spec["shape"])
    bits, gs, sym = int(spec["bits"]), spec["group_size"], bool(spec["symmetric"])
    ng = n_groups(i, gs)
    try:
        packed, scales = stored[f"{key}:codes"], stored[f"{key}:scales"]
        zeros = None
        if not sym:
            zeros = torch.from_numpy(unpack_codes(stored[f"{key}:zeros"].numpy(), bits, o * ng)).reshape(o, ng)
    except KeyError as e:
        raise IntegrityError(f"artifact lacks the tensor {e.args[0]!r}") from None
    if tuple(scales.shape) != (o, ng) or scales.dtype != torch.float32:
        raise IntegrityError(f"artifact scales of {name} have shape {tuple(scales.shape)}, dtype {scales.dtype}")
    return packed, scales, zeros


def _load_weight(stored: dict[str, torch.Tensor], name: str, spec: dict[str, Any]) -> torch.Tensor:
    """Dequantized (O, I) float32 weight of one packed layer (same arithmetic as `dequantize`)."""
    packed, scales, zeros = _stored_codes(stored, name, spec)
    o, i = (int(x) for x in spec["shape"])
    bits = int(spec["bits"])
    offset = float(qmax_of(bits)) if zeros is None else 0.0
    levels = torch.from_numpy(unpack_levels(packed.numpy(), bits, o * i, offset).reshape(o, i))
    return apply_affine(levels, scales, zeros, spec["group_size"])


def _load_quantized(stored: dict[str, torch.Tensor], name: str, spec: dict[str, Any]) -> QuantizedWeight:
    """One packed layer as the QuantizedWeight it was written from (codes unpacked, not dequantized)."""
    packed, scales, zeros = _stored_codes(stored, name, spec)
    o, i = (int(x) for x in spec["shape"])
    bits = int(spec["bits"])
    codes = torch.from_numpy(unpack_codes(packed.numpy(), bits, o * i).reshape(o, i))
    return QuantizedWeight(codes, scales, zeros, bits, spec["group_size"])


def _state_tensor(stored: dict[str, torch.Tensor], key: str, t: torch.Tensor, aliases: dict[str, str],
                  layers: dict[str, dict[str, Any]]) -> torch.Tensor:
    """The model's state-dict entry `key` (template tensor t) from the artifact, at t's dtype."""
    if t.is_meta:
        raise ConfigError("load_artifact needs a template model on a real device, not meta")
    src = aliases.get(key, key)
    mod = src.removesuffix(".weight")
    if src.endswith(".weight") and mod in layers:
        w = _load_weight(stored, mod, layers[mod])
    elif src in stored:
        w = stored[src]
    else:
        raise IntegrityError(f"artifact lacks the tensor {src!r} the model needs")
    if tuple(w.shape) != tuple(t.shape):
        raise IntegrityError(f"artifact tensor {key!r} has shape {tuple(w.shape)}, model expects {tuple(t.shape)}")
    if w.dtype == torch.float16 and t.dtype == torch.float32:
        w = torch.from_numpy(w.numpy().astype(np.float32))  # exact; numpy for the reason in apply_affine
    return w.to(t.dtype)


@torch.no_grad()
def load_artifact(folder: Path, model_template: nn.Module) -> nn.Module:
    """Load a packed artifact into a copy of `model_template` (same architecture, real device).

    Returns the dequantized model in eval mode; its weights are bit-identical to
    `apply_variant(model, variant)` of the model the artifact was written from. A method with its
    own run-time layers (w8a8's `build_layer`) gets them built straight from the stored codes, so
    those layers are neither copied from the template nor dequantized.
    Raises IntegrityError if the weights file does not match its recorded sha256.
    """
    folder = Path(folder)
    doc = read_artifact_json(folder)
    wpath = folder / doc.get("weights_file", WEIGHTS_FILE)
    try:
        blob = wpath.read_bytes()
    except FileNotFoundError:
        raise IntegrityError(f"artifact weights file {wpath} is missing") from None
    if hashlib.sha256(blob).hexdigest() != doc.get("weights_sha256"):
        raise IntegrityError(f"{wpath} does not match its recorded sha256 (tampered or truncated); rewrite it")
    try:
        stored = st_load(blob)
    except (SafetensorError, ValueError) as e:
        raise IntegrityError(f"{wpath} is not a valid safetensors file: {e}") from None
    resolved = ResolvedVariant.from_json(doc["variant"])
    _check_layers(model_template, resolved)
    layers: dict[str, dict[str, Any]] = doc["layers"]
    aliases: dict[str, str] = doc.get("aliases", {})
    template_sd = model_template.state_dict()
    runtime = _runtime_layers(resolved, stored, layers, aliases, template_sd)
    sd: dict[str, torch.Tensor] = {}
    for key, t in template_sd.items():
        if key.rpartition(".")[0] not in runtime:
            sd[key] = _state_tensor(stored, key, t, aliases, layers)
    for mod, layer in runtime.items():
        sd.update({f"{mod}.{k}": v for k, v in layer.state_dict().items()})
    modules = dict(model_template.named_modules())
    model = _structural_copy(model_template, {id(modules[m]): layer for m, layer in runtime.items()})
    model.load_state_dict(sd, strict=True, assign=True)
    return finalize(model, resolved, act_params=doc.get("act_params"))


def _runtime_layers(resolved: ResolvedVariant, stored: dict[str, torch.Tensor], layers: dict[str, dict[str, Any]],
                    aliases: dict[str, str], template_sd: dict[str, torch.Tensor]) -> dict[str, nn.Module]:
    """{layer name: run-time module} built by the method's `build_layer` hook from the stored codes.

    Only for layers whose weight and bias no other state-dict name shares (a shared tensor must stay
    one tensor, so such layers take the ordinary path and the method's finalize).
    """
    build = getattr(get_method(resolved.method), "build_layer", None)
    if build is None:
        return {}
    shared = set(aliases) | set(aliases.values())
    out: dict[str, nn.Module] = {}
    for mod, spec in layers.items():
        wkey, bkey = f"{mod}.weight", f"{mod}.bias"
        if wkey in shared or bkey in shared or wkey not in template_sd:
            continue
        bias = _state_tensor(stored, bkey, template_sd[bkey], aliases, layers) if bkey in template_sd else None
        layer = build(_load_quantized(stored, mod, spec), bias)
        if layer is not None:
            device = template_sd[wkey].device
            out[mod] = layer if device.type == "cpu" else layer.to(device)  # built on the CPU
    return out


def _structural_copy(template: nn.Module, replace: dict[int, nn.Module] | None = None) -> nn.Module:
    """A deep copy of `template` whose state-dict tensors are meta placeholders (to be assigned), so
    the template's weights are never copied only to be overwritten. Other attributes (e.g.
    non-persistent buffers such as attention masks) are copied as usual. `replace` maps id(submodule
    of template) to the module the copy gets in its place (not copied)."""
    memo: dict[int, Any] = dict(replace or {})
    for t in template.state_dict(keep_vars=True).values():
        if id(t) in memo:
            continue
        ph = torch.empty_like(t, device="meta")
        memo[id(t)] = nn.Parameter(ph, requires_grad=t.requires_grad) if isinstance(t, nn.Parameter) else ph
    return copy.deepcopy(template, memo)
