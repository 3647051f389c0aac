"""The one check of a planning request before anything is written to the registry.

`mbq plan` (through `mbq.execute.prepare_plan`), `mbq study run` and `mbq study show` (through
`mbq.study.runner.resolve_study`) hand their model, budgets, world and variants to `check_request`
first, so a mismatch is one `error:` line with the fix and the registry stays byte-identical:

- model vs world: the model's proprio and action widths are the world's (a Wall model cannot plan
  PushT goals);
- model vs budget: the budget's frameskip is the model's (a user budget that leaves frameskip out
  takes the model's: `budget_for_model`);
- variant vs model: every variant resolves on the model (a bit map naming modules the model lacks is
  refused by `mbq.quant.resolve_variant`);
- goal set vs world: a stored goal set holds goals of the world asked for.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Sequence

from mbq.errors import ConfigError, InputError


def model_frameskip(model: Any) -> int | None:
    """Env steps per model action of `model` (None when it does not say)."""
    fs = getattr(model, "frameskip", None)
    if fs is None:
        fs = getattr(getattr(model, "config", None), "frameskip", None)
    return None if fs is None else int(fs)


def budget_for_model(budget: Any, model: Any) -> Any:
    """`budget` with the model's frameskip where the user's budget left frameskip out; else unchanged.

    Shipped budgets and budgets that set frameskip keep theirs (and so their content hash)."""
    fs = model_frameskip(model)
    if getattr(budget, "frameskip_from_model", False) and fs is not None and fs != budget.frameskip:
        return replace(budget, frameskip=fs)
    return budget


def check_model_fits(model: Any, task_name: str) -> None:
    """ConfigError when a model cannot plan world `task_name`: its proprio or action width is not the
    task's (a Wall model asked to plan PushT goals, say)."""
    from mbq.env import get_task

    task = get_task(task_name)
    cfg = getattr(model, "config", None)
    proprio = getattr(cfg, "proprio_dim", None)
    action = getattr(cfg, "action_dim", getattr(model, "action_dim", None))
    want_p, want_a = len(task.proprio_index), task.action_dim
    if (proprio is not None and proprio != want_p) or (action is not None and action != want_a):
        raise ConfigError(
            f"the model takes proprio of {proprio} and actions of {action} numbers, but {task_name} has "
            f"{want_p} and {want_a}: plan {task_name} goals with a model trained on {task_name}"
        )
    img = getattr(cfg, "img_size", None)
    patch = getattr(getattr(cfg, "encoder", None), "patch_size", None)
    if img is not None and patch and img % patch:
        raise ConfigError(f"the model's image size {img} is not a multiple of its patch size {patch}")


def check_budget_fits(model: Any, budget: Any, model_label: str = "the model") -> None:
    """ConfigError when `budget` cannot drive `model`: their frameskips differ."""
    fs = model_frameskip(model)
    if fs is not None and int(budget.frameskip) != fs:
        fix = (f"set frameskip = {fs} in the budget (or leave frameskip out of a budget file: it then follows the "
               "model)" if not getattr(budget, "frameskip_from_model", False) else f"use a budget with frameskip {fs}")
        how = "" if getattr(budget, "frameskip_from_model", False) else " (a shipped budget, or one that sets it)"
        raise ConfigError(f"budget {budget.name!r} has frameskip {budget.frameskip}{how} but {model_label} takes "
                          f"{fs} env steps per action: {fix}")


def check_goal_set_world(goal_set: str, stored_env: str | None, wanted_env: str | None) -> str:
    """The world of `goal_set`: the stored set's; InputError when it holds another world's goals."""
    task = stored_env if stored_env is not None else (wanted_env or "wall")
    if wanted_env is not None and wanted_env != task:
        raise InputError(f"goal set {goal_set!r} holds {task} goals, not {wanted_env} ones; give another goal set name")
    return task


def check_request(
    model: Any,
    budgets: Sequence[Any],
    task_name: str,
    variants: Sequence[str] = (),
    *,
    model_label: str = "the model",
) -> list[Any]:
    """Check model vs world, every budget vs model and every variant vs model; returns the budgets to use
    (frameskip from the model where a user budget leaves it out). Raises an MbqError before any write."""
    from mbq.env import get_task

    get_task(task_name)  # an unknown world is named first
    check_model_fits(model, task_name)
    out = []
    for b in budgets:
        b = budget_for_model(b, model)
        check_budget_fits(model, b, model_label)
        out.append(b)
    if variants:
        from mbq.quant import resolve_variant

        for name in variants:
            resolve_variant(name, model)
    return out
