"""The GPU check (issue 32): one script, about 5 minutes on one H100, one JSON record.

(a) 10 default-model episodes at bA planned through the planning loop on CUDA and on the CPU, and on
    CUDA again with a --max-memory small enough that CEM sends its candidates a few episodes at a
    time: outcomes (success, MPC iterations) and end positions compared;
(b) the full DINO-WM shape (random weights, so every MPC iteration runs) per bA episode, fp32 and
    fp32@bf16 (autocast), planned end to end on CUDA, beside `mbq plan`'s projection;
(c) the `demo` study end to end on CUDA (`mbq study run demo -w 1 --device cuda`), its wall time.

    python3 benchmarks/gpu_check.py --out DIR     (benchmarks/gpu_check.sh installs the carried wheels first)

Without a CUDA device it says so in one line and exits 1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _plan(db: Path, model: str, variants: list[str], budget, n: int, device: str, max_memory: int | None = None):
    from mbq.db import open_registry
    from mbq.execute import plan_cells

    with open_registry(db) as reg:
        t = time.perf_counter()
        out = plan_cells(reg, model_ref=model, variants=variants, budget=budget, seeds=[1], n_episodes=n,
                         device=device, max_memory=max_memory)
        wall = time.perf_counter() - t
        rows = {}
        machines = []
        for s in reg.run_summaries(run_ids=out.run_ids):
            machines += s.run.machines
            for e, _ in reg.episode_rows(s.run.id):
                rows[(s.variant, e.episode)] = (bool(e.success), int(e.mpc_iters), tuple(e.final_state or ()), e.wall_time_s)
    return rows, wall, machines


def _compare(a: dict, b: dict) -> dict:
    same = sum(a[k][:2] == b[k][:2] for k in a)
    dist = [max(abs(x - y) for x, y in zip(a[k][2], b[k][2])) for k in a if a[k][2] and b[k][2]]
    return {"episodes": len(a), "same_outcome": same, "max_end_position_diff": max(dist) if dist else None,
            "bit_identical_end_positions": sum(d == 0 for d in dist)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("."))
    ap.add_argument("--episodes", type=int, default=10)
    args = ap.parse_args()

    import torch

    if not torch.cuda.is_available():
        print(f"no CUDA device visible to torch {torch.__version__} (CUDA build {torch.version.cuda}); nothing to check")
        return 1
    from mbq.device import device_info
    from mbq.estimate import flop_estimate
    from mbq.model import build_model, save_checkpoint
    from mbq.plan import get_budget

    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="mbq-gpu-check-"))
    rec: dict = {"device": device_info("cuda").to_dict(), "torch": torch.__version__}
    bA = get_budget("bA")

    def save() -> None:
        (args.out / "gpu_check.json").write_text(json.dumps(rec, indent=1, default=str))

    # (a) the default model on CUDA and on the CPU, and on CUDA in memory-bounded calls
    t0 = time.perf_counter()
    cuda, cuda_s, machines = _plan(work / "a-cuda.db", "default", ["fp32", "uniform_int4"], bA, args.episodes, "cuda")
    cpu, cpu_s, _ = _plan(work / "a-cpu.db", "default", ["fp32", "uniform_int4"], bA, args.episodes, "cpu")
    from mbq.model import load_model

    row = load_model("default").rollout_row_bytes(bA.goal_H)
    small, small_s, _ = _plan(work / "a-small.db", "default", ["fp32", "uniform_int4"], bA, args.episodes, "cuda",
                              max_memory=row * bA.samples * 3)
    rec["a_default_model"] = {
        "cuda_vs_cpu": _compare(cuda, cpu), "cuda_chunked_vs_cuda": _compare(small, cuda),
        "wall_s": {"cuda": round(cuda_s, 1), "cpu": round(cpu_s, 1), "cuda_chunked": round(small_s, 1)},
        "machine": machines[0] if machines else None,
    }
    print("(a)", json.dumps(rec["a_default_model"]), flush=True)
    save()

    # (b) the full DINO-WM shape, fp32 and bf16 autocast
    save_checkpoint(build_model("dinowm", seed=0), work / "dinowm-random")
    net = build_model("dinowm", seed=0).to("cuda")
    proj = flop_estimate(net, bA)
    del net
    full, full_s, fm = _plan(work / "b.db", str(work / "dinowm-random"), ["fp32", "fp32@bf16"], bA, 2, "cuda")
    per = {}
    for v in ("fp32", "fp32@bf16"):
        eps = [x for k, x in full.items() if k[0] == v]
        per[v] = {"s_per_episode": [round(x[3], 2) for x in eps], "mpc_iters": [x[1] for x in eps]}
    rec["b_dinowm_shape"] = {"bA_per_variant": per, "wall_s": round(full_s, 1), "projection_s": round(proj.seconds_per_episode, 2),
                             "machines": fm}
    print("(b)", json.dumps(per), f"projection {proj.seconds_per_episode:.1f} s", flush=True)
    save()

    # (c) the demo study end to end on the GPU
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mbq", "study", "run", "demo", "-w", "1", "--device", "cuda",
                        "--db", str(work / "c.db"), "--out", str(work / "demo-out")],
                       capture_output=True, text=True, cwd=ROOT, timeout=400)
    rec["c_demo_study"] = {"rc": r.returncode, "wall_s": round(time.perf_counter() - t, 1),
                           "tail": (r.stdout + r.stderr)[-2000:]}
    print("(c)", r.returncode, rec["c_demo_study"]["wall_s"], flush=True)
    rec["total_s"] = round(time.perf_counter() - t0, 1)
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main())
