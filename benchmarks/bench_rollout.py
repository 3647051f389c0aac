"""Predictor rollouts: one batch against row blocks of several sizes, and thread settings.

    .venv/bin/python benchmarks/bench_rollout.py [--preset wall-small] [--sequences 1536] [--horizon 4]
                                                 [--threads 1,2] [--blocks 512,1024,2048,4096]

For each thread count: the rollout as one batch (`_rollout_batch`) and blocked (`rollout`, with
mbq.model.rowblocks.BLOCK_TOKENS set to each size), best of 3, wall and CPU seconds, with the FLOP
rate (analytic, mbq.bench.flops) and whether the blocked result is bit-identical to the batch.
Behind the choice of BLOCK_TOKENS and of the thread pool. Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse

import torch

from mbq.bench.flops import rollout_flops
from mbq.bench.measure import best_time
from mbq.model import build_model, rowblocks
from mbq.plan.protocol import Latent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="wall-small")
    ap.add_argument("--sequences", type=int, default=1536)
    ap.add_argument("--horizon", type=int, default=4)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--blocks", default="512,1024,2048,4096")
    args = ap.parse_args()
    m = build_model(args.preset, seed=0).eval()
    cfg = m.config
    g = torch.Generator().manual_seed(0)
    b, h = args.sequences, args.horizon
    z0 = Latent(torch.randn(b, 1, cfg.num_patches, cfg.visual_dim, generator=g),
                torch.randn(b, 1, cfg.proprio_emb_dim, generator=g))
    acts = torch.randn(b, h, cfg.model_action_dim, generator=g)
    flops = rollout_flops(cfg, b, h)
    print(f"{args.preset}: {b} sequences x {h} steps, {flops / 1e9:.1f} GFLOP per rollout")
    default_tokens = rowblocks.BLOCK_TOKENS
    with torch.inference_mode():
        ref = m._rollout_batch(z0, acts)
        for th in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(th)
            w, c = best_time(lambda: m._rollout_batch(z0, acts), 3)
            print(f"threads {th}  one batch        {w:7.3f} s wall {c:7.3f} s cpu  {flops / w / 1e9:6.1f} GFLOP/s")
            for bt in (int(x) for x in args.blocks.split(",")):
                rowblocks.BLOCK_TOKENS = bt
                w, c = best_time(lambda: m.rollout(z0, acts), 3)
                same = torch.equal(m.rollout(z0, acts).visual, ref.visual)
                print(f"threads {th}  blocks of {bt:5d}  {w:7.3f} s wall {c:7.3f} s cpu  "
                      f"{flops / w / 1e9:6.1f} GFLOP/s  identical {same}")
            rowblocks.BLOCK_TOKENS = default_tokens


if __name__ == "__main__":
    main()
