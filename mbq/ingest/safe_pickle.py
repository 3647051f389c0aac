"""A restricted reader for torch checkpoint files (the zip format `torch.save` writes since torch 1.6).

Why this exists: a DINO-WM run saves WHOLE pickled modules (`models.vit.ViTPredictor`, accelerate
optimiser wrappers, ...), and a pickle can name any importable callable, so unpickling a foreign
checkpoint with `torch.load(weights_only=False)` can run arbitrary code. mbq never does that. This
module unpickles with `pickle.Unpickler.find_class` overridden so that every global the pickle asks
for is looked up in an explicit allow-list (a `Policy`) and mapped to a LOCAL object:

- torch's tensor-rebuild functions -> our own rebuilders that only accept our storages;
- torch storage types and dtypes -> dtype markers (storages are read as raw bytes from the archive's
  `data/` records by `persistent_load`; no torch code runs on pickled arguments);
- known module classes (DINO-WM's and the torch.nn layers inside them) -> `ModuleShim` subclasses that
  only collect state: parameters, buffers, sub-modules and plain attributes;
- known optimiser/accelerate classes -> `Dropped`, an inert object that keeps nothing;
- `collections.OrderedDict`, `builtins.set`/`frozenset`, `torch.Size` -> plain containers.

Nothing is ever imported: the real `models.vit` or `accelerate` need not exist, and if they do, their code
does not run. Any other global raises `UnsafePickleError` naming it. A malformed archive (missing or
truncated records, CRC mismatch, storage sizes that do not add up) raises `IntegrityError`.

Storages are mapped from the file with a copy-on-write `mmap` where the zip record is stored
uncompressed (as torch writes it), so optimiser state that is dropped is never copied into memory.
"""

from __future__ import annotations

import collections
import io
import mmap
import os
import pickle
import struct
import sys
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

import torch

from mbq.errors import InputError, IntegrityError, UnsafePickleError

__all__ = [
    "ModuleShim",
    "Dropped",
    "Policy",
    "TENSOR_POLICY",
    "DINOWM_POLICY",
    "load",
    "load_tensors",
    "pickle_globals",
]


# --------------------------------------------------------------------------------------------------
# Shims


class ModuleShim:
    """The state of one pickled `torch.nn.Module`, without any of its code.

    `source` (class attribute) is the original class path, e.g. "models.vit.ViTPredictor".
    Fields: `parameters` (name -> tensor or None), `buffers` (name -> tensor or None), `non_persistent`
    (buffer names not in the state dict), `modules` (name -> ModuleShim or None), `attrs` (every other
    instance attribute, e.g. `in_features`, `eps`, DINO-WM's `Attention.bias` mask tensor).
    """

    source: str = "torch.nn.Module"

    def __init__(self) -> None:  # only for tests; unpickling uses __new__ + __setstate__
        self.parameters: dict[str, torch.Tensor | None] = {}
        self.buffers: dict[str, torch.Tensor | None] = {}
        self.non_persistent: set[str] = set()
        self.modules: dict[str, ModuleShim | None] = {}
        self.attrs: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise IntegrityError(f"pickled module {self.source} has a state of type {type(state).__name__}")
        self.parameters = _as_name_map(state.get("_parameters", {}), self.source, "_parameters")
        self.buffers = _as_name_map(state.get("_buffers", {}), self.source, "_buffers")
        self.modules = _as_name_map(state.get("_modules", {}), self.source, "_modules")
        nonp = state.get("_non_persistent_buffers_set", set())
        self.non_persistent = {str(n) for n in nonp} if isinstance(nonp, (set, frozenset, list, tuple)) else set()
        for kind, values in (("parameter", self.parameters), ("buffer", self.buffers)):
            for k, v in values.items():
                if v is not None and not isinstance(v, torch.Tensor):
                    raise IntegrityError(f"{self.source}: {kind} {k!r} is a {type(v).__name__}, not a tensor")
        for k, v in self.modules.items():
            if v is not None and not isinstance(v, ModuleShim):
                raise IntegrityError(f"{self.source}: sub-module {k!r} is a {type(v).__name__}, not a module")
        # hooks are never serialised with content worth keeping; everything else is a plain attribute
        self.attrs = {
            k: v for k, v in state.items()
            if k not in ("_parameters", "_buffers", "_modules", "_non_persistent_buffers_set")
            and not (k.startswith("_") and "hook" in k)
        }

    def child(self, path: str) -> "ModuleShim":
        """Sub-module at a dotted path ("transformer.layers.0.1"); KeyError if missing."""
        m: ModuleShim = self
        for part in path.split(".") if path else []:
            nxt = m.modules.get(part)
            if nxt is None:
                raise KeyError(f"{self.source} has no sub-module {path!r}")
            m = nxt
        return m

    def named_modules(self, prefix: str = "") -> Iterator[tuple[str, "ModuleShim"]]:
        """Yield (dotted name, shim) for this module and every descendant, depth first."""
        yield prefix, self
        for name, m in self.modules.items():
            if m is not None:
                yield from m.named_modules(f"{prefix}.{name}" if prefix else name)

    def state_dict(self, prefix: str = "") -> dict[str, torch.Tensor]:
        """The tensors `nn.Module.state_dict()` would return, with the same dotted names."""
        out: dict[str, torch.Tensor] = {}
        for name, m in self.named_modules():
            p = f"{prefix}{name}." if name else prefix
            for k, v in m.parameters.items():
                if v is not None:
                    out[p + k] = v
            for k, v in m.buffers.items():
                if v is not None and k not in m.non_persistent:
                    out[p + k] = v
        return out

    def __repr__(self) -> str:
        return f"<ModuleShim {self.source} params={list(self.parameters)} modules={list(self.modules)}>"


def _as_name_map(value: Any, source: str, what: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise IntegrityError(f"pickled module {source}: {what} is a {type(value).__name__}, not a dict")
    return {str(k): v for k, v in value.items()}


class Dropped:
    """An inert stand-in for a pickled object mbq does not need (optimisers, accelerate state).

    It accepts any constructor arguments and any state and keeps only the original class path.
    """

    source: str = "?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass

    def __repr__(self) -> str:
        return f"<dropped {self.source}>"


# --------------------------------------------------------------------------------------------------
# Storages and tensor rebuilders

_STORAGE_DTYPES: dict[str, torch.dtype] = {
    "DoubleStorage": torch.float64,
    "FloatStorage": torch.float32,
    "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16,
    "LongStorage": torch.int64,
    "IntStorage": torch.int32,
    "ShortStorage": torch.int16,
    "CharStorage": torch.int8,
    "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool,
    "ComplexFloatStorage": torch.complex64,
    "ComplexDoubleStorage": torch.complex128,
    "UntypedStorage": torch.uint8,
}

_DTYPE_NAMES = (
    "float64 float32 float16 bfloat16 int64 int32 int16 int8 uint8 uint16 uint32 uint64 bool "
    "complex64 complex128"
).split()


class _Sealed:
    """Base of every object the allow-list hands to the unpickler.

    A pickle can BUILD (set state) on any object it holds; these refuse, so a malicious pickle cannot
    alter the allow-list's own objects for later loads in the same process.
    """

    __slots__ = ()

    def __setstate__(self, state: Any) -> None:
        raise UnsafePickleError(f"the pickle tries to set the state of {self!r}; refused")


class _StorageType(_Sealed):
    """What a pickled `torch.FloatStorage` (etc.) global becomes: just the element dtype."""

    __slots__ = ("name", "dtype")

    def __init__(self, name: str, dtype: torch.dtype):
        self.name, self.dtype = name, dtype

    def __repr__(self) -> str:
        return f"<storage type {self.name}>"


class _DType(_Sealed):
    """What a pickled dtype global (e.g. `torch.float32`) becomes."""

    __slots__ = ("dtype",)

    def __init__(self, dtype: torch.dtype):
        self.dtype = dtype

    def __repr__(self) -> str:
        return f"<dtype {self.dtype}>"


class _Storage(_Sealed):
    """The raw bytes of one `data/<key>` record, viewed as a 1-d tensor of its dtype."""

    __slots__ = ("key", "flat")

    def __init__(self, key: str, flat: torch.Tensor):
        self.key, self.flat = key, flat

    def __repr__(self) -> str:
        return f"<storage {self.key}>"


class _TensorMarker(_Sealed):
    """Stands for `torch.Tensor` / `torch.nn.Parameter` as a type argument of `_rebuild_from_type_v2`."""

    __slots__ = ("name",)

    def __init__(self, name: str):
        self.name = name

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise UnsafePickleError(f"the pickle tries to call {self.name} directly; refused")

    def __repr__(self) -> str:
        return f"<type {self.name}>"


class _Func(_Sealed):
    """A local function offered to the pickle under a torch/stdlib name (sealed: no settable state)."""

    __slots__ = ("name", "fn")

    def __init__(self, name: str, fn: Callable[..., Any]):
        self.name, self.fn = name, fn

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.fn(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<allowed {self.name}>"


def _check_ints(values: Any, what: str) -> tuple[int, ...]:
    if not isinstance(values, (tuple, list)) or not all(isinstance(v, int) and v >= 0 for v in values):
        raise IntegrityError(f"tensor {what} {values!r} is not a tuple of non-negative ints")
    return tuple(int(v) for v in values)


def _view(storage: Any, offset: Any, size: Any, stride: Any, dtype: torch.dtype | None = None) -> torch.Tensor:
    if not isinstance(storage, _Storage):
        raise UnsafePickleError(f"tensor rebuild got a {type(storage).__name__} instead of a storage; refused")
    size_t, stride_t = _check_ints(size, "size"), _check_ints(stride, "stride")
    if len(size_t) != len(stride_t) or not isinstance(offset, int) or offset < 0:
        raise IntegrityError(f"tensor layout size={size!r} stride={stride!r} offset={offset!r} is invalid")
    flat = storage.flat
    if dtype is not None and dtype != flat.dtype:
        if flat.numel() * flat.element_size() % torch.empty((), dtype=dtype).element_size():
            raise IntegrityError(f"storage {storage.key} cannot be viewed as {dtype}")
        flat = flat.view(torch.uint8).view(dtype)
    if all(s > 0 for s in size_t):
        last = offset + sum((n - 1) * s for n, s in zip(size_t, stride_t))
        if last >= flat.numel():
            raise IntegrityError(
                f"tensor of size {list(size_t)} reaches element {last} of storage {storage.key}, "
                f"which holds {flat.numel()}; the checkpoint is truncated or tampered"
            )
    return flat.as_strided(size_t, stride_t, offset)


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _view(storage, storage_offset, size, stride)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    return _view(storage, storage_offset, size, stride)


def _rebuild_tensor_v3(
    storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, dtype=None, metadata=None
):
    if not isinstance(dtype, _DType):
        raise UnsafePickleError("_rebuild_tensor_v3 got a dtype that is not a torch dtype; refused")
    return _view(storage, storage_offset, size, stride, dtype.dtype)


def _rebuild_parameter(data, requires_grad=True, backward_hooks=None):
    if not isinstance(data, torch.Tensor):
        raise UnsafePickleError(f"_rebuild_parameter got a {type(data).__name__}; refused")
    return data


def _rebuild_parameter_with_state(data, requires_grad=True, backward_hooks=None, state=None):
    return _rebuild_parameter(data)


def _rebuild_from_type_v2(func, new_type, args, state):
    if not (isinstance(func, _Func) and func.fn in (_rebuild_tensor_v2, _rebuild_tensor_v3, _rebuild_tensor)):
        raise UnsafePickleError("_rebuild_from_type_v2 with a function outside the allow-list; refused")
    if not isinstance(new_type, _TensorMarker):
        raise UnsafePickleError("_rebuild_from_type_v2 with a type outside the allow-list; refused")
    if not isinstance(args, tuple):
        raise IntegrityError("_rebuild_from_type_v2 arguments are not a tuple")
    return func(*args)


def _ordered_dict(*args: Any) -> collections.OrderedDict:
    # OrderedDict is reduced as OrderedDict() + SETITEMS, or with a list of pairs
    if args and not isinstance(args[0], (list, tuple, dict)):
        raise UnsafePickleError("collections.OrderedDict called with a non-container argument; refused")
    return collections.OrderedDict(*args[:1])


def _set(*args: Any) -> set:
    if args and not isinstance(args[0], (list, tuple, set, frozenset)):
        raise UnsafePickleError("builtins.set called with a non-container argument; refused")
    return set(*args[:1])


def _frozenset(*args: Any) -> frozenset:
    return frozenset(_set(*args))


def _dict(*args: Any) -> dict:
    if args and not isinstance(args[0], (list, tuple, dict)):
        raise UnsafePickleError("builtins.dict called with a non-container argument; refused")
    return dict(*args[:1])


def _defaultdict(*args: Any) -> dict:
    # the default factory (a class) is not kept: a plain dict holds the same pickled items
    if args and not (args[0] is None or isinstance(args[0], _Func)):
        raise UnsafePickleError("collections.defaultdict with a factory outside the allow-list; refused")
    return dict(*args[1:2])


def _codecs_encode(text: Any, encoding: Any = "utf-8") -> bytes:
    # protocol-2 pickles write `bytes` objects as _codecs.encode(str, "latin1")
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError("_codecs.encode with arguments other than (str, 'latin1'); refused")
    return text.encode("latin1")


def _size(*args: Any) -> tuple:
    if args and not isinstance(args[0], (list, tuple)):
        raise UnsafePickleError("torch.Size called with a non-sequence argument; refused")
    return tuple(_check_ints(args[0], "size")) if args else ()


def _device(*args: Any) -> str:
    # a device is kept as its name; mbq places tensors itself
    if not all(isinstance(a, (str, int)) for a in args):
        raise UnsafePickleError("torch.device called with non-scalar arguments; refused")
    return ":".join(str(a) for a in args)


# --------------------------------------------------------------------------------------------------
# Policies (allow-lists)


@dataclass(frozen=True)
class Policy:
    """An explicit allow-list: (module, name) of a pickled global -> the local object it becomes."""

    name: str
    table: Mapping[tuple[str, str], Any] = field(default_factory=dict)

    def extend(self, name: str, modules: Iterable[str] = (), dropped: Iterable[str] = ()) -> "Policy":
        """A new policy with more module classes (-> ModuleShim) and dropped classes (-> Dropped).

        Names are full class paths, "package.module.ClassName".
        """
        table = dict(self.table)
        for path in modules:
            table[_split(path)] = _module_shim(path)
        for path in dropped:
            table[_split(path)] = _dropped(path)
        return Policy(name, table)

    def lookup(self, module: str, name: str) -> Any:
        try:
            return self.table[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refused global {module}.{name}: it is not on mbq's allow-list ({self.name}); "
                "the file may be malicious, or it comes from a model mbq does not know"
            ) from None


def _split(path: str) -> tuple[str, str]:
    module, _, name = path.rpartition(".")
    if not module or not name:
        raise ValueError(f"not a class path: {path!r}")
    return module, name


_SHIM_CACHE: dict[str, type] = {}


def _module_shim(path: str) -> type:
    if path not in _SHIM_CACHE:
        short = path.rpartition(".")[2]
        _SHIM_CACHE[path] = type(short, (ModuleShim,), {"source": path, "__module__": __name__})
    return _SHIM_CACHE[path]


def _dropped(path: str) -> type:
    key = "dropped:" + path
    if key not in _SHIM_CACHE:
        short = path.rpartition(".")[2]
        _SHIM_CACHE[key] = type(short, (Dropped,), {"source": path, "__module__": __name__})
    return _SHIM_CACHE[key]


def _tensor_table() -> dict[tuple[str, str], Any]:
    funcs: dict[tuple[str, str], Callable[..., Any]] = {
        ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch._utils", "_rebuild_tensor_v3"): _rebuild_tensor_v3,
        ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
        ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
        ("torch._tensor", "_rebuild_from_type_v2"): _rebuild_from_type_v2,
        ("torch", "Size"): _size,
        ("collections", "OrderedDict"): _ordered_dict,
        ("collections", "defaultdict"): _defaultdict,
        ("builtins", "set"): _set,
        ("builtins", "frozenset"): _frozenset,
        ("builtins", "dict"): _dict,
        ("_codecs", "encode"): _codecs_encode,
    }
    table: dict[tuple[str, str], Any] = {k: _Func(f"{k[0]}.{k[1]}", fn) for k, fn in funcs.items()}
    table[("torch", "Tensor")] = _TensorMarker("torch.Tensor")
    table[("torch._tensor", "Tensor")] = _TensorMarker("torch.Tensor")
    table[("torch.nn.parameter", "Parameter")] = _TensorMarker("torch.nn.Parameter")
    for sname, dtype in _STORAGE_DTYPES.items():
        table[("torch", sname)] = _StorageType(sname, dtype)
    table[("torch.storage", "UntypedStorage")] = table[("torch", "UntypedStorage")]
    for dname in _DTYPE_NAMES:
        table[("torch", dname)] = _DType(getattr(torch, dname))
    return table


TENSOR_POLICY = Policy("tensors and plain containers only", _tensor_table())
"""Admits tensors, storages, dtypes and plain containers: for state dicts and tensor files."""

# The classes DINO-WM's model_latest.pth pickles whole (gaoyuezhou/dino_wm: models/vit.py, vqvae.py,
# proprio.py) and the torch.nn layers they are built from.
DINOWM_MODULE_CLASSES: tuple[str, ...] = (
    "models.vit.ViTPredictor",
    "models.vit.Transformer",
    "models.vit.Attention",
    "models.vit.FeedForward",
    "models.vqvae.VQVAE",
    "models.vqvae.Quantize",
    "models.vqvae.Encoder",
    "models.vqvae.Decoder",
    "models.vqvae.ResBlock",
    "models.proprio.ProprioceptiveEmbedding",
    "torch.nn.modules.container.Sequential",
    "torch.nn.modules.container.ModuleList",
    "torch.nn.modules.container.ModuleDict",
    "torch.nn.modules.linear.Linear",
    "torch.nn.modules.linear.Identity",
    "torch.nn.modules.normalization.LayerNorm",
    "torch.nn.modules.activation.GELU",
    "torch.nn.modules.activation.ReLU",
    "torch.nn.modules.activation.SiLU",
    "torch.nn.modules.activation.Tanh",
    "torch.nn.modules.activation.Softmax",
    "torch.nn.modules.dropout.Dropout",
    "torch.nn.modules.conv.Conv1d",
    "torch.nn.modules.conv.Conv2d",
    "torch.nn.modules.conv.ConvTranspose2d",
)

# Optimiser objects saved beside the modules: accelerate's wrapper, the torch optimiser inside it, and
# the accelerate/torch state objects the wrapper drags along. All become inert `Dropped` objects.
DINOWM_DROPPED_CLASSES: tuple[str, ...] = (
    "accelerate.optimizer.AcceleratedOptimizer",
    "accelerate.scheduler.AcceleratedScheduler",
    "accelerate.state.AcceleratorState",
    "accelerate.state.PartialState",
    "accelerate.state.GradientState",
    "accelerate.state.SharedDict",
    "accelerate.utils.dataclasses.DistributedType",
    "accelerate.utils.dataclasses.DynamoBackend",
    "accelerate.utils.dataclasses.PrecisionType",
    "accelerate.utils.dataclasses.ComputeEnvironment",
    "accelerate.utils.dataclasses.TorchDynamoPlugin",
    "accelerate.utils.dataclasses.GradientAccumulationPlugin",
    "accelerate.utils.dataclasses.DataLoaderConfiguration",
    "accelerate.utils.dataclasses.ProjectConfiguration",
    "accelerate.utils.dataclasses.SageMakerDistributedType",
    "accelerate.utils.dataclasses.RNGType",
    "accelerate.utils.dataclasses.LoggerType",
    "accelerate.utils.dataclasses.AutocastKwargs",
    "accelerate.utils.dataclasses.GradScalerKwargs",
    "accelerate.utils.dataclasses.DistributedDataParallelKwargs",
    "accelerate.utils.dataclasses.InitProcessGroupKwargs",
    "accelerate.utils.dataclasses.DeepSpeedPlugin",
    "accelerate.utils.dataclasses.FullyShardedDataParallelPlugin",
    "accelerate.utils.dataclasses.MegatronLMPlugin",
    "accelerate.utils.dataclasses.TorchTensorParallelPlugin",
    "torch.optim.adamw.AdamW",
    "torch.optim.adam.Adam",
    "torch.optim.sgd.SGD",
    "torch.amp.grad_scaler.GradScaler",
    "torch.cuda.amp.grad_scaler.GradScaler",
)

DINOWM_POLICY = Policy(
    "tensors and plain containers only", {**_tensor_table(), ("torch", "device"): _Func("torch.device", _device)}
).extend("DINO-WM checkpoint classes", DINOWM_MODULE_CLASSES, DINOWM_DROPPED_CLASSES)
"""Admits DINO-WM's module classes (as ModuleShim), its optimiser objects (as Dropped) and tensors."""


# --------------------------------------------------------------------------------------------------
# The archive reader


class _Archive:
    """A torch zip checkpoint: `<prefix>/data.pkl` plus `<prefix>/data/<key>` storage records."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self._fh = open(path, "rb")
        except OSError as e:
            raise InputError(f"cannot read {path}: {e.strerror or e}") from e
        try:
            self.zf = zipfile.ZipFile(self._fh)
        except (zipfile.BadZipFile, OSError) as e:
            self._fh.seek(0)
            head = self._fh.read(2)
            self._fh.close()
            if head[:1] == b"\x80":
                raise InputError(
                    f"{path} is a torch checkpoint in the legacy (pre-1.6) format, which mbq does not read; "
                    "re-save it with a current torch (torch.save) or convert it to .safetensors"
                ) from e
            raise IntegrityError(f"{path} is not a torch checkpoint (not a zip archive): {e}") from e
        pkl = [n for n in self.zf.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
        if not pkl:
            self.close()
            raise IntegrityError(f"{path} is a zip archive without a data.pkl record; not a torch checkpoint")
        self.prefix = min(pkl, key=len)[: -len("data.pkl")]
        self._mm: mmap.mmap | None = None
        try:
            if os.path.getsize(path) > 0:
                self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_COPY)
        except (OSError, ValueError):
            self._mm = None
        bo = self.prefix + "byteorder"
        if bo in self.zf.namelist():
            order = self.zf.read(bo).decode("ascii", "replace").strip()
            if order != sys.byteorder:
                self.close()
                raise InputError(f"{path} was written on a {order}-endian machine; mbq reads only {sys.byteorder}-endian")

    def _check_record(self, info: zipfile.ZipInfo) -> None:
        # torch stores records uncompressed; a compressed record that inflates enormously is a zip bomb
        if info.compress_type != zipfile.ZIP_STORED and info.file_size > 64 * max(info.compress_size, 1) + (1 << 20):
            raise IntegrityError(f"{self.path}: record {info.filename} inflates {info.file_size} bytes from "
                                 f"{info.compress_size}; refused")

    def pickle_bytes(self) -> bytes:
        try:
            self._check_record(self.zf.getinfo(self.prefix + "data.pkl"))
            return self.zf.read(self.prefix + "data.pkl")
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as e:
            raise IntegrityError(f"{self.path}: data.pkl cannot be read: {e}") from e

    def storage(self, key: str, dtype: torch.dtype, numel: int) -> torch.Tensor:
        name = f"{self.prefix}data/{key}"
        try:
            info = self.zf.getinfo(name)
        except KeyError:
            raise IntegrityError(f"{self.path}: storage record {name} is missing; the checkpoint is truncated") from None
        self._check_record(info)
        itemsize = torch.empty((), dtype=dtype).element_size()
        if info.file_size != numel * itemsize:
            raise IntegrityError(
                f"{self.path}: storage {key} holds {info.file_size} bytes, expected {numel} x {itemsize}"
            )
        buf: Any = None
        if info.compress_type == zipfile.ZIP_STORED and self._mm is not None:
            off = info.header_offset
            hdr = self._mm[off : off + 30]
            if len(hdr) == 30 and hdr[:4] == b"PK\x03\x04":
                n_name, n_extra = struct.unpack("<HH", hdr[26:30])
                start = off + 30 + n_name + n_extra
                if start + info.file_size <= len(self._mm):
                    view = memoryview(self._mm)[start : start + info.file_size]
                    if zlib.crc32(view) != info.CRC:
                        raise IntegrityError(f"{self.path}: storage {key} fails its CRC check; the file is corrupt")
                    buf = view
        if buf is None:  # compressed or odd archive: read (and CRC-check) through zipfile
            try:
                buf = bytearray(self.zf.read(name))
            except (zipfile.BadZipFile, zlib.error, OSError, EOFError) as e:
                raise IntegrityError(f"{self.path}: storage {key} cannot be read: {e}") from e
        if numel == 0:
            return torch.empty((0,), dtype=dtype)
        return torch.frombuffer(buf, dtype=dtype, count=numel)

    def close(self) -> None:
        # tensors made with frombuffer keep the mmap's pages alive; only the descriptor is closed here
        try:
            self.zf.close()
        finally:
            self._fh.close()


_PY2_MODULES = {"__builtin__": "builtins", "copy_reg": "copyreg"}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, archive: _Archive, policy: Policy):
        super().__init__(io.BytesIO(data))
        self._archive, self._policy = archive, policy
        self._storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str) -> Any:
        # protocol-2 pickles (torch.save's default) spell builtins the Python 2 way
        module = _PY2_MODULES.get(module, module)
        return self._policy.lookup(module, name)

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) >= 5 and pid[0] == "storage"):
            raise IntegrityError(f"{self._archive.path}: unknown persistent id {str(pid)[:80]!r}")
        _, stype, key, _location, numel = pid[:5]
        if not isinstance(stype, _StorageType):
            raise UnsafePickleError(f"{self._archive.path}: persistent id names a storage type outside the allow-list")
        if not isinstance(key, str) or not isinstance(numel, int) or numel < 0 or "/" in key or ".." in key:
            raise IntegrityError(f"{self._archive.path}: malformed storage reference {str(pid)[:80]!r}")
        if key not in self._storages:
            self._storages[key] = _Storage(key, self._archive.storage(key, stype.dtype, numel))
        st = self._storages[key]
        if st.flat.dtype != stype.dtype:  # one storage viewed as two dtypes: torch never writes this
            raise IntegrityError(f"{self._archive.path}: storage {key} is referenced with two dtypes")
        return st


def load(path: str | Path, policy: Policy = TENSOR_POLICY) -> Any:
    """Unpickle a torch zip checkpoint under `policy`, never running pickled code.

    Returns the pickled object with tensors as CPU `torch.Tensor`s (storage locations such as "cuda:0"
    are ignored), modules as `ModuleShim`s and dropped objects as `Dropped`.
    Raises UnsafePickleError for a global outside the policy, IntegrityError for a damaged file,
    InputError for a file that cannot be read or is in a format mbq does not support.
    """
    path = Path(path)
    archive = _Archive(path)
    try:
        data = archive.pickle_bytes()
        try:
            return _RestrictedUnpickler(data, archive, policy).load()
        except (UnsafePickleError, IntegrityError, InputError):
            raise
        except RecursionError as e:
            raise IntegrityError(f"{path}: the pickle nests too deeply") from e
        except Exception as e:  # any other failure of a malformed pickle is a damaged file, not a crash
            raise IntegrityError(f"{path}: the pickle cannot be read ({type(e).__name__}: {e})") from e
    finally:
        archive.close()


def load_tensors(path: str | Path) -> Any:
    """Load a file of tensors (a state dict, one tensor, or nested lists/dicts of tensors) safely.

    Only tensors, storages, dtypes and plain containers are admitted (TENSOR_POLICY).
    """
    return load(path, TENSOR_POLICY)


def pickle_globals(path: str | Path) -> list[str]:
    """The global names a checkpoint's pickle refers to, without loading anything (for diagnostics)."""
    import pickletools

    archive = _Archive(Path(path))
    try:
        data = archive.pickle_bytes()
    finally:
        archive.close()
    names: list[str] = []
    strings: list[str] = []
    try:
        for op, arg, _pos in pickletools.genops(data):
            if op.name in ("GLOBAL", "INST"):
                names.append(str(arg).replace(" ", "."))
            elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "BINUNICODE8"):
                strings.append(str(arg))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                names.append(f"{strings[-2]}.{strings[-1]}")
    except Exception as e:  # a malformed pickle: report what was found so far
        raise IntegrityError(f"{path}: the pickle cannot be parsed ({e})") from e
    return sorted(set(names))
