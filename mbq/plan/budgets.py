"""Planner budgets as data: named, frozen, validated, content-hashed.

A budget holds every planner setting that is kept fixed within a comparison. The built-in budgets
are the study's bA and bB, the strict replication's lighter bB (`bB_light`) and DINO-WM's own Wall
defaults (`dinowm`), each under the original's judging rules and as `<name>_nooracle` and
`<name>_anystep` (see `RULE_SUFFIXES`), and DINO-WM's PushT settings (`pusht`) with a cheaper PushT
study budget (`pusht_study`), under the original's rules only. Users add budgets in TOML, in the same form a study file uses::

    [budgets.tiny]        # one table per budget; the table name is the budget name
    goal_H = 2            # planning horizon in model steps (required)
    opt_steps = 1         # CEM optimisation steps per MPC iteration (required)
    max_iter = 1          # MPC iterations (required)
    samples = 16          # optional, default 300
    topk = 4              # optional, default 30
    var_scale = 1.0       # optional, default 1.0 (initial CEM std in the normalised action space)
    alpha = 1.0           # optional, default 1.0 (weight of the proprio term in the objective)
    success_at = "iteration_end"  # optional: "iteration_end" (default, the original's) or "any_step"
    oracle_stop = "none"  # optional: "none" (default), "batch" (the original's) or "episode"
    frameskip = 5         # optional: must equal the model's; left out, it is the model's (5 for mbq's own)
    planner = "cem"       # optional: "cem" (default), "gd" (DINO-WM's gradient planner) or "mppi"

The gradient planner (`planner = "gd"`, mbq.plan.gd) reads `lr` (default 1.0), `action_noise` (0.003),
`sample_type` ("randn" or "zero") and `eval_every` (10); it plans one action sequence per episode, so
`samples`, `topk` and `var_scale` must stay at their defaults. MPPI (`planner = "mppi"`, mbq.plan.mppi)
reads `samples`, `topk` (its elites), `var_scale`, `mppi_temperature` (0.5), `momentum` (0.1), `min_std`
(0.05) and `max_std` (2.0). A setting of another planner than the budget's must stay at its default
(`ConfigError` otherwise), so one budget never carries settings it does not use.

A file without a `[budgets]` table may also list the budgets as top-level tables (`[tiny]`).

A budget's identity is its `content_hash`, computed from the settings only, never from the name, so
two names of the same settings are recognisably the same budget. A setting added after hash version 2
is listed in `_ADDED_LATER` with its default and left out of the hash while it holds that default, so
adding a setting never changes the hash of an existing budget.

The two judging rules (both part of the identity; reference: dino-wm.md section 3):
- `success_at`: "iteration_end" judges success on the state at the end of each MPC iteration (after
  goal_H * frameskip executed env steps), as the original does; "any_step" (mbq before version 2 of the
  budget hash) latches success at the first executed env step within the success radius, so a dot that
  passes through the goal and leaves counts.
- `oracle_stop`: the early stop that runs CEM's current mean plans in the TRUE environment after every
  optimisation step. "none": never (the planner then uses no privileged information); "batch": the
  original's rule, CEM stops once every episode of the batch it plans together succeeds (in mbq the
  batch is one run: a (seed, episode range) cell, so it is fixed by the study; an episode's outcome
  then depends on the other episodes of its run); "episode": each episode stops once its own mean
  plan succeeds. A registry made before these settings existed stored `oracle_stop = true/false`
  meaning ("any_step", "episode" / "none"): see `legacy_settings` (mbq.records.legacy_budget_settings).
"""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from mbq.errors import ConfigError, UnknownNameError
from mbq.records import budget_rules as rules_of  # noqa: F401  (re-exported by mbq.plan)
from mbq.records import legacy_budget_settings as legacy_settings  # noqa: F401

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_INT_FIELDS = ("goal_H", "opt_steps", "max_iter", "samples", "topk", "frameskip", "eval_every")
_FLOAT_FIELDS = ("var_scale", "alpha", "lr", "action_noise", "mppi_temperature", "momentum", "min_std", "max_std")
# Upper bounds catch typos (a horizon of 9000) before they turn into hours of planning.
_LIMITS = {"goal_H": 1000, "opt_steps": 10_000, "max_iter": 10_000, "samples": 1_000_000, "topk": 1_000_000, "frameskip": 100, "eval_every": 10_000}
_HASH_VERSION = 2
SUCCESS_AT = ("iteration_end", "any_step")
ORACLE_STOP = ("none", "batch", "episode")
PLANNERS = ("cem", "gd", "mppi")
SAMPLE_TYPES = ("randn", "zero")
# Settings added after hash version 2, with the default under which they are left out of the hash
# (and out of `settings()`): every budget made before planners existed keeps its hash and its
# stored settings. The defaults are the originals': DINO-WM's GD (conf/planner/mpc_gd.yaml:
# lr 1, action_noise 0.003, sample_type randn, eval_every 10) and TD-MPC2's MPPI (its temperature 0.5
# as mppi_temperature, min_std 0.05, max_std 2) with TD-MPC's momentum 0.1.
_PLANNER_DEFAULTS: dict[str, Any] = {
    "planner": "cem",
    "lr": 1.0,
    "action_noise": 0.003,
    "sample_type": "randn",
    "eval_every": 10,
    "mppi_temperature": 0.5,
    "momentum": 0.1,
    "min_std": 0.05,
    "max_std": 2.0,
}
_ADDED_LATER: dict[str, Any] = dict(_PLANNER_DEFAULTS)
# The settings each planner reads besides the shared ones (goal_H, opt_steps, max_iter, alpha, the
# judging rules, frameskip); every other planner-specific setting must hold its default.
PLANNER_SETTINGS: dict[str, tuple[str, ...]] = {
    "cem": ("samples", "topk", "var_scale"),
    "gd": ("lr", "action_noise", "sample_type", "eval_every"),
    "mppi": ("samples", "topk", "var_scale", "mppi_temperature", "momentum", "min_std", "max_std"),
}
_SPECIFIC = ("samples", "topk", "var_scale", "lr", "action_noise", "sample_type", "eval_every",
             "mppi_temperature", "momentum", "min_std", "max_std")


@dataclass(frozen=True)
class Budget:
    """Planner settings held fixed per comparison.

    Attributes:
        name: display name (not part of the identity; see `content_hash`).
        goal_H: planning horizon in model actions (each model action = `frameskip` env steps).
        opt_steps: CEM optimisation steps per MPC iteration.
        max_iter: maximum number of MPC iterations (plan, execute the whole plan, replan).
        samples: CEM candidates per episode and step (candidate 0 is the current mean).
        topk: number of elites; must be >= 2 so that their std is defined, and <= samples.
        var_scale: initial CEM std in the normalised action space (the mean starts at 0).
        alpha: weight of the proprio-embedding MSE in the last-frame objective.
        success_at: where success is judged: "iteration_end" (the state after each MPC iteration's
            goal_H * frameskip env steps) or "any_step" (the first env step within the radius).
        oracle_stop: ground-truth early stop of CEM: "none", "batch" (stop once every episode of the
            planned batch succeeds in the real environment) or "episode" (each episode on its own).
        frameskip: env steps per model action; must match the world model.
        planner: "cem" (mbq.plan.cem), "gd" (DINO-WM's gradient planner, mbq.plan.gd) or "mppi"
            (mbq.plan.mppi); `opt_steps` counts each planner's optimisation steps.
        lr, action_noise, sample_type, eval_every: the gradient planner's step size, the std of the
            Gaussian noise added to the actions after each step, its initial actions ("randn": N(0, 1);
            "zero": the normalised zero env action) and how often (in steps) it consults the oracle.
        mppi_temperature, momentum, min_std, max_std: MPPI's weighting of the elites (TD-MPC2's
            `temperature`: weights exp(-mppi_temperature * (cost - best cost)), so larger is greedier; 0
            weighs them equally), the
            share of the previous mean kept at each step, and the bounds of its std.
    """

    name: str
    goal_H: int
    opt_steps: int
    max_iter: int
    samples: int = 300
    topk: int = 30
    var_scale: float = 1.0
    alpha: float = 1.0
    success_at: str = "iteration_end"
    oracle_stop: str = "none"
    frameskip: int = 5
    planner: str = "cem"
    lr: float = 1.0
    action_noise: float = 0.003
    sample_type: str = "randn"
    eval_every: int = 10
    mppi_temperature: float = 0.5
    momentum: float = 0.1
    min_std: float = 0.05
    max_std: float = 2.0
    # a user budget that does not set frameskip takes its model's (`mbq.preflight.budget_for_model`); not a
    # setting: never hashed, stored or compared
    frameskip_from_model: bool = field(default=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        where = f"budget {self.name!r}"
        if not isinstance(self.name, str) or not _NAME_RE.match(self.name):
            raise ConfigError(f"budget name must be letters, digits, '_', '-', '.' (got {self.name!r})")
        for f in _INT_FIELDS:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{where}: {f} must be an integer (got {v!r})")
            if not 1 <= v <= _LIMITS[f]:
                raise ConfigError(f"{where}: {f} must be in [1, {_LIMITS[f]}] (got {v})")
        for f in _FLOAT_FIELDS:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{where}: {f} must be a number (got {v!r})")
            if v != v or v in (float("inf"), float("-inf")):
                raise ConfigError(f"{where}: {f} must be finite (got {v})")
            # Store floats as floats so 1 and 1.0 give one content hash.
            object.__setattr__(self, f, float(v))
        if self.var_scale <= 0:
            raise ConfigError(f"{where}: var_scale must be > 0 (got {self.var_scale})")
        if self.alpha < 0:
            raise ConfigError(f"{where}: alpha must be >= 0 (got {self.alpha})")
        if isinstance(self.oracle_stop, bool):
            raise ConfigError(
                f"{where}: oracle_stop must be one of {', '.join(ORACLE_STOP)} (got {self.oracle_stop!r}; "
                "the old `true` meant \"episode\" with success_at = \"any_step\", `false` meant \"none\")"
            )
        if self.oracle_stop not in ORACLE_STOP:
            raise ConfigError(f"{where}: oracle_stop must be one of {', '.join(ORACLE_STOP)} (got {self.oracle_stop!r})")
        if self.success_at not in SUCCESS_AT:
            raise ConfigError(f"{where}: success_at must be one of {', '.join(SUCCESS_AT)} (got {self.success_at!r})")
        if self.topk < 2:
            raise ConfigError(f"{where}: topk must be >= 2 so the elites' std is defined (got {self.topk})")
        if self.topk > self.samples:
            raise ConfigError(f"{where}: topk ({self.topk}) must not exceed samples ({self.samples})")
        if self.planner not in PLANNERS:
            raise ConfigError(f"{where}: planner must be one of {', '.join(PLANNERS)} (got {self.planner!r})")
        if self.sample_type not in SAMPLE_TYPES:
            raise ConfigError(f"{where}: sample_type must be one of {', '.join(SAMPLE_TYPES)} (got {self.sample_type!r})")
        if self.lr <= 0:
            raise ConfigError(f"{where}: lr must be > 0 (got {self.lr})")
        if self.action_noise < 0:
            raise ConfigError(f"{where}: action_noise must be >= 0 (got {self.action_noise})")
        if self.mppi_temperature < 0:
            raise ConfigError(f"{where}: mppi_temperature must be >= 0 (got {self.mppi_temperature})")
        if not 0 <= self.momentum < 1:
            raise ConfigError(f"{where}: momentum must be in [0, 1) (got {self.momentum})")
        if not 0 < self.min_std <= self.max_std:
            raise ConfigError(f"{where}: need 0 < min_std <= max_std (got {self.min_std}, {self.max_std})")
        defaults = {f.name: f.default for f in fields(self)}
        stray = [k for k in _SPECIFIC if k not in PLANNER_SETTINGS[self.planner] and getattr(self, k) != defaults[k]]
        if stray:
            raise ConfigError(
                f"{where}: {', '.join(stray)} {'is' if len(stray) == 1 else 'are'} not read by the "
                f"{self.planner} planner (it reads {', '.join(PLANNER_SETTINGS[self.planner])}); remove "
                f"{'it' if len(stray) == 1 else 'them'} or set planner"
            )

    def settings(self) -> dict[str, Any]:
        """The settings without the name (what the content hash covers).

        The planner settings (added after hash version 2, so also in `_ADDED_LATER`) appear only where
        they differ from their default, so a CEM budget's settings are what they were before planners existed.
        """
        d = asdict(self)
        d.pop("name")
        d.pop("frameskip_from_model")
        return {k: v for k, v in d.items() if not (k in _PLANNER_DEFAULTS and v == _PLANNER_DEFAULTS[k])}

    @property
    def content_hash(self) -> str:
        """sha256 hex of the settings (name excluded), stable across processes and versions of Python.

        Settings in `_ADDED_LATER` are left out while they hold their default value.
        """
        return settings_hash(self.settings())

    @property
    def rules(self) -> str:
        """The judging rules as one label, e.g. "iteration_end/batch" (success_at/oracle_stop)."""
        return f"{self.success_at}/{self.oracle_stop}"

    @property
    def env_steps_per_iter(self) -> int:
        """Env steps executed per MPC iteration (goal_H model actions x frameskip)."""
        return self.goal_H * self.frameskip

    @property
    def rollouts_per_step(self) -> int:
        """Action sequences each episode pushes through the model per optimisation step."""
        return 1 if self.planner == "gd" else self.samples

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict including the name (later settings at their default left out, as in `settings`)."""
        return {"name": self.name, **self.settings()}

    @classmethod
    def from_dict(cls, name: str, table: Mapping[str, Any], where: str | None = None) -> "Budget":
        """Build from a TOML/JSON table; unknown or missing keys raise ConfigError naming `where`."""
        where = where or f"budget {name!r}"
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: expected a table of settings, got {type(table).__name__}")
        allowed = [f.name for f in fields(cls) if f.name not in ("name", "frameskip_from_model")]
        extra = sorted(set(table) - set(allowed) - {"name"})
        if extra:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(extra)}; valid: {', '.join(allowed)}")
        if "name" in table and table["name"] != name:
            raise ConfigError(f"{where}: 'name' = {table['name']!r} disagrees with the table name {name!r}")
        missing = [k for k in ("goal_H", "opt_steps", "max_iter") if k not in table]
        if missing:
            raise ConfigError(f"{where}: missing required key(s) {', '.join(missing)}")
        kw = {k: v for k, v in table.items() if k != "name"}
        kw["frameskip_from_model"] = "frameskip" not in table
        try:
            return cls(name=name, **kw)
        except ConfigError as e:
            raise ConfigError(f"{where}: {_strip_prefix(str(e))}") from None


def settings_hash(settings: Mapping[str, Any]) -> str:
    """The content hash of a budget's settings (name excluded); see `Budget.content_hash`."""
    d = {k: v for k, v in settings.items() if not (k in _ADDED_LATER and v == _ADDED_LATER[k])}
    payload = json.dumps({"v": _HASH_VERSION, **d}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(payload.encode()).hexdigest()


def _strip_prefix(msg: str) -> str:
    return msg.split(": ", 1)[1] if msg.startswith("budget ") and ": " in msg else msg


_SHIPPED = (
    ("bA", dict(goal_H=9, opt_steps=2, max_iter=2)),
    ("bB", dict(goal_H=12, opt_steps=3, max_iter=3)),
    # The strict replication's lighter bB.
    ("bB_light", dict(goal_H=12, opt_steps=2, max_iter=2)),
    # DINO-WM's own Wall defaults (horizon 5, 10 CEM steps), with max_iter capped at 10.
    ("dinowm", dict(goal_H=5, opt_steps=10, max_iter=10)),
)
# Each shipped budget in three rule sets: the original's (success at iteration end, batch oracle
# stop) under the plain name; `_nooracle`: iteration end, no ground truth inside the planner;
# `_anystep`: mbq's rules before hash version 2 (success at any env step, per-episode oracle stop).
RULE_SUFFIXES = {"": ("iteration_end", "batch"), "_nooracle": ("iteration_end", "none"), "_anystep": ("any_step", "episode")}
BUILTIN_BUDGETS: dict[str, Budget] = {
    name + suffix: Budget(name + suffix, **kw, success_at=sa, oracle_stop=os_)
    for suffix, (sa, os_) in RULE_SUFFIXES.items()
    for name, kw in _SHIPPED
}
# PushT, under the original's rules only (success at iteration end, batch oracle stop):
# `pusht` is DINO-WM's conf/plan_pusht.yaml (300 samples, top 30, horizon 5, 30 CEM steps, var_scale 1,
# alpha 1); its max_iter is unbounded, capped here at 10 MPC rounds (250 env steps, under the 300 its gym
# id declares). `pusht_study` is a cheaper study budget: a third of the samples and CEM steps, 6 rounds.
BUILTIN_BUDGETS.update(
    {
        b.name: b
        for b in (
            Budget("pusht", goal_H=5, opt_steps=30, max_iter=10, success_at="iteration_end", oracle_stop="batch"),
            Budget("pusht_study", goal_H=5, opt_steps=10, max_iter=6, samples=100, topk=10,
                   success_at="iteration_end", oracle_stop="batch"),
        )
    }
)


# Budgets of the other planners, under the original's rules (success at iteration end, batch oracle
# stop); kept apart from BUILTIN_BUDGETS (the CEM budgets) and found by `get_budget` and `budget_names`:
# - `gd_dinowm`: DINO-WM's conf/planner/mpc_gd.yaml on the Wall defaults' horizon (goal_H 5, lr 1,
#   action_noise 0.003, randn initial actions, 1000 gradient steps, the oracle every 10), max_iter 10 as
#   `dinowm`;
# - `gd_bA`: the gradient planner at about bA's cost per episode: bA's horizon and MPC iterations, 60
#   gradient steps (measured: 0.9x bA's seconds per episode on 10 episodes of the default model; 30 steps
#   took 0.58x), DINO-WM's noise, start and oracle interval, lr 10: on the default model DINO-WM's lr 1
#   barely moves the actions from their random start (seed-99 goals at horizon 5: lr 1 planned 1/16,
#   lr 10 8/16, lr 30 4/16, CEM 9/16; chosen there, never on a study's evaluation seeds);
# - `mppi_bA`: MPPI at exactly bA's model cost (bA's horizon, samples, elites, steps and iterations), with
#   mppi_temperature 20: TD-MPC2's 0.5 multiplies its values, whose scale is not mbq's objective's (at 0.5
#   the elites' weights are nearly equal); 20 was chosen on seed-99 goals (8/12 against 5/12 at 0.5, bA
#   7/12), never on a study's evaluation seeds.
PLANNER_BUDGETS: dict[str, Budget] = {
    b.name: b
    for b in (
        Budget("gd_dinowm", goal_H=5, opt_steps=1000, max_iter=10, planner="gd", eval_every=10,
               success_at="iteration_end", oracle_stop="batch"),
        Budget("gd_bA", goal_H=9, opt_steps=60, max_iter=2, planner="gd", lr=10.0, eval_every=10,
               success_at="iteration_end", oracle_stop="batch"),
        Budget("mppi_bA", goal_H=9, opt_steps=2, max_iter=2, planner="mppi", mppi_temperature=20.0,
               success_at="iteration_end", oracle_stop="batch"),
    )
}


def budgets_from_tables(tables: Mapping[str, Any], source: str = "<budgets>") -> dict[str, Budget]:
    """Budgets from a mapping name -> settings table (as parsed from TOML). Raises ConfigError."""
    if not isinstance(tables, Mapping):
        raise ConfigError(f"{source}: expected a table of budgets, got {type(tables).__name__}")
    out: dict[str, Budget] = {}
    for name, table in tables.items():
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ConfigError(f"{source}: budget name must be letters, digits, '_', '-', '.' (got {name!r})")
        out[name] = Budget.from_dict(name, table, where=f"{source}: [budgets.{name}]")
    return out


def load_budgets(path: str | Path) -> dict[str, Budget]:
    """Read user budgets from a TOML file (format in the module docstring).

    Returns name -> Budget in file order. Raises ConfigError for unreadable files, TOML syntax
    errors (with tomllib's line and column), unknown keys, missing keys or invalid values; where a
    budget's table can be found in the text, the message names its line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read budget file {path}: {e}") from None
    return parse_budgets(text, source=str(path))


def parse_budgets(text: str, source: str = "<string>") -> dict[str, Budget]:
    """Parse budget TOML text; see `load_budgets`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: malformed budget file: {e}") from None
    if "budgets" in data:
        tables, prefix = data["budgets"], "budgets."
    else:
        tables, prefix = data, ""
        stray = [k for k, v in data.items() if not isinstance(v, dict)]
        if stray:
            raise ConfigError(
                f"{source}: top-level key(s) {', '.join(stray)} outside a budget table; "
                "write each budget as a table such as [budgets.NAME]"
            )
    if not isinstance(tables, dict):
        raise ConfigError(f"{source}: [budgets] must be a table of budget tables")
    if not tables:
        raise ConfigError(f"{source}: no budgets defined; add a table such as [budgets.NAME]")
    out: dict[str, Budget] = {}
    for name, table in tables.items():
        line = _table_line(text, prefix, name)
        where = f"{source}{f':{line}' if line else ''}: [{prefix}{name}]"
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ConfigError(f"{where}: budget name must be letters, digits, '_', '-', '.'")
        out[name] = Budget.from_dict(name, table, where=where)
    return out


def _table_line(text: str, prefix: str, name: str) -> int | None:
    """1-based line of the `[prefix+name]` header, for error messages (None when not found)."""
    pat = re.compile(r"^\s*\[\s*" + re.escape(prefix.rstrip(".")) + (r"\s*\.\s*" if prefix else "") + r"[\"']?" + re.escape(name) + r"[\"']?\s*\]")
    for i, ln in enumerate(text.splitlines(), 1):
        if pat.match(ln):
            return i
    return None


def budget_names(extra: Mapping[str, Budget] | None = None) -> list[str]:
    """Built-in (CEM) names first, then user names; the other planners' shipped budgets are
    `PLANNER_BUDGETS` (named in the hint of an unknown-budget error)."""
    return list(BUILTIN_BUDGETS) + [n for n in (extra or {}) if n not in BUILTIN_BUDGETS and n not in PLANNER_BUDGETS]


def get_budget(name: str, extra: Mapping[str, Budget] | None = None) -> Budget:
    """The budget called `name`, among the built-ins and `extra` (user budgets, e.g. from `load_budgets`).

    A user budget may reuse a built-in name only with identical settings (otherwise two different
    plans would be stored under one name): that raises ConfigError. An unknown name raises
    UnknownNameError listing the valid names.
    """
    extra = dict(extra or {})
    shipped = {**BUILTIN_BUDGETS, **PLANNER_BUDGETS}
    for n, b in extra.items():
        if n in shipped and b.content_hash != shipped[n].content_hash:
            raise ConfigError(f"user budget {n!r} redefines the built-in budget of that name; pick another name")
    if name in shipped:
        return shipped[name]
    if name in extra:
        return extra[name]
    raise UnknownNameError(
        "budget", name, budget_names(extra),
        f"other planners' shipped budgets: {', '.join(PLANNER_BUDGETS)}; or define it in a budget TOML file",
    )
