"""Where a model runs: one device rule for every command that runs a model, and how it computes.

`resolve_device(spec)` turns what a user gives (`--device`, else the MBQ_DEVICE variable, else
"auto") into a torch.device: "auto" takes CUDA, then MPS, then the CPU; "cpu", "cuda", "cuda:N" and
"mps" are taken as given and refused with one line (`mbq.errors.InputError`) where torch cannot
reach them. `compute_settings()` fixes the numerics every device then uses: fp32 matrix products at
full precision (TF32 off on CUDA, where torch would otherwise trade precision for speed), so a CPU's
and a GPU's answers differ only by summation order. Reduced precision (bf16/fp16 autocast of a
model's forward) is a property of a variant (`<variant>@bf16`, see mbq.quant.variants), so it is part
of an outcome's identity and never a silent setting of the machine.

`device_info(device)` is what is stored about the device with every planned unit (kind, name,
memory, torch and CUDA versions); `parse_memory` reads a `--max-memory` size.

Imports torch and mbq.errors only (a floor module: the core and the orchestration both use it).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import torch

from mbq.errors import InputError

DEVICE_ENV = "MBQ_DEVICE"
DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N", "mps")
PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
GPU_MEMORY_SHARE = 0.8  # of a GPU's total memory, when no --max-memory is given (mbq.model.rowblocks.device_rows)


def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def resolve_device(spec: str | torch.device | None = None) -> torch.device:
    """The torch.device for `spec` ("auto", "cpu", "cuda", "cuda:N", "mps"; None: $MBQ_DEVICE or auto).

    InputError (one line, with what to give instead) for an unknown name or a device torch cannot
    reach here. "cuda" means the current CUDA device (cuda:0 unless CUDA_VISIBLE_DEVICES says otherwise).
    """
    if isinstance(spec, torch.device):
        spec = str(spec)
    text = (spec if spec is not None else os.environ.get(DEVICE_ENV) or "auto").strip().lower()
    if text == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", torch.cuda.current_device())
        if _mps_available():
            return torch.device("mps")
        return torch.device("cpu")
    if text == "cpu":
        return torch.device("cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", text)
    if m:
        if not torch.cuda.is_available():
            raise InputError(
                f"--device {text} was asked for, but torch {torch.__version__} sees no CUDA device here "
                f"(CUDA build: {torch.version.cuda or 'none'}); use --device cpu or --device auto"
            )
        n = torch.cuda.device_count()
        index = torch.cuda.current_device() if m.group(1) is None else int(m.group(1))
        if index >= n:
            raise InputError(f"--device {text}: this machine has {n} CUDA device(s), cuda:0..cuda:{n - 1}")
        return torch.device("cuda", index)
    if text == "mps":
        if not _mps_available():
            raise InputError("--device mps was asked for, but torch sees no Apple GPU (MPS) here; use --device cpu or auto")
        return torch.device("mps")
    raise InputError(f"unknown device {text!r}; valid: {', '.join(DEVICE_CHOICES)}")


def compute_settings() -> None:
    """Full-precision fp32 on every device (TF32 off), so CPU and GPU outcomes are comparable.

    Process-wide (torch's settings are); idempotent. Called wherever a model is put on a device.
    """
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.set_float32_matmul_precision("highest")


def to_device(model: torch.nn.Module, device: str | torch.device | None) -> torch.nn.Module:
    """`model` moved to the resolved device (in place, as nn.Module.to does), under `compute_settings`."""
    dev = resolve_device(device)
    compute_settings()
    return model.to(dev)


def precision_dtype(name: str) -> torch.dtype:
    """torch dtype of a compute precision name (fp32, bf16, fp16)."""
    if name not in _DTYPES:
        raise InputError(f"unknown precision {name!r}; valid: {', '.join(PRECISIONS)}")
    return _DTYPES[name]


_UNITS = {"": 1, "b": 1, "k": 1000, "kb": 1000, "m": 1000**2, "mb": 1000**2, "g": 1000**3, "gb": 1000**3,
          "t": 1000**4, "tb": 1000**4, "kib": 1024, "mib": 1024**2, "gib": 1024**3, "tib": 1024**4}


def parse_memory(text: str | None) -> int | None:
    """'8GiB', '500MB', '2e9' -> bytes (None stays None); InputError for anything else."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*([a-z]*)\s*", str(text).lower())
    if not m or m.group(2) not in _UNITS:
        raise InputError(f"--max-memory {text!r} is not a size; give e.g. 8GiB, 500MB or 2e9 (bytes)")
    n = int(float(m.group(1)) * _UNITS[m.group(2)])
    if n < 1 << 20:
        raise InputError(f"--max-memory {text} is under 1 MiB; give e.g. 8GiB")
    return n


@dataclass(frozen=True)
class DeviceInfo:
    """What is recorded about a device: kind ('cpu', 'cuda', 'mps'), name, total memory in bytes
    (None on the CPU), torch and CUDA versions."""

    kind: str
    name: str
    memory_bytes: int | None
    torch: str
    cuda: str | None

    def to_dict(self) -> dict:
        return {"device": self.name, "device_kind": self.kind, "device_memory": self.memory_bytes,
                "torch": self.torch, "cuda": self.cuda}


def device_info(device: str | torch.device | None = "cpu") -> DeviceInfo:
    """The DeviceInfo of `device` (resolved as `resolve_device` does)."""
    dev = resolve_device(device)
    if dev.type == "cuda":
        props = torch.cuda.get_device_properties(dev)
        return DeviceInfo("cuda", f"cuda:{dev.index} {props.name}", int(props.total_memory), torch.__version__, torch.version.cuda)
    if dev.type == "mps":
        return DeviceInfo("mps", "mps", None, torch.__version__, None)
    return DeviceInfo("cpu", "cpu", None, torch.__version__, torch.version.cuda)


def device_kind(record: dict) -> str:
    """The kind of device a stored machine record names ('cpu' for records made before devices were recorded)."""
    kind = record.get("device_kind")
    if kind:
        return str(kind)
    dev = str(record.get("device") or "cpu")
    return "cuda" if dev.startswith("cuda") else ("mps" if dev.startswith("mps") else "cpu")


__all__ = [
    "DEVICE_CHOICES",
    "DEVICE_ENV",
    "DeviceInfo",
    "PRECISIONS",
    "compute_settings",
    "device_info",
    "device_kind",
    "parse_memory",
    "precision_dtype",
    "resolve_device",
    "to_device",
]
