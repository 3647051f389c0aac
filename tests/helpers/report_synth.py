"""Synthetic study records for the report tests: the paper's variant set with made-up outcomes.

Outcomes are drawn from a fixed generator with success probabilities that favour predictor-only
quantization, so the figures have structure to look at; nothing here is a real result.
"""

from __future__ import annotations

import hashlib

import numpy as np

from mbq.records import EpisodeRecord, VariantInfo

# name, family, encoder bits, predictor bits, retention %, order, paper MiB, success probability
SPECS = [
    ("fp32", "full", None, None, None, None, 143.2, 0.80),
    ("uniform_int8", "uniform", 8, 8, None, None, 40.1, 0.70),
    ("mixed_int8", "mixed", None, 8, None, None, 100.3, 0.78),
    ("uniform_int6", "uniform", 6, 6, None, None, 31.0, 0.55),
    ("mixed_int6", "mixed", None, 6, None, None, 96.0, 0.75),
    ("uniform_int4", "uniform", 4, 4, None, None, 21.9, 0.25),
    ("mixed_int4", "mixed", None, 4, None, None, 91.4, 0.65),
    ("uniform_int3", "uniform", 3, 3, None, None, 17.3, 0.10),
    ("mixed_int3", "mixed", None, 3, None, None, 89.2, 0.45),
    ("e8p4", "asymmetric", 8, 4, None, None, 35.6, 0.55),
    ("e6p4", "asymmetric", 6, 4, None, None, 29.0, 0.40),
    ("e4p8", "asymmetric", 4, 8, None, None, 26.3, 0.35),
    ("e4p6", "asymmetric", 4, 6, None, None, 24.1, 0.30),
    ("ret25_tail", "retention", None, 4, 25, "tail", 39.0, 0.30),
    ("ret50_tail", "retention", None, 4, 50, "tail", 56.0, 0.40),
    ("ret75_tail", "retention", None, 4, 75, "tail", 73.0, 0.55),
    ("ret50_head", "retention", None, 4, 50, "head", 56.0, 0.33),
]

BB_VARIANTS = {"fp32", "uniform_int6", "mixed_int6", "uniform_int4", "mixed_int4", "uniform_int3", "mixed_int3", "e8p4"}


def vhash(name: str) -> str:
    return hashlib.sha256(name.encode()).hexdigest()


def variant_infos(names=None) -> list[VariantInfo]:
    out = []
    for name, fam, e, p, r, o, mib, _ in SPECS:
        if names is not None and name not in names:
            continue
        aliases = ("ret0_tail",) if name == "uniform_int4" else (("ret100_tail",) if name == "mixed_int4" else ())
        out.append(VariantInfo(name=name, content_hash=vhash(name), family=fam, encoder_bits=e, predictor_bits=p,
                               retention_pct=r, retention_order=o, size_mib=mib, disk_bytes=int(mib * 2**20 * 1.003),
                               aliases=aliases))
    return out


def episodes(seed: int = 0, n_episodes: int = 10, names=None, budgets=("bA", "bB")) -> list[EpisodeRecord]:
    """Episodes of every variant at bA (seeds 1-3) and of the budget-check set at bB (seeds 1-2)."""
    rng = np.random.default_rng(seed)
    seeds = {"bA": (1, 2, 3), "bB": (1, 2), "bB_light": (1, 2)}
    # one start-goal distance per (seed, episode): the goals are shared by every variant and budget
    dist = {(s, e): float(rng.uniform(8, 45)) for s in (1, 2, 3) for e in range(n_episodes)}
    out = []
    for name, fam, _e, _p, _r, _o, _mib, prob in SPECS:
        if names is not None and name not in names:
            continue
        for b in budgets:
            if b != "bA" and name not in BB_VARIANTS and names is None:
                continue
            for s in seeds[b]:
                for e in range(n_episodes):
                    d0 = dist[(s, e)]
                    p = np.clip(prob + (0.1 if b != "bA" else 0.0) - 0.008 * (d0 - 25), 0.02, 0.98)
                    ok = bool(rng.random() < p)
                    fd = float(rng.uniform(0, 4) if ok else rng.uniform(5, 25))
                    out.append(EpisodeRecord(
                        variant=name, variant_hash=vhash(name), budget=b, seed=s, episode=e, success=ok,
                        init_dist=d0, final_dist=fd,
                        signals={"div_visual_emb": float((1 - prob) * 40 + rng.normal(0, 3)),
                                 "div_proprio_emb": float((1 - prob) * 5 + rng.normal(0, 1)),
                                 "visual_dist": float(rng.uniform(5, 30))},
                    ))
    return out


BUDGET_FIELDS = {
    "bA": {"goal_H": 9, "opt_steps": 2, "max_iter": 2, "samples": 300, "topk": 30, "success_at": "iteration_end",
           "oracle_stop": "batch"},
    "bB": {"goal_H": 12, "opt_steps": 3, "max_iter": 3, "samples": 300, "topk": 30, "success_at": "iteration_end",
           "oracle_stop": "batch"},
}


NOISE_REP_VARIANTS = ("fp32", "uniform_int4")


def own_registry(path, n_episodes: int = 6, names=None, noise_reps: int = 1):
    """A registry holding the synthetic episodes as this registry's own runs (source "mbq"), written
    through the registry's API the way `mbq plan` writes: model, variants with sizes, budgets, goals, runs.

    noise_reps > 1 adds reps 1..K-1 of NOISE_REP_VARIANTS at bA: the same goals with outcomes redrawn
    (made-up planner noise), as `mbq plan --noise-reps K` stores them."""
    from mbq.db import open_registry

    eps = episodes(n_episodes=n_episodes, names=names)
    reg = open_registry(path)
    try:
        model_id = reg.upsert_model("synthetic-wm", "ab" * 32, config={"preset": "tiny"})
        vid = {}
        for v in variant_infos(names):
            vid[v.content_hash] = reg.upsert_variant(
                v.content_hash, v.name, family=v.family, encoder_bits=v.encoder_bits, predictor_bits=v.predictor_bits,
                retention_pct=v.retention_pct, retention_order=v.retention_order)
            reg.set_variant_size(vid[v.content_hash], model_id, size_mib=v.size_mib, disk_bytes=v.disk_bytes)
        bid = {b: reg.upsert_budget(b, f) for b, f in BUDGET_FIELDS.items()}
        d0 = {(r.seed, r.episode): r.init_dist for r in eps}
        reg.add_goals("wall", "wall", {"wall_x": 32, "door_y": 30}, "synthetic", [
            {"seed": s, "episode": e, "start_x": 10.0, "start_y": 10.0, "goal_x": 10.0 + d, "goal_y": 10.0,
             "layout": {"wall_x": 32, "door_y": 30}, "init_dist": d} for (s, e), d in sorted(d0.items())])
        gs = reg.goal_set("wall")
        goal_id = {(g.seed, g.episode): g.id for g in reg.goals("wall")}
        runs: dict[tuple, int] = {}
        for r in eps:
            key = (r.variant_hash, r.budget, r.seed)
            if key not in runs:
                runs[key] = reg.get_or_create_run(model_id, vid[r.variant_hash], bid[r.budget], gs.id, r.seed, n_episodes)
                reg.claim_run(runs[key], grace_s=60, code_version="0.1.0+synthetic")
            reg.record_episode(runs[key], goal_id[(r.seed, r.episode)], r.episode, success=r.success,
                               init_dist=r.init_dist, final_dist=r.final_dist, signals=r.signals)
        rng = np.random.default_rng(99)
        for r in eps:
            if r.budget != "bA" or r.variant not in NOISE_REP_VARIANTS:
                continue
            for rep in range(1, noise_reps):
                key = (r.variant_hash, r.budget, r.seed, rep)
                if key not in runs:
                    runs[key] = reg.get_or_create_run(model_id, vid[r.variant_hash], bid[r.budget], gs.id, r.seed,
                                                      n_episodes, noise_rep=rep)
                    reg.claim_run(runs[key], grace_s=60, code_version="0.1.0+synthetic")
                # a goal keeps its outcome with probability 0.7 and is redrawn otherwise
                ok = r.success if rng.random() < 0.7 else bool(rng.random() < 0.5)
                reg.record_episode(runs[key], goal_id[(r.seed, r.episode)], r.episode, success=ok,
                                   init_dist=r.init_dist, final_dist=r.final_dist, signals=r.signals)
        for run_id in runs.values():
            reg.finish_run(run_id, "done")
    finally:
        reg.close()
    return path
