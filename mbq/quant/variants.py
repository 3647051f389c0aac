"""Variants as data: named configurations and per-layer bit-map files, resolved against a model.

A variant resolves to a per-layer bit map over the model's quantizable Linear layers (encoder and
predictor; see `groups.py`) plus a method, its options and the storage width of everything else
(`rest_bits`: 32, or 16 for `fp16`). Its identity is the sha256 of a canonical JSON of exactly those
(`identity_json`); the display name is recorded separately. So `ret0_tail` and `uniform_int4` (and
the original study's `encfp16_0`) are one configuration with one hash, and so are `ret100_tail` and
`mixed_int4`.

Names (the grammar `resolve_variant` accepts; `list_variant_names` lists the study's ones):
- `fp32`; `fp16` (real half-precision storage of every float tensor);
- `w8a8`: every encoder and predictor Linear at int8 under the `w8a8` method (int8 activations and
  int8 matrix products at run time; see mbq.quant.w8a8), a configuration of its own, not uniform_int8;
- `uniform_intB`, `mixed_intB` (B in 2..8): encoder and predictor at B bits / encoder fp32, predictor B;
- `eEpP` (E, P in 2..8, or 16/32 for half/full precision): encoder E bits, predictor P bits;
- `ret{pct}_{tail|head}` (pct in 0..100): predictor INT4, encoder INT4 except round(pct% of blocks)
  kept at fp32, the deepest first (tail) or block 0 first (head);
- `encfp16_{pct}`: the original study's name of `ret{pct}_tail` (its kept blocks were fp32 too);
- any of the quantized names with the suffixes `_gptq|_awq|_hqq` (the calibrated methods GPTQ and
  AWQ with the default calibration recipe, or HQQ; default RTN), `_asym` (asymmetric min-max) and/or
  `_g32|_g64|_g128` (per-group scales), in that order: `uniform_int4_gptq_asym_g128`.
The original study's `fp16` is NOT mbq's `fp16`: the original stored fp32, which is mbq's `fp32`.

Bit-map files (TOML or JSON), first matching pattern wins, patterns are fnmatch globs over module
names such as `encoder.blocks.11.mlp.fc2`:

    name = "late-encoder-fp"        # optional display name (default: the file stem)
    default = 4                     # bits of layers no pattern matches (default 32)
    rest_bits = 32                  # storage of every other float tensor: 32 or 16 (default 32)
    [bits]
    "encoder.blocks.1[01].*" = 32
    "predictor.*" = 6
    [method]                        # optional; default rtn, per channel, symmetric
    name = "rtn"
    group_size = 128
    symmetric = false

    [act_bits]                      # optional: activation widths (4..16) of the layers' inputs
    "predictor.*" = 8               # (first matching pattern wins; layers no pattern matches: float)
    [activations]                   # optional; defaults shown
    granularity = "token"           # or "tensor"
    mode = "dynamic"                # or "static" (per tensor, calibrated: calib_episodes, calib_seed)

JSON takes the same keys; `bits` and `act_bits` may also be lists of [pattern, bits] pairs.

Activation widths (mbq.quant.activations) in names: `wWaA` (W in 2..8 weight bits everywhere, A in
4..16 activation bits everywhere; `w8a8` stays the exact int8 method and takes no suffix, its
fake-quantized counterpart is `e8a8p8a8`), `eEaApPaB` (either `aX` may be left out: that group's inputs stay float),
suffixes `_sq` (SmoothQuant), `_omse` and `_omni` (OmniQuant's learnable weight clipping) beside the other methods, then `_tensor` (per-tensor scales;
default per token) or `_static` (static per-tensor scales calibrated on the model's own world).
A variant without activation widths has exactly the identity it had before they existed.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from mbq.errors import ConfigError, InputError, IntegrityError, UnknownNameError
from mbq.quant.activations import ACT_BITS, canonical_act_options, check_act_bits, identity_act_options
from mbq.quant.groups import encoder_block_of, group_of, n_encoder_blocks, quantizable_linears
from mbq.quant.methods import GROUP_SIZES, INT_BITS, get_method, identity_options
from mbq.records import FAMILIES

FLOAT_BITS: tuple[int, ...] = (16, 32)
VALID_BITS: tuple[int, ...] = INT_BITS + FLOAT_BITS
RETENTION_PCTS: tuple[int, ...] = (0, 25, 50, 75, 100)
STUDY_EP: tuple[str, ...] = ("e8p4", "e6p4", "e4p8", "e4p6")
VARIANT_JSON_VERSION = 1

FP16_NOTE = (
    "mbq's fp16 stores every float tensor in real half precision (2 bytes per element). The original "
    "study's 'fp16' stored fp32 (4 bytes per element); its results correspond to mbq's fp32."
)


def _bits_str(b: int) -> str:
    return "fp32" if b == 32 else "fp16" if b == 16 else f"int{b}"


def check_bits(bits: Any, where: str) -> int:
    """Validate a bit width (2..8, 16 or 32); ConfigError listing the valid ones."""
    if isinstance(bits, bool) or not isinstance(bits, (int, float)):
        raise ConfigError(f"{where}: bits must be an integer, got {bits!r}; valid: 2..8, 16, 32")
    if isinstance(bits, float):
        if not math.isfinite(bits) or bits != int(bits):
            raise ConfigError(f"{where}: bits must be an integer, got {bits!r}; valid: 2..8, 16, 32")
        bits = int(bits)
    if bits not in VALID_BITS:
        raise ConfigError(f"{where}: {bits} bits is not supported; valid: 2..8 (integer), 16 (half), 32 (full)")
    return bits


class FrozenDict(dict):
    """A read-only dict: JSON-serialisable and picklable like a dict, but not mutable, so a
    variant's content cannot drift from its hash."""

    def _readonly(self, *a: Any, **k: Any) -> None:
        raise TypeError("a resolved variant is immutable; build a new one instead")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _readonly  # type: ignore[assignment]
    __ior__ = _readonly  # type: ignore[assignment]

    def __reduce__(self):
        return (FrozenDict, (dict(self),))

    def __copy__(self) -> FrozenDict:
        return self

    def __deepcopy__(self, memo: dict) -> FrozenDict:
        return self


@dataclass(frozen=True)
class ResolvedVariant:
    """A variant resolved against one model's layer names.

    bitmap: quantizable Linear module name -> bits (2..8, 16, 32). method/options: how int layers are
    quantized (options canonical: every default filled in). rest_bits: storage of every tensor that is
    not a quantized Linear weight (32, or 16 for fp16). content_hash: sha256 of `identity_json()`.
    """

    name: str
    bitmap: Mapping[str, int]
    method: str = "rtn"
    options: Mapping[str, Any] = field(default_factory=dict)
    rest_bits: int = 32
    family: str = "custom"
    encoder_bits: int | None = None
    predictor_bits: int | None = None
    retention_pct: int | None = None
    retention_order: str | None = None
    source: str = "named"  # "named" or the bit-map file it came from
    content_hash: str = ""
    # the model's forward under torch autocast: "fp32" (none), "bf16" or "fp16" (a `<name>@bf16` variant)
    compute: str = "fp32"
    # activation widths (mbq.quant.activations): quantizable layer -> bits 4..16 of its input; a layer
    # not listed takes its input in float. act_options: granularity, mode and the static recipe.
    act_bits: Mapping[str, int] = field(default_factory=dict)
    act_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.compute not in COMPUTE_PRECISIONS:
            raise ConfigError(f"compute precision {self.compute!r} is not one of {', '.join(COMPUTE_PRECISIONS)}")
        bitmap = {str(k): check_bits(v, f"layer {k!r}") for k, v in dict(self.bitmap).items()}
        m = get_method(self.method)
        options = m.canonical_options(dict(self.options))
        act_bits = {str(k): check_act_bits(v, f"layer {k!r}") for k, v in dict(self.act_bits).items()}
        stray = sorted(set(act_bits) - set(bitmap))
        if stray:
            raise ConfigError(f"activation bits for {stray[0]!r}, which is not a quantizable layer of the bit map")
        if act_bits and self.method == "w8a8":
            raise ConfigError("method 'w8a8' quantizes its activations itself (int8 per token); give activation "
                              "widths with another method (rtn, gptq, awq, hqq, smoothquant, omse)")
        act_options = canonical_act_options(dict(self.act_options)) if act_bits else canonical_act_options({})
        if not any(b in INT_BITS for b in bitmap.values()) and not act_bits:
            # nothing is quantized: method options cannot change the result, so they do not change identity
            options = m.canonical_options({})
        if self.rest_bits not in FLOAT_BITS:
            raise ConfigError(f"rest_bits must be 16 or 32, not {self.rest_bits!r}")
        if self.family not in FAMILIES:
            raise ConfigError(f"family {self.family!r} is not one of {', '.join(FAMILIES)}")
        if self.retention_order not in (None, "tail", "head"):
            raise ConfigError(f"retention_order must be 'tail' or 'head', not {self.retention_order!r}")
        object.__setattr__(self, "bitmap", FrozenDict(sorted(bitmap.items())))
        object.__setattr__(self, "options", FrozenDict(options))
        object.__setattr__(self, "act_bits", FrozenDict(sorted(act_bits.items())))
        object.__setattr__(self, "act_options", FrozenDict(act_options))
        h = hashlib.sha256(self.identity_json().encode()).hexdigest()
        if self.content_hash and self.content_hash != h:
            raise IntegrityError(f"variant {self.name!r}: recorded hash {self.content_hash[:12]} != content {h[:12]}")
        object.__setattr__(self, "content_hash", h)

    def __hash__(self) -> int:
        return hash((self.name, self.content_hash))

    @property
    def short_hash(self) -> str:
        return self.content_hash[:12]

    def identity_json(self) -> str:
        """The canonical JSON whose sha256 is the variant's identity (no display name in it)."""
        # A field added to this dataclass later joins `ident` only when it differs from its default, and
        # a method option added later is left out at its default (`identity_options`), so shipped
        # variants keep their hashes. Calibrated methods carry their calibration set in their options
        # (`calib_episodes`, `calib_seed`: mbq.quant.calib draws it from those), so it is part of the identity.
        ident = {
            "bitmap": dict(self.bitmap),
            "method": self.method,
            "options": identity_options(get_method(self.method), self.options),
            "rest_bits": self.rest_bits,
        }
        if self.compute != "fp32":
            ident["compute"] = self.compute
        if self.act_bits:
            ident["act_bits"] = dict(self.act_bits)
            ident["act_options"] = identity_act_options(self.method, self.act_options)
        return json.dumps(ident, sort_keys=True, separators=(",", ":"))

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "mbq.variant",
            "version": VARIANT_JSON_VERSION,
            "name": self.name,
            "content_hash": self.content_hash,
            "family": self.family,
            "method": self.method,
            "options": dict(self.options),
            "rest_bits": self.rest_bits,
            "encoder_bits": self.encoder_bits,
            "predictor_bits": self.predictor_bits,
            "retention_pct": self.retention_pct,
            "retention_order": self.retention_order,
            "source": self.source,
            "bitmap": dict(self.bitmap),
            "compute": self.compute,
        } | ({"act_bits": dict(self.act_bits), "act_options": dict(self.act_options)} if self.act_bits else {})

    def to_json(self) -> str:
        """JSON text; `from_json` restores it and re-checks the content hash."""
        return json.dumps(self.to_dict(), sort_keys=True, indent=1)

    @classmethod
    def from_json(cls, data: str | Mapping[str, Any]) -> ResolvedVariant:
        try:
            d = json.loads(data) if isinstance(data, str) else dict(data)
        except json.JSONDecodeError as e:
            raise IntegrityError(f"variant JSON is malformed at line {e.lineno}: {e.msg}") from None
        if not isinstance(d, dict) or d.get("format") != "mbq.variant":
            raise IntegrityError("not an mbq variant JSON (missing format 'mbq.variant')")
        if d.get("version") != VARIANT_JSON_VERSION:
            raise IntegrityError(f"variant JSON version {d.get('version')!r} is not supported (expected 1)")
        keys = ("name", "bitmap", "method", "options", "rest_bits", "family", "encoder_bits",
                "predictor_bits", "retention_pct", "retention_order", "source", "content_hash")
        try:
            return cls(**{k: d[k] for k in keys}, compute=d.get("compute", "fp32"),
                       act_bits=d.get("act_bits") or {}, act_options=d.get("act_options") or {})
        except KeyError as e:
            raise IntegrityError(f"variant JSON lacks the key {e.args[0]!r}") from None

    def input_bits(self) -> dict[str, int]:
        """Activation width of every layer whose input is quantized: `act_bits`, or under the method
        w8a8 its 8-bit layers (int8 per token, its own kernel)."""
        if self.method == "w8a8":
            return {n: 8 for n, b in self.bitmap.items() if b == 8}
        return dict(self.act_bits)

    @property
    def encoder_act_bits(self) -> int | None:
        """The encoder's common activation width (None: float inputs or mixed within the encoder)."""
        return _uniform_act(self.bitmap, self.input_bits(), "encoder")

    @property
    def predictor_act_bits(self) -> int | None:
        return _uniform_act(self.bitmap, self.input_bits(), "predictor")

    def act_label(self, group: str) -> str:
        """'int8', 'float' (no activation quantization in the group) or 'mixed', for tables."""
        ib = self.input_bits()
        widths = {ib.get(n) for n in self.bitmap if group_of(n) == group}
        if not widths:
            return "-"
        if widths == {None}:
            return "float"
        return f"int{widths.pop()}" if len(widths) == 1 else "mixed"

    def layers_by_group(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for name, b in self.bitmap.items():
            out.setdefault(group_of(name), {})[name] = b
        return out


# --------------------------------------------------------------------------------------------
# derived descriptors


def _uniform_act(bitmap: Mapping[str, int], act_bits: Mapping[str, int], group: str) -> int | None:
    s = {act_bits.get(n) for n in bitmap if group_of(n) == group}
    return next(iter(s)) if len(s) == 1 else None


def _group_bits(bitmap: Mapping[str, int], group: str) -> set[int]:
    return {b for n, b in bitmap.items() if group_of(n) == group}


def _uniform_bits(bitmap: Mapping[str, int], group: str) -> int | None:
    """The group's common width when uniform and not fp32 (None = fp32 or mixed within the group)."""
    s = _group_bits(bitmap, group)
    return next(iter(s)) if len(s) == 1 and s != {32} else None


def derive_family(bitmap: Mapping[str, int], rest_bits: int = 32) -> str:
    """full / uniform / mixed / asymmetric from the bit map; custom when no pattern fits."""
    enc, pred = _group_bits(bitmap, "encoder"), _group_bits(bitmap, "predictor")
    if all(b in FLOAT_BITS for b in bitmap.values()):
        return "full"
    if len(enc) > 1 or len(pred) > 1:
        return "custom"
    e = next(iter(enc), 32)
    p = next(iter(pred), 32)
    if e in FLOAT_BITS and p in INT_BITS:
        return "mixed"
    if e == p:
        return "uniform"
    return "asymmetric"


# --------------------------------------------------------------------------------------------
# named variants


@dataclass(frozen=True)
class NamedSpec:
    """A named configuration before it meets a model: widths per group and kept encoder blocks."""

    name: str
    encoder: int
    predictor: int
    rest_bits: int = 32
    retention_pct: int | None = None
    retention_order: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    alias_of: str | None = None  # canonical mbq name when this is a name of the original study
    method: str = "rtn"
    act_encoder: int | None = None  # activation width of every encoder Linear (None: float inputs)
    act_predictor: int | None = None
    act_options: Mapping[str, Any] = field(default_factory=dict)


_NAME_RE = re.compile(
    r"^(?P<base>fp32|fp16|w\d+a\d+|uniform_int\d+|mixed_int\d+|e\d+(?:a\d+)?p\d+(?:a\d+)?|ret\d+_(?:tail|head)"
    r"|encfp16_\d+)"
    r"(?:_(?P<meth>gptq|awq|hqq|sq|omse|omni))?(?P<asym>_asym)?(?:_g(?P<g>\d+))?(?P<tensor>_tensor)?(?P<static>_static)?$",
    re.ASCII,
)
_WA_RE = re.compile(r"^w(\d+)a(\d+)$", re.ASCII)
_EP_RE = re.compile(r"^e(\d+)(?:a(\d+))?p(\d+)(?:a(\d+))?$", re.ASCII)
# name suffix -> registered method (the weight methods, plus the activation-aware smoothquant and omse)
METHOD_SUFFIXES: dict[str, str] = {"gptq": "gptq", "awq": "awq", "hqq": "hqq", "sq": "smoothquant", "omse": "omse",
                                  "omni": "omniquant"}
ACT_STUDY_NAMES: tuple[str, ...] = ("w8a6", "w8a4", "w4a8", "w4a16", "e8a8p4", "e4p4a8", "e8a8p4a8")


def list_variant_names() -> list[str]:
    """The study's named variants (the grammar in the module docstring accepts more)."""
    names = ["fp32", "fp16"]
    names += [f"uniform_int{b}" for b in range(8, 1, -1)]
    names += [f"mixed_int{b}" for b in range(8, 1, -1)]
    names += list(STUDY_EP)
    names += [f"ret{p}_{o}" for o in ("tail", "head") for p in RETENTION_PCTS]
    names += [f"encfp16_{p}" for p in RETENTION_PCTS]
    names += ["w8a8"]  # int8 weights and activations, int8 products (mbq.quant.w8a8)
    return names


def list_act_variant_names() -> list[str]:
    """The shipped names with fake-quantized activations (mbq.quant.activations); listed apart from
    `list_variant_names`, the original study's set, whose hashes tests/test_identity.py pins."""
    return list(ACT_STUDY_NAMES)


_HINT = ("also eEpP for E, P in 2..8/16/32 (with activation widths: eEaApPaB, A, B in 4..16), wWaA, "
         "ret<pct>_tail|head, suffixes _gptq|_awq|_hqq|_sq|_omse|_omni, _asym, _g32|_g64|_g128, then _tensor and/or "
         "_static for activation scales (in that order), or a .toml/.json bit map")


def parse_variant_name(name: str) -> NamedSpec:
    """A variant name -> NamedSpec; UnknownNameError listing the valid names."""
    m = _NAME_RE.match(name.strip()) if isinstance(name, str) else None
    if not m:
        raise UnknownNameError("variant", str(name), list_variant_names(), _HINT)
    name = name.strip()
    base, asym, g = m.group("base"), bool(m.group("asym")), m.group("g")
    meth = METHOD_SUFFIXES[m.group("meth")] if m.group("meth") else "rtn"
    options: dict[str, Any] = {}
    if asym:
        options["symmetric"] = False

    def bad(msg: str) -> UnknownNameError:
        return UnknownNameError("variant", name, list_variant_names(), msg)

    if g is not None:
        if int(g) not in GROUP_SIZES:
            raise bad(f"group size {int(g)}: valid _g32, _g64, _g128")
        options["group_size"] = int(g)
    act_options: dict[str, Any] = {}
    if m.group("tensor"):
        act_options["granularity"] = "tensor"
    if m.group("static"):
        if m.group("tensor"):
            raise bad("_static scales are per tensor already, so _tensor_static is spelled _static")
        act_options.update(granularity="tensor", mode="static")
    suffixed = bool(m.group("meth") or options or act_options)

    def int_bits(s: str) -> int:
        b = int(s)
        if b not in INT_BITS:
            raise bad(f"{b} bits: integer widths are 2..8")
        return b

    def any_bits(s: str) -> int:
        b = int(s)
        if b not in VALID_BITS:
            raise bad(f"{b} bits: widths are 2..8, 16 or 32")
        return b

    def act_bits(s: str | None) -> int | None:
        if s is None:
            return None
        b = int(s)
        if b not in ACT_BITS:
            raise bad(f"{b} activation bits: activation widths are 4..16")
        return b

    if base == "w8a8":
        if suffixed:
            raise bad("w8a8 is the exact int8 method (symmetric per channel, int8 per-token activations), so suffixes "
                      "do not apply; its fake-quantized counterpart with suffixes is e8a8p8a8 (e.g. e8a8p8a8_sq)")
        return NamedSpec(name, 8, 8, method="w8a8")
    if base in ("fp32", "fp16"):
        if suffixed:
            raise bad(f"{base} quantizes nothing, so suffixes do not apply")
        b = 32 if base == "fp32" else 16
        return NamedSpec(name, b, b, rest_bits=b)
    if (wa := _WA_RE.match(base)) is not None:
        wb, ab = int_bits(wa.group(1)), act_bits(wa.group(2))
        spec = NamedSpec(name, wb, wb, options=options, act_encoder=ab, act_predictor=ab)
    elif base.startswith("uniform_int"):
        b = int_bits(base[len("uniform_int"):])
        spec = NamedSpec(name, b, b, options=options)
    elif base.startswith("mixed_int"):
        spec = NamedSpec(name, 32, int_bits(base[len("mixed_int"):]), options=options)
    elif (ep := _EP_RE.match(base)) is not None:
        spec = NamedSpec(name, any_bits(ep.group(1)), any_bits(ep.group(3)), options=options,
                         act_encoder=act_bits(ep.group(2)), act_predictor=act_bits(ep.group(4)))
        if options and spec.encoder not in INT_BITS and spec.predictor not in INT_BITS:
            raise bad("no weight is quantized, so _asym/_g suffixes do not apply")
    else:
        if base.startswith("ret"):
            pct_s, order = base[3:].split("_")
            alias = None
        else:  # encfp16_<pct>: the original study's name of the tail-first ladder
            pct_s, order = base[len("encfp16_"):], "tail"
            alias = f"ret{int(pct_s)}_tail"
        pct = int(pct_s)
        if not 0 <= pct <= 100:
            raise bad(f"retention {pct} % is outside 0..100")
        spec = NamedSpec(name, 4, 4, retention_pct=pct, retention_order=order, options=options, alias_of=alias)
    has_act = spec.act_encoder is not None or spec.act_predictor is not None
    if act_options:
        if not has_act:
            raise bad("_tensor/_static choose the activation scales, but the name gives no activation widths "
                      "(e.g. w4a8_static)")
        spec = dataclasses.replace(spec, act_options=act_options)
    if meth != "rtn":
        weights = spec.encoder in INT_BITS or spec.predictor in INT_BITS
        if not weights and not (has_act and meth in ("smoothquant", "omse")):
            raise bad(f"nothing is quantized, so _{m.group('meth')} does not apply")
        spec = dataclasses.replace(spec, method=meth, alias_of=None)
    return spec


# Names of the original study whose meaning differs in mbq (its 'fp16' stored fp32). Its encfp16_<pct>
# names need no entry: they are accepted as they are and mean what they meant.
ORIGINAL_NAMES: dict[str, str] = {"fp16": "fp32"}


def from_original_name(name: str) -> str:
    """The mbq variant name of a variant name used by the original study's pipeline."""
    return ORIGINAL_NAMES.get(name, name)


def kept_blocks(n_blocks: int, pct: int, order: str) -> list[int]:
    """Encoder blocks kept at full precision: round(n * pct / 100) blocks, deepest first for 'tail'.

    With 12 blocks: 25 % tail keeps 9-11, 50 % keeps 6-11, 75 % keeps 3-11; head keeps 0.. first.
    """
    k = int(math.floor(n_blocks * pct / 100 + 0.5))
    return list(range(n_blocks - k, n_blocks)) if order == "tail" else list(range(k))


def _resolve_named(spec: NamedSpec, model: nn.Module) -> ResolvedVariant:
    layers = quantizable_linears(model)
    if not layers:
        raise ConfigError("the model has no Linear layer under 'encoder.' or 'predictor.' to quantize")
    keep: set[int] = set()
    if spec.retention_pct is not None:
        nb = n_encoder_blocks(model)
        if nb == 0:
            raise ConfigError(f"{spec.name}: the model has no encoder.blocks.<i> to retain")
        keep = set(kept_blocks(nb, spec.retention_pct, spec.retention_order or "tail"))
    bitmap: dict[str, int] = {}
    act: dict[str, int] = {}
    for n in layers:
        if group_of(n) == "encoder":
            bitmap[n] = 32 if encoder_block_of(n) in keep else spec.encoder
            a = spec.act_encoder
        else:
            bitmap[n] = spec.predictor
            a = spec.act_predictor
        if a is not None:
            act[n] = a
    family = "retention" if spec.retention_pct is not None else derive_family(bitmap, spec.rest_bits)
    if act:
        family = "custom"  # not a point of the weight-only ladders the report draws per family
    return ResolvedVariant(
        name=spec.name,
        bitmap=bitmap,
        method=spec.method,
        options=spec.options,
        rest_bits=spec.rest_bits,
        family=family,
        encoder_bits=_uniform_bits(bitmap, "encoder"),
        predictor_bits=_uniform_bits(bitmap, "predictor"),
        retention_pct=spec.retention_pct,
        retention_order=spec.retention_order,
        source="named",
        act_bits=act,
        act_options=spec.act_options,
    )


# --------------------------------------------------------------------------------------------
# bit-map files


@dataclass(frozen=True)
class BitmapSpec:
    """A parsed bit-map file: ordered (glob, bits) rules, a default, method and options."""

    name: str
    rules: tuple[tuple[str, int], ...]
    default: int = 32
    rest_bits: int = 32
    method: str = "rtn"
    options: Mapping[str, Any] = field(default_factory=dict)
    act_rules: tuple[tuple[str, int], ...] = ()
    act_options: Mapping[str, Any] = field(default_factory=dict)


_TOP_KEYS = ("name", "default", "rest_bits", "bits", "method", "act_bits", "activations")


def _check_finite(obj: Any, where: str) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ConfigError(f"{where}: non-finite number {obj!r} is not allowed")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def parse_bitmap_text(text: str, fmt: str, name: str = "custom") -> BitmapSpec:
    """Parse bit-map text ('toml' or 'json') into a BitmapSpec. Raises ConfigError (with the line
    number for a malformed file); never anything but an MbqError for any input text."""
    where = f"bit map {name!r}"
    if fmt == "toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{where}: malformed TOML: {e}") from None
        except RecursionError:
            raise ConfigError(f"{where}: TOML nested too deeply") from None
    elif fmt == "json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"{where}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
        except RecursionError:
            raise ConfigError(f"{where}: JSON nested too deeply") from None
    else:
        raise ConfigError(f"{where}: unknown format {fmt!r}; valid: toml, json")
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the top level must be a table/object with keys {', '.join(_TOP_KEYS)}")
    try:
        _check_finite(data, "")
    except RecursionError:
        raise ConfigError(f"{where}: nested too deeply") from None
    unknown = [str(k) for k in data if k not in _TOP_KEYS]
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(_TOP_KEYS)}")
    disp = data.get("name", name)
    if not isinstance(disp, str) or not disp.strip():
        raise ConfigError(f"{where}: name must be a non-empty string")
    default = check_bits(data.get("default", 32), f"{where}: default")
    rest = data.get("rest_bits", 32)
    if isinstance(rest, bool) or rest not in FLOAT_BITS:
        raise ConfigError(f"{where}: rest_bits must be 16 or 32, not {rest!r}")
    def pairs_of(key: str) -> list[tuple[Any, Any]]:
        raw = data.get(key, {})
        if isinstance(raw, dict):
            return list(raw.items())
        if isinstance(raw, list):
            pairs = []
            for i, item in enumerate(raw):
                if not (isinstance(item, list) and len(item) == 2):
                    raise ConfigError(f"{where}: {key}[{i}] must be a [pattern, bits] pair")
                pairs.append((item[0], item[1]))
            return pairs
        raise ConfigError(f"{where}: {key} must be a table of pattern = bits (or a list of [pattern, bits])")

    rules = []
    for pat, b in pairs_of("bits"):
        if not isinstance(pat, str) or not pat:
            raise ConfigError(f"{where}: pattern {pat!r} must be a non-empty string")
        rules.append((pat, check_bits(b, f"{where}: pattern {pat!r}")))
    act_rules = []
    for pat, b in pairs_of("act_bits"):
        if not isinstance(pat, str) or not pat:
            raise ConfigError(f"{where}: act_bits pattern {pat!r} must be a non-empty string")
        act_rules.append((pat, check_act_bits(b, f"{where}: act_bits pattern {pat!r}")))
    acts = data.get("activations", {})
    if not isinstance(acts, dict):
        raise ConfigError(f"{where}: activations must be a table (granularity, mode, calib_episodes, calib_seed)")
    try:
        act_opts = canonical_act_options(acts)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    meth = data.get("method", {})
    if isinstance(meth, str):
        meth = {"name": meth}
    if not isinstance(meth, dict):
        raise ConfigError(f"{where}: method must be a table (name = 'rtn', options ...)")
    meth = dict(meth)
    mname = meth.pop("name", "rtn")
    if not isinstance(mname, str):
        raise ConfigError(f"{where}: method name must be a string")
    try:
        opts = get_method(mname).canonical_options(meth)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    return BitmapSpec(name=disp.strip(), rules=tuple(rules), default=default, rest_bits=int(rest),
                      method=mname, options=opts, act_rules=tuple(act_rules), act_options=act_opts)


def load_bitmap_file(path: Path) -> BitmapSpec:
    """Read a .toml or .json bit-map file."""
    path = Path(path)
    fmt = {".toml": "toml", ".json": "json"}.get(path.suffix.lower())
    if fmt is None:
        raise ConfigError(f"bit map {path}: unknown file type {path.suffix!r}; valid: .toml, .json")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read bit map {path}: {e}") from None
    return parse_bitmap_text(text, fmt, name=path.stem)


def resolve_bitmap(spec: BitmapSpec, model: nn.Module, source: str = "custom") -> ResolvedVariant:
    """Apply a BitmapSpec's ordered rules to the model's quantizable layers."""
    layers = list(quantizable_linears(model))
    if not layers:
        raise ConfigError("the model has no Linear layer under 'encoder.' or 'predictor.' to quantize")
    for pat, _ in spec.rules + spec.act_rules:
        if not any(fnmatch.fnmatchcase(n, pat) for n in layers):
            examples = ", ".join(layers[:3] + layers[-2:])
            raise ConfigError(
                f"bit map {spec.name!r}: pattern {pat!r} matches no quantizable layer; patterns are globs over "
                f"Linear module names under 'encoder.' and 'predictor.', e.g. {examples} "
                "(see 'mbq quantize fp32 --list-layers')"
            )
    bitmap = {}
    for n in layers:
        bitmap[n] = next((b for pat, b in spec.rules if fnmatch.fnmatchcase(n, pat)), spec.default)
    act = {}
    for n in layers:
        a = next((b for pat, b in spec.act_rules if fnmatch.fnmatchcase(n, pat)), None)
        if a is not None:
            act[n] = a
    return ResolvedVariant(
        name=spec.name,
        bitmap=bitmap,
        method=spec.method,
        options=spec.options,
        rest_bits=spec.rest_bits,
        family="custom" if act else derive_family(bitmap, spec.rest_bits),
        encoder_bits=_uniform_bits(bitmap, "encoder"),
        predictor_bits=_uniform_bits(bitmap, "predictor"),
        source=source,
        act_bits=act,
        act_options=spec.act_options,
    )


def bitmap_file_text(rv: ResolvedVariant) -> str:
    """A bit-map TOML file that resolves to `rv` again (the same content hash) on the same model:
    every layer by its exact name, the method and every option that is set."""
    def val(v: Any) -> str:
        return "true" if v is True else "false" if v is False else repr(v) if isinstance(v, float) else str(v)

    lines = [f"name = {json.dumps(rv.name)}", "default = 32", f"rest_bits = {rv.rest_bits}", "", "[bits]"]
    lines += [f"{json.dumps(n)} = {b}" for n, b in rv.bitmap.items()]
    lines += ["", "[method]", f"name = {json.dumps(rv.method)}"]
    lines += [f"{k} = {val(v)}" for k, v in rv.options.items() if v is not None]
    if rv.act_bits:
        lines += ["", "[act_bits]"] + [f"{json.dumps(n)} = {b}" for n, b in rv.act_bits.items()]
        lines += ["", "[activations]"] + [f"{k} = {json.dumps(v)}" for k, v in rv.act_options.items()]
    return "\n".join(lines) + "\n"


COMPUTE_PRECISIONS = ("fp32", "bf16", "fp16")


def split_compute(spec: str) -> tuple[str, str]:
    """'uniform_int4@bf16' -> ('uniform_int4', 'bf16'); a name without '@' computes in fp32.

    The suffix plans the variant with its model's forward under torch autocast at that precision:
    another variant (its own content hash), so its outcomes are never pooled with fp32 ones.
    """
    if "@" not in spec:
        return spec, "fp32"
    base, _, compute = spec.rpartition("@")
    if compute not in COMPUTE_PRECISIONS or not base:
        raise InputError(f"variant {spec!r}: the part after '@' is the compute precision, one of "
                         f"{', '.join(COMPUTE_PRECISIONS)} (e.g. uniform_int4@bf16)")
    return base, compute


def looks_like_path(spec: str) -> bool:
    """Whether a variant reference is a bit-map file path rather than a name (.toml/.json, or a folder)."""
    return spec.lower().endswith((".toml", ".json")) or "/" in spec or "\\" in spec


def resolve_variant(spec: str | Path, model: nn.Module) -> ResolvedVariant:
    """A variant name or bit-map file path -> ResolvedVariant for this model.

    model: any nn.Module with the WorldModelNet names (meta device is fine; nothing is allocated).
    """
    if isinstance(spec, ResolvedVariant):
        return spec
    base, compute = split_compute(str(spec))
    if compute != "fp32":
        rv = resolve_variant(Path(base) if isinstance(spec, Path) else base, model)
        return dataclasses.replace(rv, name=f"{rv.name}@{compute}", compute=compute, content_hash="")
    if isinstance(spec, Path) or looks_like_path(str(spec)):
        path = Path(spec)
        if not path.is_file():
            raise InputError(f"bit-map file {path} does not exist")
        return resolve_bitmap(load_bitmap_file(path), model, source=str(path))
    return _resolve_named(parse_variant_name(str(spec)), model)


def describe_name(name: str) -> str:
    """One sentence on what a variant name means (for `mbq variants show`)."""
    s = parse_variant_name(name)
    if s.rest_bits == 16:
        return FP16_NOTE
    if s.retention_pct is not None:
        txt = (f"predictor INT4; encoder INT4 except {s.retention_pct} % of its blocks kept at fp32, "
               f"{'deepest' if s.retention_order == 'tail' else 'first'} blocks first")
        if s.alias_of:
            txt += f" (the original study's name of {s.alias_of})"
        return txt
    txt = f"encoder {_bits_str(s.encoder)}, predictor {_bits_str(s.predictor)}"
    if s.method == "w8a8":
        txt += ", activations int8 per token, int8 matrix products (method w8a8)"
    elif s.method != "rtn":
        txt += f", method {s.method}"
    if s.options:
        txt += ", " + ", ".join(f"{k}={v}" for k, v in s.options.items())
    for g, a in (("encoder", s.act_encoder), ("predictor", s.act_predictor)):
        if a is not None:
            txt += f"; {g} activations int{a}"
    if s.act_encoder is not None or s.act_predictor is not None:
        o = {**{"granularity": "token", "mode": "dynamic"}, **dict(s.act_options)}
        txt += " (fake-quantized, " + ("static per tensor)" if o["mode"] == "static" else f"dynamic per {o['granularity']})")
    return txt
