"""Plan full bA episodes of the full DINO-WM shape end to end, and print the wall time beside the projections.

A DINO-WM run folder of the full Wall shape (DINOv2 ViT-S/14 at 196 px, predictor width 404, depth 6,
16 x 64 heads, MLP 2048, num_hist 1, frameskip 5) is written in DINO-WM's own checkpoint format with
random weights (the test helpers' synthetic run: DINO-WM's module classes pickled whole, the original
trainer's hydra.yaml), imported by `mbq.ingest.dinowm.import_dinowm` as a user's checkpoint would be,
and planned by the one planning loop (`mbq.execute.plan_cells`) at bA on --device: random weights
never succeed, so every MPC iteration and CEM step runs (the projection's case).

Printed and written (--out, JSON): the measured planning seconds per episode, the projection
`mbq plan` shows before it plans (`mbq.estimate.flop_estimate`), and `mbq bench --model dinowm`'s
fp32 projection (`mbq.bench.episode.episode_cost`), with the machine and the load average.

    .venv/bin/python benchmarks/dinowm_full_episode.py [--episodes 1] [--device cpu] [--out FILE.json]

Takes about 8 min per episode on a 2-core AVX-512 EPYC, about 14 min on an AVX2 one.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the synthetic DINO-WM run writer lives with the test helpers


def full_shape():
    from helpers.dinowm_testdata import Tiny

    return Tiny(img_size=224, patch=14, enc_dim=384, enc_depth=12, enc_mlp=1536, pos_grid=37, frameskip=5,
                raw_action=2, proprio_dim=2, action_emb_dim=10, proprio_emb_dim=10, num_hist=1, pred_depth=6,
                pred_heads=16, dim_head=64, pred_mlp=2048)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    import torch

    from helpers.dinowm_testdata import hydra_text, make_run
    from mbq.bench.episode import episode_cost
    from mbq.bench.machine import machine_info
    from mbq.db import open_registry
    from mbq.device import resolve_device, to_device
    from mbq.estimate import flop_estimate
    from mbq.execute import plan_cells
    from mbq.ingest.dinowm import import_dinowm
    from mbq.kernels import describe_machine
    from mbq.model import load_model
    from mbq.plan import get_budget

    dev = resolve_device(args.device)
    budget = get_budget("bA")
    work = Path(tempfile.mkdtemp(prefix="mbq-dinowm-full-"))
    s = full_shape()
    t0 = time.perf_counter()
    run = make_run(work, s, seed=0, with_decoder=False,
                   hydra_override=hydra_text(s).replace("has_decoder: true", "has_decoder: false"))
    res = import_dinowm(run.run_dir, run.dinov2, work / "model", stats=run.stats, stats_source="synthetic", name="dwm-full")
    setup_s = time.perf_counter() - t0
    print(f"wrote and imported a full-shape DINO-WM run in {setup_s:.0f} s: weight hash {res.weight_hash[:12]}", flush=True)

    model = to_device(load_model(res.folder), dev)
    proj_plan = flop_estimate(model, budget)
    print(f"mbq plan's projection: {proj_plan.seconds_per_episode:.0f} s per episode ({proj_plan.basis})", flush=True)
    fp32 = episode_cost(model, "dinowm-import", budget, paths=("fp32",)).fp32 if dev.type == "cpu" else None
    if fp32 is not None:
        print(f"mbq bench --model dinowm's fp32 projection: {fp32.s_per_episode:.0f} s per episode", flush=True)
    del model

    load0 = os.getloadavg()
    with open_registry(work / "mbq.db") as reg:
        reg.upsert_model("dwm-full", res.weight_hash, path=str(res.folder), config=res.config.to_dict())
        t = time.perf_counter()
        out = plan_cells(reg, model_ref="dwm-full", variants=["fp32"], budget=budget, seeds=[1],
                         n_episodes=args.episodes, device=str(dev))
        wall = time.perf_counter() - t
        summ = reg.run_summaries(run_ids=out.run_ids)[0]
        eps = [e for e, _ in reg.episode_rows(summ.run.id)]
    per_ep = [e.wall_time_s for e in eps]
    doc = {
        "shape": "DINO-WM Wall: ViT-S/14 at 196 px, predictor 404 x 6, 16 x 64 heads, MLP 2048, num_hist 1, frameskip 5",
        "budget": budget.to_dict(),
        "episodes": args.episodes,
        "device": str(dev),
        "wall_s_planning": round(wall, 1),
        "episode_wall_time_s": per_ep,
        "mpc_iters": [e.mpc_iters for e in eps],
        "success": [bool(e.success) for e in eps],
        "projection_plan_s": round(proj_plan.seconds_per_episode, 1),
        "projection_bench_fp32_s": None if fp32 is None else round(fp32.s_per_episode, 1),
        "load_average_before": load0,
        "load_average_after": os.getloadavg(),
        "machine": machine_info(str(dev)).record("fp32"),
        "torch": torch.__version__,
    }
    print(f"measured: {args.episodes} episode(s) planned in {wall:.0f} s ({wall / args.episodes:.0f} s per episode; "
          f"MPC iterations {doc['mpc_iters']}); projected {proj_plan.seconds_per_episode:.0f} s (mbq plan)"
          + ("" if fp32 is None else f", {fp32.s_per_episode:.0f} s (mbq bench)"))
    print(f"machine: {describe_machine(doc['machine'])}; load average before {load0}, after {doc['load_average_after']}")
    if args.out:
        args.out.write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
