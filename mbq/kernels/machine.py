"""What machine computes here: CPU model, vector extensions, torch and oneDNN versions.

`machine_record(kernel_path)` is the plain dict stored with every run (migration `run_machine`) and
printed by `mbq bench`: two runs planned on different CPUs, or through different kernels, say so.
The vector extensions are read from the CPU's own flags (/proc/cpuinfo on Linux), not from what
torch was built for: torch's `get_cpu_capability()` (its dispatch level, e.g. AVX2) is kept beside
them, since the two can differ (an AVX-512 CPU with ATEN_CPU_CAPABILITY=avx2).
"""

from __future__ import annotations

import os
import platform
import re
from functools import lru_cache

# CPU flags (as /proc/cpuinfo names them) -> the names mbq prints, in this order
VECTOR_FLAGS = (
    ("avx2", "AVX2"),
    ("fma", "FMA"),
    ("avx512f", "AVX-512"),
    ("avx512_bf16", "AVX-512-BF16"),
    ("avx512_vnni", "AVX-512-VNNI"),
    ("avx_vnni", "AVX-VNNI"),
    ("amx_tile", "AMX"),
    ("amx_bf16", "AMX-BF16"),
    ("amx_int8", "AMX-INT8"),
    ("asimd", "NEON"),
    ("sve", "SVE"),
)


def _cpuinfo() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return f.read()
    except OSError:
        return ""


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux, else platform.processor())."""
    for line in _cpuinfo().splitlines():
        if line.lower().startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"


def vector_extensions(cpuinfo: str | None = None) -> list[str]:
    """The vector extensions of VECTOR_FLAGS that the CPU reports (its first 'flags' or 'Features' line)."""
    text = _cpuinfo() if cpuinfo is None else cpuinfo
    flags: set[str] = set()
    for line in text.splitlines():
        key = line.split(":", 1)[0].strip().lower()
        if key in ("flags", "features"):
            flags = set(line.split(":", 1)[1].split())
            break
    return [name for flag, name in VECTOR_FLAGS if flag in flags]


def torch_capability() -> str:
    """torch's CPU dispatch level here (e.g. AVX2, AVX512), or 'unknown'."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):
        return "unknown"


def onednn_version() -> str:
    """The oneDNN (MKL-DNN) version torch was built with, as torch's build summary names it; '' if none."""
    import torch

    try:
        m = re.search(r"MKL-DNN v([0-9][0-9.]*)", torch.__config__.show())
    except (AttributeError, RuntimeError):
        return ""
    return m.group(1) if m else ""


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@lru_cache(maxsize=1)
def _static() -> tuple[tuple[str, object], ...]:
    import torch

    return (
        ("cpu", cpu_model()),
        ("vector", vector_extensions()),
        ("torch_capability", torch_capability()),
        ("torch", torch.__version__),
        ("onednn", onednn_version()),
        ("python", platform.python_version()),
        ("os", f"{platform.system()} {platform.machine()}"),
    )


def machine_record(kernel_path: str = "", device: str = "cpu", precision: str = "fp32") -> dict:
    """The machine as a plain, JSON-ready dict, with the kernel path the caller used (see
    `mbq.kernels.kernel_path`): cpu, vector, torch_capability, torch, onednn, python, os, cores,
    threads, kernel_path; the device (`mbq.device.device_info`: device, device_kind, device_memory,
    cuda) and the compute precision of the model's forward (fp32, or a variant's bf16/fp16 autocast)."""
    import torch

    from mbq.device import device_info

    out = {k: (list(v) if isinstance(v, list) else v) for k, v in _static()}
    out.update(cores=usable_cores(), threads=torch.get_num_threads(), kernel_path=kernel_path)
    out.update(device_info(device).to_dict())
    out["precision"] = precision
    return out


def describe_threads(n: int | None) -> str:
    """'1 thread', '2 threads', '? threads' (not recorded)."""
    return "? threads" if n is None else f"{n} thread{'' if n == 1 else 's'}"


def describe_machine(rec: dict) -> str:
    """One line for people: 'AMD EPYC 7B13 (2 cores; AVX2, FMA; torch 2.13.0+cpu AVX2, oneDNN 3.12.0)'."""
    vec = ", ".join(rec.get("vector") or []) or "no vector extensions reported"
    cores = rec.get("cores")
    lead = f"{cores} cores; " if cores else ""
    dnn = f", oneDNN {rec['onednn']}" if rec.get("onednn") else ""
    dev = "" if rec.get("device", "cpu") == "cpu" else f", device {rec['device']}"
    if rec.get("device_memory"):
        dev += f" ({rec['device_memory'] / 2**30:.0f} GiB, CUDA {rec.get('cuda') or '?'})"
    if rec.get("precision", "fp32") != "fp32":
        dev += f", {rec['precision']} autocast"
    return (f"{rec.get('cpu', '?')} ({lead}{vec}; torch {rec.get('torch', '?')} "
            f"{rec.get('torch_capability', '')}{dnn}{dev})").replace(" )", ")")
