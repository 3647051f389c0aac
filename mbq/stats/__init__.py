"""Pure statistics over mbq.records: arrays and records in, frozen result objects (with to_dict()) out.

Never imports typer, rich, sqlmodel or mbq.db. What a paired unit is and how duplicates are treated
is decided in one place, mbq.stats.units.
"""

from mbq.stats.bins import BinCell, BinsResult, default_n_bins, difficulty_bins, difficulty_bins_all, quantile_edges
from mbq.stats.mech import MECH_SIGNALS, MechResult, MechRow, mechanistic, spearman_bootstrap_ci
from mbq.stats.multiple import holm
from mbq.stats.paired import (
    DEFAULT_LEVEL,
    DEFAULT_RESAMPLES,
    DEFAULT_SEED,
    MatchupRow,
    MatchupTable,
    PairedComparison,
    PairedResult,
    PairedStats,
    bootstrap_mean_ci,
    compare_paired,
    matchups,
    paired_delta,
    paired_result,
    sign_test_p,
)
from mbq.stats.power import PowerResult, required_units, sign_test_power
from mbq.stats.runlevel import RunLevelCI, run_level_ci, run_level_summary
from mbq.stats.study import StudyRow, StudyTable, default_comparisons, study_table
from mbq.stats.units import (
    DUPLICATE_RULE,
    POOLED,
    Dedup,
    PairedUnits,
    VariantIndex,
    budgets_of,
    dedupe_episodes,
    dedupe_runs,
    mixed_rules,
    paired_units,
    rules_by_budget,
    runs_from_episodes,
    single_source,
)

__all__ = [
    "DEFAULT_LEVEL",
    "DEFAULT_RESAMPLES",
    "DEFAULT_SEED",
    "DUPLICATE_RULE",
    "MECH_SIGNALS",
    "POOLED",
    "BinCell",
    "BinsResult",
    "Dedup",
    "MatchupRow",
    "MatchupTable",
    "MechResult",
    "MechRow",
    "PairedComparison",
    "PairedResult",
    "PairedStats",
    "PairedUnits",
    "PowerResult",
    "RunLevelCI",
    "StudyRow",
    "StudyTable",
    "VariantIndex",
    "bootstrap_mean_ci",
    "budgets_of",
    "compare_paired",
    "dedupe_episodes",
    "dedupe_runs",
    "mixed_rules",
    "rules_by_budget",
    "default_comparisons",
    "default_n_bins",
    "difficulty_bins",
    "difficulty_bins_all",
    "holm",
    "matchups",
    "mechanistic",
    "paired_delta",
    "paired_result",
    "paired_units",
    "quantile_edges",
    "required_units",
    "run_level_ci",
    "run_level_summary",
    "runs_from_episodes",
    "sign_test_p",
    "single_source",
    "sign_test_power",
    "spearman_bootstrap_ci",
    "study_table",
]
