"""What a benchmark ran on: CPU model and vector extensions, cores, torch and oneDNN versions,
threads, the accelerator if any, and the load average while it ran (mbq.kernels.machine holds the
parts shared with the machine record stored with every run)."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field

import torch

from mbq.kernels.machine import cpu_model, machine_record, usable_cores

__all__ = ["MachineInfo", "cpu_model", "load_average", "machine_info", "usable_cores"]


def load_average() -> tuple[float, float, float] | None:
    """The OS's 1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return tuple(round(x, 2) for x in os.getloadavg())  # type: ignore[return-value]
    except (AttributeError, OSError):
        return None


@dataclass(frozen=True)
class MachineInfo:
    """cpu: model name; cores: usable cores; torch: version; threads: torch intra-op threads;
    device: 'cpu' or the CUDA device name; capability: torch's CPU dispatch level (e.g. AVX2);
    vector: the CPU's own vector extensions (AVX2, AVX-512, AMX, VNNI...); onednn: oneDNN version;
    load: load averages when the description was taken."""

    cpu: str
    cores: int
    torch: str
    threads: int
    device: str
    capability: str
    python: str
    vector: tuple[str, ...] = ()
    onednn: str = ""
    load: tuple[float, float, float] | None = None
    extra: dict = field(default_factory=dict)
    spec: str = "cpu"  # the torch device it describes ('cpu', 'cuda:0', ...)

    def to_dict(self) -> dict:
        return asdict(self)

    def record(self, kernel_path: str = "") -> dict:
        """The machine record (as stored with runs) for this description."""
        return {**machine_record(kernel_path, self.spec), "threads": self.threads}


def machine_info(device: str = "cpu") -> MachineInfo:
    """Describe this process's machine; device 'cuda' names the current CUDA device."""
    dev, spec = "cpu", "cpu"
    if str(device).startswith("cuda") and torch.cuda.is_available():
        dev, spec = torch.cuda.get_device_name(torch.device(device)), str(torch.device(device))
    rec = machine_record()
    return MachineInfo(
        cpu=cpu_model(),
        cores=usable_cores(),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        device=dev,
        capability=rec["torch_capability"],
        python=rec["python"],
        vector=tuple(rec["vector"]),
        onednn=rec["onednn"],
        load=load_average(),
        spec=spec,
    )
