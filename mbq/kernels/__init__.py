"""The machine and its kernels: what computes here, which int8 / bf16 kernel paths are safe and fast
on it (probed in a child process before first use), and the compiled rollout path.

- `machine_record(kernel_path)`: the dict stored with every run and printed by `mbq bench`
  (mbq.kernels.machine; `describe_machine` turns it into one line and needs no torch);
- `probe(name, shapes)`: the cached verdict on one kernel path (mbq.kernels.probe);
- `kernel_path(model)`: which path a model's forward takes here, in words (mbq.kernels.paths);
- `compile_rollouts(model)`: the compiled predictor path (mbq.kernels.compiled).

Names are imported on first use, so `describe_machine` (used by the report) does not pull in torch.
"""

from importlib import import_module

_WHERE = {
    "describe_machine": "mbq.kernels.machine",
    "machine_record": "mbq.kernels.machine",
    "vector_extensions": "mbq.kernels.machine",
    "KERNELS": "mbq.kernels.probe",
    "Kernel": "mbq.kernels.probe",
    "Verdict": "mbq.kernels.probe",
    "probe": "mbq.kernels.probe",
    "kernel_path": "mbq.kernels.paths",
    "compile_rollouts": "mbq.kernels.compiled",
}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'mbq.kernels' has no attribute {name!r}")


__all__ = sorted(_WHERE)
