"""Plain data records exchanged between the registry, the statistics and the report.

The registry (`mbq.db`) turns its table rows into these; `mbq.stats` and `mbq.report` consume them
and never touch the database. Imported outcomes from other pipelines become the same records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence, TypeVar

T = TypeVar("T")

# Families used for colours/markers and for grouping; one vocabulary everywhere.
FAMILIES = ("full", "uniform", "mixed", "asymmetric", "retention", "custom")

# Names of the per-episode divergence signals.
SIGNALS = (
    "div_visual_emb",  # per-episode L2 norm: encoder(real final obs) - predicted final latent (visual)
    "div_proprio_emb",  # same for the proprio embedding
    "visual_dist",  # mean absolute pixel difference to the goal image (0..255)
    "div_visual_emb_fpenc",  # visual divergence with the full-precision encoder on the target side
)


# The one rule for naming a stored thing (variant, model) by its hash: a prefix of at least this many of
# its hex characters. Shorter prefixes are refused everywhere (one character would match a sixteenth of all).
MIN_HASH_PREFIX = 6


def is_hash_prefix(ref: str, full_hash: str) -> bool:
    """Whether `ref` names `full_hash` by prefix (at least MIN_HASH_PREFIX characters, any case)."""
    return len(ref) >= MIN_HASH_PREFIX and full_hash.startswith(ref.lower())


def match_name(ref: str, items: Iterable[T], names: Callable[[T], Sequence[str]], full_hash: Callable[[T], str]) -> list[T]:
    """The items `ref` names: those with `ref` among their names (display name and aliases); when there
    are none, those whose hash `ref` is a prefix of (see `is_hash_prefix`). In the order given.

    The caller decides what several hits mean: a filter takes them all, a lookup of one thing takes an
    exact name's first hit and refuses an ambiguous hash prefix.
    """
    items = list(items)
    exact = [it for it in items if ref in names(it)]
    return exact or [it for it in items if is_hash_prefix(ref, full_hash(it))]


def legacy_budget_settings(settings: dict) -> dict:
    """Budget settings stored before `success_at` existed (`oracle_stop` a bool), in today's terms.

    Such budgets latched success at any env step; `oracle_stop = true` stopped each episode's CEM on
    its own: true -> (any_step, episode), false -> (any_step, none). Settings already in today's form
    are returned unchanged (as a copy).
    """
    d = dict(settings)
    if isinstance(d.get("oracle_stop", True), bool) and "success_at" not in d:
        d["oracle_stop"] = "episode" if d.get("oracle_stop", True) else "none"
        d["success_at"] = "any_step"
    return d


# The planner settings a stored budget may carry besides CEM's (mbq.plan.budgets.PLANNER_SETTINGS);
# stored budgets hold them only where they differ from their defaults.
PLANNER_SETTING_KEYS = ("lr", "action_noise", "sample_type", "eval_every", "mppi_temperature", "momentum", "min_std",
                        "max_std")


def budget_planner(settings: dict) -> str:
    """The planner of stored budget settings, with its settings that differ from their defaults, e.g. "cem",
    "gd" or "mppi (mppi_temperature=20.0)"; a budget stored without a planner key plans with CEM."""
    extra = [f"{k}={settings[k]}" for k in PLANNER_SETTING_KEYS if k in settings]
    name = str(settings.get("planner", "cem"))
    return f"{name} ({', '.join(extra)})" if extra else name


def budget_rules(settings: dict) -> str:
    """The judging rules of stored budget settings as "success_at/oracle_stop" (legacy ones translated)."""
    d = legacy_budget_settings(settings)
    return f"{d.get('success_at', 'iteration_end')}/{d.get('oracle_stop', 'none')}"


@dataclass(frozen=True)
class VariantInfo:
    """What the statistics and report need to know about a variant."""

    name: str  # the display name (first name it was registered under)
    content_hash: str  # identity: two names of one configuration share it
    family: str  # one of FAMILIES
    encoder_bits: int | None = None  # None = full precision / mixed within the group
    predictor_bits: int | None = None
    retention_pct: int | None = None  # encoder retention ladder, percent of blocks kept at fp
    retention_order: str | None = None  # "tail" or "head"
    size_mib: float | None = None  # paper's idealised packed size convention
    disk_bytes: int | None = None  # real bytes of the packed artifact
    aliases: tuple[str, ...] = ()


@dataclass(frozen=True)
class EpisodeRecord:
    """One planned (or imported) paired episode. The paired unit is (seed, episode) within a budget."""

    variant: str  # display name of the variant
    variant_hash: str
    budget: str
    seed: int
    episode: int
    success: bool
    init_dist: float  # start-goal distance in canvas pixels
    final_dist: float | None = None
    signals: dict[str, float] = field(default_factory=dict)
    source: str = "mbq"  # "mbq" or "import:<file name>"
    rules: str | None = None  # the budget's "success_at/oracle_stop" (None: not recorded, e.g. imported)
    noise_rep: int = 0  # planner-noise repetition of the same goals (0: the episode's original noise seed)


@dataclass(frozen=True)
class RunRecord:
    """Run-level summary: one (variant, budget, seed) cell."""

    variant: str
    variant_hash: str
    budget: str
    seed: int
    n_episodes: int
    success_rate: float
    mean_final_dist: float | None = None
    signals: dict[str, float] = field(default_factory=dict)  # run-level means (or imported values)
    size_mib: float | None = None
    source: str = "mbq"


@dataclass(frozen=True)
class EpisodeTask:
    """One paired episode to plan and where its result goes: plain data, picklable (a study's workers
    receive it), environment-independent (mbq.env.base.Task names the world).

    run_id, goal_id: where the result is stored; seed, episode: the paired unit; task: the world's
    registered name; start, goal: its states (tuples of floats, the task's state layout); params_json:
    the task parameters as goal sets store them (JSON text, "{}" for a world without any); noise_seed:
    the episode's CEM noise seed.
    """

    run_id: int
    goal_id: int
    seed: int
    episode: int
    task: str
    start: tuple[float, ...]
    goal: tuple[float, ...]
    params_json: str
    noise_seed: int

    def spec(self):
        """The planner's `mbq.plan.EpisodeSpec` of this episode."""
        import json

        import numpy as np

        from mbq.plan import EpisodeSpec

        return EpisodeSpec(self.task, np.array(self.start, dtype=np.float64), np.array(self.goal, dtype=np.float64),
                           json.loads(self.params_json), self.noise_seed)
