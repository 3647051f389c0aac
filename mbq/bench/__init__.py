"""Performance measurements: pure functions returning result records (the CLI renders them).

- `run_bench` (CPU): throughput at bA/bB, batched vs per-episode loop, rollout FLOP rate vs the
  matmul peak, per-variant load/plan/memory/disk rows, the w8a8 ratio, `mbq plan`'s peak memory and
  the projected `paper` study time -> `BenchReport`;
- `run_gpu_bench` (CUDA): seconds per episode at bA for fp32 and fp16 -> `GpuReport`;
- building blocks: `machine_info`, `rollout_flops` (the analytic FLOP formula), `matmul_peak`,
  `rollout_rate`, `throughput`, `project_study`.
"""

from mbq.bench.flops import matmul_flops, predictor_forward_flops, rollout_flops
from mbq.bench.machine import MachineInfo, machine_info
from mbq.bench.measure import RolloutRate, Throughput, matmul_peak, matmul_rates, rollout_rate, rollout_ratio, throughput
from mbq.bench.suite import (
    BenchReport,
    GpuReport,
    StudyProjection,
    VariantRow,
    check_device,
    project_study,
    run_bench,
    run_gpu_bench,
)

__all__ = [
    "BenchReport",
    "GpuReport",
    "MachineInfo",
    "RolloutRate",
    "StudyProjection",
    "Throughput",
    "VariantRow",
    "check_device",
    "machine_info",
    "matmul_flops",
    "matmul_peak",
    "matmul_rates",
    "predictor_forward_flops",
    "project_study",
    "rollout_flops",
    "rollout_rate",
    "rollout_ratio",
    "run_bench",
    "run_gpu_bench",
    "throughput",
]
