"""The "Measured figures" table of docs/measurements.md, generated from one `mbq bench --json` record.

    python -m mbq.bench.figures docs/measurements.md benchmarks/results/bench-cpu.json

rewrites the lines between ``<!-- figures:start -->`` and ``<!-- figures:end -->`` in that page with
`figures_markdown(record)`; tests/test_bench_figures.py keeps the page in step with the stored
record, so every number in that table is one `mbq bench` run's, on the machine the table names.
Pure: a record (the dict of `BenchReport.to_dict()`) in, Markdown out.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from mbq.bench.measure import BREAKDOWN_KINDS
from mbq.errors import InputError

START, END = "<!-- figures:start -->", "<!-- figures:end -->"


def _mib(b: float | None) -> str:
    return "-" if b is None else f"{b / 2**20:,.1f} MiB"


def machine_line(m: dict[str, Any]) -> str:
    """One sentence naming the machine of a record."""
    vec = ", ".join(m.get("vector") or ()) or "no vector extensions reported"
    load = m.get("load")
    load_s = "" if not load else f"; load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min) at the end"
    dnn = f", oneDNN {m['onednn']}" if m.get("onednn") else ""
    return (f"{m['cpu']}, {m['cores']} cores ({vec}; torch dispatch {m['capability']}), torch {m['torch']}{dnn}, "
            f"{m['threads']} threads, Python {m['python']}{load_s}")


def figures_markdown(rec: dict[str, Any]) -> str:
    """The figures table (with its machine line) of one `mbq bench` record."""
    if rec.get("quick"):
        raise InputError("this record is from `mbq bench --quick`, whose figures say nothing about speed; "
                         "run `mbq bench --json` without --quick")
    rows: list[tuple[str, str]] = []
    for t in rec["throughput"]:
        loop = ""
        if t.get("loop_s") is not None:
            same = "bit-identical outcomes and actions" if t.get("identical") else "OUTCOMES DIFFER"
            if t.get("signals_rel_diff") is not None:
                same += f"; divergence signals within {t['signals_rel_diff']:.1e} relative"
            loop = f"; the per-episode loop {t['loop_s']:.1f} s, batched {t['speedup']:.2f}x faster ({same})"
        rows.append((f"planning at `{t['budget']}`, {t['episodes']} episodes in one batch",
                     f"{t['s_per_episode']:.2f} s/episode ({t['episodes_per_min']:.1f}/min, "
                     f"{t['batched_cpu_s'] / t['episodes']:.2f} CPU-s/episode), success {t['success_rate']:.2f}{loop}"))
    ro = rec["rollout"]
    rows.append((f"predictor rollouts of one CEM step ({ro['sequences']} sequences x {ro['horizon']} steps) vs the fp32 "
                 "2048^3 matmul peak, same process",
                 f"{rec['rollout_fraction']:.1%} of the wall-clock peak ({ro['rate'] / 1e9:.1f} of "
                 f"{rec['matmul_peak'] / 1e9:.1f} GFLOP/s), {rec['rollout_cpu_fraction']:.1%} per CPU second"))
    if rec.get("rollout_one"):
        one = rec["rollout_one"]
        rows.append((f"the same in one episode's layout ({one['sequences']} sequences)",
                     f"{one['rate'] / rec['matmul_peak']:.1%} of the peak; batching raises the rollout rate "
                     f"{rec['rollout_batching_gain']:.2f}x"))
    if rec.get("rollout_compiled"):
        c = rec["rollout_compiled"]
        rows.append((f"the same rollouts with the predictor compiled (`MBQ_COMPILE={c['mode']}`, opt-in)",
                     f"{c['rate'] / rec['matmul_peak']:.1%} of the peak, {c['cpu_rate'] / rec['matmul_peak_cpu']:.1%} "
                     f"per CPU second ({c['speedup']:.2f}x eager's wall time); compiling took {c['compile_s']:.0f} s"))
    bd = rec.get("breakdown")
    if bd:
        total = sum(bd["seconds"].values())
        shares = ", ".join(f"{k} {bd['seconds'][k] / total:.0%}" for k in BREAKDOWN_KINDS if k in bd["seconds"])
        rows.append(("where one thread's rollout time goes (torch.profiler, self CPU time)",
                     f"{shares}; the GEMMs alone run at {bd['gemm_rate'] / rec['matmul_peak_cpu']:.0%} of the peak per "
                     f"CPU second, so with every other op free the rollouts would reach "
                     f"{bd['all_free_rate'] / rec['matmul_peak_cpu']:.0%} ({total / bd['seconds']['gemm']:.2f}x faster)"))
    for v in rec.get("variants", ()):
        lr = v.get("load_ratio_vs_fp32")
        rows.append((f"variant `{v['variant']}` ({v['method']}), fresh process",
                     f"{_mib(v['disk_bytes'])} on disk, load {v['load_s'] * 1e3:.1f} ms"
                     + ("" if lr is None else f" ({lr:.2f}x fp32's)")
                     + f", {v['plan_s_per_episode']:.2f} s/episode at bA, peak RSS {_mib(v['peak_rss_bytes'])}, "
                     f"success {v['success_rate']:.2f}"))
    if rec.get("w8a8_rollout_ratio") is not None:
        rows.append(("`w8a8` vs fp32 (> 1: w8a8 faster)",
                     f"rollouts {rec['w8a8_rollout_ratio']:.2f}x, planning {rec['w8a8_plan_ratio']:.2f}x"))
    if rec.get("plan_peak_rss_bytes") is not None:
        rows.append(("peak resident memory of `mbq plan` at bA (fp32)", _mib(rec["plan_peak_rss_bytes"])))
    p = rec.get("projection")
    if p:
        per = ", ".join(f"{b} {s:.2f} s" for b, s in p["s_per_episode"].items())
        idle = "" if p.get("idle_seconds") is None else (
            f"; from CPU time {p['idle_seconds'] / 60:.1f} min on {p['cores']} cores of its own")
        rows.append((f"`{p['study']}` study projected ({p['runs']} distinct runs, {p['episodes']} episodes)",
                     f"{p['seconds'] / 60:.1f} min at {per} per episode{idle}"))
    e = rec.get("episode")
    if e:
        for path in e["paths"]:
            val = (path["verdict"] if path["s_per_episode"] is None else
                   f"{path['s_per_episode']:,.0f} s ({path['s_per_episode'] / e['original_s']:,.1f}x the original's "
                   f"{e['original_s']:.0f} s on an M4 GPU)")
            rows.append((f"{e['model']}: one `{e['budget']}` episode, {path['path']} ({path['kernel_path']})", val))
    for t in rec.get("targets", ()):
        verdict = {True: "met", False: "MISSED", None: "for the record"}[t["met"]]
        why = f" ({t['why']})" if t.get("why") and t["met"] is not True else ""
        rows.append((f"target: {t['name']}, {t['goal']}", f"**{verdict}**: {t['measured']}{why}"))
    lines = [f"Machine: {machine_line(rec['machine'])}. Model: {rec['model']}.", "",
             "| what | figure |", "|---|---|"]
    lines += [f"| {a} | {b.replace('|', '/')} |" for a, b in rows]
    return "\n".join(lines)


def rewrite(readme: str, rec: dict[str, Any]) -> str:
    """The page's text with the figures block replaced; InputError when the markers are missing."""
    if START not in readme or END not in readme:
        raise InputError(f"the page has no {START} ... {END} block to fill")
    head, rest = readme.split(START, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{figures_markdown(rec)}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m mbq.bench.figures docs/measurements.md RECORD.json", file=sys.stderr)
        return 1
    readme, record = Path(args[0]), Path(args[1])
    try:
        rec = json.loads(record.read_text())
        readme.write_text(rewrite(readme.read_text(), rec))
    except (OSError, ValueError, KeyError, InputError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
