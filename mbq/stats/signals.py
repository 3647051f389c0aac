"""Run-level values of per-episode signals: the mean over a run's episodes, and the original's batch norm.

Pure Python (no numpy, no scipy), because the registry calls it whenever it closes a run or reads run
records; it stores per-episode signals and asks this module what a run's signals are.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

# Run-level signal -> the per-episode signal it is made of: the original's batch definitions, one
# Frobenius norm over all episodes of a run (kept only to compare with published numbers).
BATCH_SIGNALS: dict[str, str] = {
    "batch_div_visual_emb": "div_visual_emb",
    "batch_div_proprio_emb": "div_proprio_emb",
}
RUN_SIGNALS: tuple[str, ...] = tuple(BATCH_SIGNALS)


def batch_norm(norms: Iterable[float]) -> float | None:
    """The Frobenius norm over a batch from the per-episode L2 norms: sqrt(sum of their squares).

    norms: per-episode norms, any length. It grows with the number of episodes (it is not divided by
    it), as the original's batch divergence does (`mbq.plan.batch_visual_divergence` forms it from the
    planner's squared norms). None for no episodes.
    """
    vals = [float(v) for v in norms]
    return math.sqrt(sum(v * v for v in vals)) if vals else None


def batch_signals(episode_signals: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """The run-level batch signals (RUN_SIGNALS) of one run; those whose episode signal is absent are left out.

    episode_signals: per-episode signal name -> the values of the run's episodes that have it.
    """
    out = {}
    for run_signal, ep_signal in BATCH_SIGNALS.items():
        value = batch_norm(episode_signals.get(ep_signal, ()))
        if value is not None:
            out[run_signal] = value
    return out


def mean_signals(episode_signals: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """Per-signal mean over a run's episodes (signals no episode has are left out).

    episode_signals: per-episode signal name -> the values of the run's episodes that have it.
    """
    return {name: sum(vals) / len(vals) for name, vals in episode_signals.items() if len(vals)}
