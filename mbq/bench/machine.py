"""What a benchmark ran on: CPU model, cores, torch version and threads, the accelerator if any."""

from __future__ import annotations

import os
import platform
from dataclasses import asdict, dataclass

import torch


def cpu_model() -> str:
    """The CPU's model name (from /proc/cpuinfo on Linux, else platform.processor())."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@dataclass(frozen=True)
class MachineInfo:
    """cpu: model name; cores: usable cores; torch: version; threads: torch intra-op threads;
    device: 'cpu' or the CUDA device name; capability: torch's CPU vector capability (e.g. AVX512)."""

    cpu: str
    cores: int
    torch: str
    threads: int
    device: str
    capability: str
    python: str

    def to_dict(self) -> dict:
        return asdict(self)


def machine_info(device: str = "cpu") -> MachineInfo:
    """Describe this process's machine; device 'cuda' names the current CUDA device."""
    dev = "cpu"
    if str(device).startswith("cuda") and torch.cuda.is_available():
        dev = torch.cuda.get_device_name(torch.device(device))
    try:
        cap = torch.backends.cpu.get_cpu_capability()
    except (AttributeError, RuntimeError):
        cap = "unknown"
    return MachineInfo(
        cpu=cpu_model(),
        cores=usable_cores(),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        device=dev,
        capability=str(cap),
        python=platform.python_version(),
    )
