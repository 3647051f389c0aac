"""Pure statistics over mbq.records: arrays and records in, frozen result objects (with to_dict()) out.

Never imports typer, rich, sqlmodel or mbq.db. What a paired unit is and how duplicates are treated
is decided in one place, mbq.stats.units.
"""

from typing import TYPE_CHECKING

# The public names and the module that defines each, imported on first use (PEP 562): the registry reads
# mbq.stats.signals on every run it closes and must not pay for scipy, which the interval modules import.
_EXPORTS = {
    "PAIRED_BOOT": "mbq.stats.intervals",
    "PAIRED_SCORE": "mbq.stats.intervals",
    "SEED_T": "mbq.stats.intervals",
    "WILSON": "mbq.stats.intervals",
    "check_level": "mbq.stats.intervals",
    "paired_score_interval": "mbq.stats.intervals",
    "seed_t_interval": "mbq.stats.intervals",
    "wilson_interval": "mbq.stats.intervals",
    "BinCell": "mbq.stats.bins",
    "BinsResult": "mbq.stats.bins",
    "default_n_bins": "mbq.stats.bins",
    "difficulty_bins": "mbq.stats.bins",
    "difficulty_bins_all": "mbq.stats.bins",
    "quantile_edges": "mbq.stats.bins",
    "DEFINITIONAL": "mbq.stats.mech",
    "MECH_SIGNALS": "mbq.stats.mech",
    "MechResult": "mbq.stats.mech",
    "MechRow": "mbq.stats.mech",
    "episode_signal": "mbq.stats.mech",
    "mechanistic": "mbq.stats.mech",
    "spearman_bootstrap_ci": "mbq.stats.mech",
    "spearman_cluster_ci": "mbq.stats.mech",
    "holm": "mbq.stats.multiple",
    "DEFAULT_LEVEL": "mbq.stats.paired",
    "DEFAULT_RESAMPLES": "mbq.stats.paired",
    "DEFAULT_SEED": "mbq.stats.paired",
    "MatchupRow": "mbq.stats.paired",
    "MatchupTable": "mbq.stats.paired",
    "PairedComparison": "mbq.stats.paired",
    "PairedResult": "mbq.stats.paired",
    "PairedStats": "mbq.stats.paired",
    "bootstrap_mean_ci": "mbq.stats.paired",
    "compare_paired": "mbq.stats.paired",
    "matchups": "mbq.stats.paired",
    "paired_delta": "mbq.stats.paired",
    "paired_result": "mbq.stats.paired",
    "sign_test_p": "mbq.stats.paired",
    "PowerResult": "mbq.stats.power",
    "required_units": "mbq.stats.power",
    "sign_test_power": "mbq.stats.power",
    "SequentialDesign": "mbq.stats.sequential",
    "SequentialResult": "mbq.stats.sequential",
    "sequential_test": "mbq.stats.sequential",
    "RunLevelCI": "mbq.stats.runlevel",
    "run_level_ci": "mbq.stats.runlevel",
    "run_level_summary": "mbq.stats.runlevel",
    "VarianceSplit": "mbq.stats.variance",
    "has_noise_reps": "mbq.stats.variance",
    "variance_components": "mbq.stats.variance",
    "variance_split": "mbq.stats.variance",
    "BASELINE": "mbq.stats.study",
    "StudyRow": "mbq.stats.study",
    "baseline_comparisons": "mbq.stats.study",
    "baseline_table": "mbq.stats.study",
    "StudyTable": "mbq.stats.study",
    "default_comparisons": "mbq.stats.study",
    "study_table": "mbq.stats.study",
    "DUPLICATE_RULE": "mbq.stats.units",
    "POOLED": "mbq.stats.units",
    "Dedup": "mbq.stats.units",
    "PairedUnits": "mbq.stats.units",
    "VariantIndex": "mbq.stats.units",
    "budgets_of": "mbq.stats.units",
    "dedupe_episodes": "mbq.stats.units",
    "dedupe_runs": "mbq.stats.units",
    "mixed_rules": "mbq.stats.units",
    "paired_units": "mbq.stats.units",
    "rules_by_budget": "mbq.stats.units",
    "runs_from_episodes": "mbq.stats.units",
    "single_source": "mbq.stats.units",
}

if TYPE_CHECKING:
    from mbq.stats.intervals import (
        PAIRED_BOOT,
        PAIRED_SCORE,
        SEED_T,
        WILSON,
        check_level,
        paired_score_interval,
        seed_t_interval,
        wilson_interval,
    )
    from mbq.stats.bins import BinCell, BinsResult, default_n_bins, difficulty_bins, difficulty_bins_all, quantile_edges
    from mbq.stats.mech import (
        DEFINITIONAL,
        MECH_SIGNALS,
        MechResult,
        MechRow,
        episode_signal,
        mechanistic,
        spearman_bootstrap_ci,
        spearman_cluster_ci,
    )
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
    from mbq.stats.sequential import SequentialDesign, SequentialResult, sequential_test
    from mbq.stats.runlevel import RunLevelCI, run_level_ci, run_level_summary
    from mbq.stats.variance import VarianceSplit, has_noise_reps, variance_components, variance_split
    from mbq.stats.study import (BASELINE, StudyRow, StudyTable, baseline_comparisons, baseline_table,
                                 default_comparisons, study_table)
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


def __getattr__(name: str):
    import importlib

    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if not name.startswith("__"):  # a submodule, as `import mbq.stats` used to make them attributes
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError:
            pass
    raise AttributeError(f"module 'mbq.stats' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = [
    "PAIRED_BOOT",
    "PAIRED_SCORE",
    "SEED_T",
    "WILSON",
    "check_level",
    "paired_score_interval",
    "seed_t_interval",
    "wilson_interval",
    "DEFAULT_LEVEL",
    "DEFINITIONAL",
    "VarianceSplit",
    "has_noise_reps",
    "variance_components",
    "variance_split",
    "episode_signal",
    "spearman_cluster_ci",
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
    "SequentialDesign",
    "SequentialResult",
    "sequential_test",
    "BASELINE",
    "StudyRow",
    "baseline_comparisons",
    "baseline_table",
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
