"""A tiny study for the `mbq study` tests: the `tiny` model preset saved to a checkpoint, tiny budgets."""

from __future__ import annotations

import math
from pathlib import Path

TINY_STUDY = """
[study]
name = "tinystudy"
description = "tests"
model = "tiny-model"
episodes = 2

[budgets.t1]
goal_H = 2
opt_steps = 1
max_iter = 1
samples = 8
topk = 2

[budgets.t2]
goal_H = 2
opt_steps = 2
max_iter = 1
samples = 8
topk = 2

[[stage]]
name = "frontier"
budgets = ["t1"]
seeds = [1, 2]
variants = ["fp32", "uniform_int4", "mixed_int4"]

[[stage]]
name = "check"
budgets = ["t2"]
seeds = [1]
variants = ["fp32", "mixed_int4"]

[[stage]]
name = "retention"
budgets = ["t1"]
seeds = [1, 2]
variants = ["ret0_tail", "ret100_tail"]

[[comparison]]
a = "mixed_int4"
b = "uniform_int4"
"""
# 3 x 2 + 2 x 1 + 2 x 2 = 12 declared cells; ret0_tail = uniform_int4 and ret100_tail = mixed_int4 at
# t1, so 8 distinct cells and 16 episodes.
N_DECLARED, N_CELLS, N_EPISODES = 12, 8, 16


def one_cell_study() -> str:
    """The tiny study's header and budgets (t1: no oracle stop) with one cell: fp32 at t1, seed 1."""
    return TINY_STUDY.split("[[stage]]")[0] + '[[stage]]\nname = "one"\nbudgets = ["t1"]\nseeds = [1]\nvariants = ["fp32"]\n'


def make_tiny_study(folder: Path, text: str = TINY_STUDY) -> Path:
    """Write the tiny model checkpoint and the study file into `folder`; returns the study file."""
    from mbq.model import build_model, save_checkpoint

    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "tiny-model").exists():
        save_checkpoint(build_model("tiny", seed=1), folder / "tiny-model")
    path = folder / "tinystudy.toml"
    path.write_text(text)
    return path


def stored_episodes(db: Path) -> dict[tuple, tuple]:
    """(variant hash, budget, seed, episode) -> every stored field but the wall time, signals included."""
    from mbq.db import open_registry

    out = {}
    with open_registry(db, readonly=True) as reg:
        for s in reg.run_summaries():
            for e, sig in reg.episode_rows(s.run.id):
                key = (s.variant_hash, s.budget, s.run.seed, e.episode)
                assert key not in out, f"episode stored twice: {key}"
                out[key] = (
                    e.success, e.init_dist, e.final_dist, e.mpc_iters, e.env_steps, e.forward_passes, e.final_x,
                    e.final_y, tuple(sorted((k, v) for k, v in sig.items() if not math.isnan(v))),
                )
    return out
