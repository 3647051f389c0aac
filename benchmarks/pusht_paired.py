"""Two PushT models planned on the same episodes, compared paired (issue 21's model choice).

    .venv/bin/python benchmarks/pusht_paired.py --a A.json [A2.json ...] --b B.json [B2.json ...]
        [--label-a NAME] [--label-b NAME]

Each side is one or more `--json` files of benchmarks/pusht_model_targets.py (for instance the two
halves of a 50-episode run made by two processes with `--first 0` and `--first 25`, or a stopped
run's finished chunks); a side's files are joined by episode number. The two sides must share the
budget, the seed and the chunk size (one chunk is one oracle batch, so a different chunking is a
different measurement) and are compared on the episodes both hold: success counts, the discordant
pairs, the exact sign test and the paired score interval of the difference in success
(mbq.stats.paired_delta, as `mbq stats paired` computes it). Figures only.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mbq.errors import InputError, MbqError
from mbq.stats import paired_delta

SHARED = ("budget", "seed", "chunk")


def load_side(paths: list[str]) -> tuple[dict, dict[int, bool]]:
    """The side's shared settings and {episode: model success}, from pusht_model_targets JSON files."""
    meta: dict = {}
    outcome: dict[int, bool] = {}
    for p in paths:
        try:
            d = json.loads(Path(p).read_text())
        except (OSError, ValueError) as e:
            raise InputError(f"cannot read {p}: {e}") from None
        if not isinstance(d, dict) or "model_rows" not in d or "episodes" not in d:
            raise InputError(f"{p} is not a --json file of pusht_model_targets.py with the model's rows")
        this = {k: d.get(k) for k in SHARED + ("weight_hash",)}
        for k, v in this.items():
            if meta.setdefault(k, v) != v:
                raise InputError(f"{p}: {k} {v!r} differs from the side's other files ({meta[k]!r})")
        # pusht_model_targets writes `first` and a count; a merged file may list the episodes instead.
        first = d.get("first", 0)
        eps = d["episodes"] if isinstance(d["episodes"], list) else range(first, first + d["episodes"])
        for e, row in zip(eps, d["model_rows"]):
            if e in outcome and outcome[e] != bool(row["success"]):
                raise InputError(f"{p}: episode {e} appears twice on one side with different outcomes")
            outcome[int(e)] = bool(row["success"])
    return meta, outcome


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", nargs="+", required=True, help="pusht_model_targets.py --json files of model A")
    ap.add_argument("--b", nargs="+", required=True, help="the same for model B")
    ap.add_argument("--label-a", default=None, help="default: A's weight hash (12 characters)")
    ap.add_argument("--label-b", default=None)
    args = ap.parse_args()
    try:
        meta_a, ya = load_side(args.a)
        meta_b, yb = load_side(args.b)
        for k in SHARED:
            if meta_a[k] != meta_b[k]:
                raise InputError(f"the two sides differ in {k} ({meta_a[k]!r} against {meta_b[k]!r}): not paired")
        common = sorted(set(ya) & set(yb))
        if not common:
            raise InputError("the two sides share no episode")
    except MbqError as e:
        raise SystemExit(f"error: {e}") from None
    la = args.label_a or str(meta_a["weight_hash"] or "A")[:12]
    lb = args.label_b or str(meta_b["weight_hash"] or "B")[:12]
    a = np.array([ya[e] for e in common], dtype=np.int64)
    b = np.array([yb[e] for e in common], dtype=np.int64)
    st = paired_delta(a, b)
    print(f"budget {meta_a['budget']}, seed {meta_a['seed']}, chunks of {meta_a['chunk']}; "
          f"{len(common)} paired episodes ({common[0]}..{common[-1]})")
    print(f"{la}: {int(a.sum())}/{len(a)} = {st.success_a:.2f}    {lb}: {int(b.sum())}/{len(b)} = {st.success_b:.2f}")
    print(f"only {la}: {st.a_only}   only {lb}: {st.b_only}   both: {st.both}   neither: {st.neither}")
    print(f"difference {st.delta:+.2f}, {st.level:.0%} paired score interval [{st.ci_low:+.2f}, {st.ci_high:+.2f}], "
          f"exact sign test p = {st.p_sign:.3g}")
    only_a = [e for e, x, y in zip(common, a, b) if x and not y]
    only_b = [e for e, x, y in zip(common, a, b) if y and not x]
    print(f"episodes only {la} solves: {only_a}")
    print(f"episodes only {lb} solves: {only_b}")
    left = sorted(set(ya) ^ set(yb))
    if left:
        print(f"left out (on one side only): {left}")


if __name__ == "__main__":
    main()
