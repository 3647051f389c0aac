"""Every stored episode of this registry's own runs as one flat record with its full provenance, for
scripts: `mbq export episodes` writes them as CSV or JSON lines, and `load_episodes` returns them to
Python as plain dicts (or, with pandas installed, as a DataFrame via `episodes_frame`).

    from mbq.export import load_episodes, episodes_frame
    rows = load_episodes("mbq.db")                 # list of dicts, one per episode (FIELDS order)
    df = episodes_frame("mbq.db", budget="bA")      # the same as a pandas DataFrame (pandas optional)

Each record holds: the run (id, state, attempt, code version of its last claim), the model (name, weight
hash), the variant (name, content hash), the budget (name, content hash, settings as JSON), the goal
set (name, layout), seed, episode, the CEM noise seed, the start and goal states, the outcome
(success, distances, final state, MPC iterations, env steps, forward passes, the episode's share of
its batch's seconds), every divergence signal as `signal.<name>`, and the executed actions (JSON list
of [ax, ay] raw env actions), or "not recorded" for an episode stored before mbq kept them, then the
world (`task`: "wall", "pusht") and its whole start, goal and final states as JSON lists (start_x ..
final_y keep their first two numbers: the Wall's dot, PushT's agent).
Imported outcomes (`mbq import`) carry no such provenance and are not exported here.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Sequence

from mbq.errors import InputError

if TYPE_CHECKING:
    from mbq.db import Registry

NOT_RECORDED = "not recorded"

FIELDS: tuple[str, ...] = (
    "run_id", "run_state", "run_attempt", "code_version",
    "model", "model_hash",
    "variant", "variant_hash",
    "budget", "budget_hash", "budget_settings",
    "goal_set", "layout",
    "seed", "noise_rep", "episode", "noise_seed",
    "start_x", "start_y", "goal_x", "goal_y", "init_dist",
    "success", "final_dist", "final_x", "final_y",
    "mpc_iters", "env_steps", "forward_passes", "wall_time_s_batch_share",
    "episode_attempt", "stored_at",
    "actions",
    # environment-independent (migration 8): the world, and its whole states as JSON lists
    "task", "start_state", "goal_state", "final_state",
)


def load_episodes(
    db: str | Path = "mbq.db",
    *,
    budget: str | None = None,
    variant: str | None = None,
    goal_set: str | None = None,
    model: str | None = None,
) -> list[dict[str, Any]]:
    """Every stored episode of the registry at `db` as a plain dict (keys: FIELDS, then the sorted
    `signal.<name>` keys), ordered by (budget, variant, goal set, seed, episode). Read-only.

    budget, goal_set: names; variant: a name, alias or content-hash prefix; model: a name or weight hash.
    """
    from mbq.db import open_registry

    reg = open_registry(db, readonly=True)
    try:
        return _records(reg, budget=budget, variant=variant, goal_set=goal_set, model=model)
    finally:
        reg.close()


def episodes_frame(db: str | Path = "mbq.db", **filters: Any):
    """`load_episodes` as a pandas DataFrame (pandas is optional: install it with `pip install pandas`)."""
    try:
        import pandas as pd
    except ImportError:
        raise InputError("episodes_frame needs pandas: `pip install pandas` (load_episodes needs nothing)") from None
    return pd.DataFrame(load_episodes(db, **filters))


def _records(reg: Registry, *, budget=None, variant=None, goal_set=None, model=None) -> list[dict[str, Any]]:
    from mbq.plan import episode_noise_seed

    details = reg.episode_details(budget=budget, variant=variant, goal_set=goal_set, model=model)
    names = sorted({k for d in details for k in d.signals})
    out = []
    for d in details:
        run, ep, goal = d.run, d.episode, d.goal
        acts = ep.executed_actions()
        rec: dict[str, Any] = {
            "run_id": run.id, "run_state": run.state, "run_attempt": run.attempt, "code_version": run.code_version,
            "model": d.model, "model_hash": d.model_hash,
            "variant": d.variant, "variant_hash": d.variant_hash,
            "budget": d.budget, "budget_hash": d.budget_hash, "budget_settings": _canonical(d.budget_settings),
            "goal_set": d.goal_set, "layout": _canonical(goal.layout),
            "seed": run.seed, "noise_rep": run.noise_rep, "episode": ep.episode,
            # stored with the episode since migration 5; for older episodes recomputed with the current rule
            "noise_seed": ep.noise_seed if ep.noise_seed is not None else episode_noise_seed(d.goal_set, run.seed, ep.episode, run.noise_rep),
            "start_x": goal.start_x, "start_y": goal.start_y, "goal_x": goal.goal_x, "goal_y": goal.goal_y,
            "init_dist": ep.init_dist,
            "success": bool(ep.success), "final_dist": ep.final_dist, "final_x": ep.final_x, "final_y": ep.final_y,
            "mpc_iters": ep.mpc_iters, "env_steps": ep.env_steps, "forward_passes": ep.forward_passes,
            "wall_time_s_batch_share": ep.wall_time_s, "episode_attempt": ep.attempt, "stored_at": ep.created_at,
            "actions": NOT_RECORDED if acts is None else json.dumps(acts.tolist()),
            "task": ep.task or d.env,
            "start_state": json.dumps(list(goal.start_state) if goal.start_state else [goal.start_x, goal.start_y]),
            "goal_state": json.dumps(list(goal.goal_state) if goal.goal_state else [goal.goal_x, goal.goal_y]),
            "final_state": ep.final_state_json or (None if ep.final_x is None else json.dumps([ep.final_x, ep.final_y])),
        }
        for n in names:
            rec[f"signal.{n}"] = d.signals.get(n)
        out.append(rec)
    out.sort(key=lambda r: (r["budget"], r["variant"], r["goal_set"], r["model"], r["seed"], r["episode"]))
    return out


def _canonical(obj: Any) -> str:
    """JSON text as the registry stores it (sorted keys, no spaces)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def write_csv(records: Sequence[dict[str, Any]], fh: io.TextIOBase) -> None:
    """CSV with a header row; None is an empty cell, the actions a JSON list (or "not recorded")."""
    keys = list(records[0]) if records else list(FIELDS)
    w = csv.DictWriter(fh, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if v is None else v) for k, v in r.items()})


def write_jsonl(records: Iterable[dict[str, Any]], fh: io.TextIOBase) -> None:
    """One JSON object per line; the actions as a JSON list (or the string "not recorded")."""
    import math

    for r in records:
        doc = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
        if isinstance(doc.get("actions"), str) and doc["actions"] != NOT_RECORDED:
            doc["actions"] = json.loads(doc["actions"])
        for k in ("budget_settings", "layout"):
            if isinstance(doc.get(k), str):
                doc[k] = json.loads(doc[k])
        fh.write(json.dumps(doc, allow_nan=False, default=str) + "\n")


__all__ = ["FIELDS", "NOT_RECORDED", "episodes_frame", "load_episodes", "write_csv", "write_jsonl"]
