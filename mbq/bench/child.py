"""The measuring child process: one fresh interpreter per measurement, so peak memory is its own.

    python -m mbq.bench.child REQUEST.json RESULT.json

REQUEST is {"mode": "variant", ...} (load a packed artifact and plan with it), {"mode": "loads", ...}
(time `load_artifact` of several artifacts in interleaved rounds, so every variant's load time is
measured under the same conditions and their ratios mean something) or {"mode": "cli", "args": [...]}
(run one mbq command in-process, e.g. `plan`). RESULT gets the figures plus the process's peak
resident memory: ru_maxrss of RUSAGE_SELF (KiB on Linux) and VmHWM from /proc/self/status where it
exists.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path


def peak_rss_bytes() -> int:
    """This process's peak resident set size in bytes (VmHWM, else ru_maxrss)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(rss if sys.platform == "darwin" else rss * 1024)


def _variant(req: dict) -> dict:
    import torch

    from mbq.bench.measure import sync, throughput
    from mbq.model import load_model
    from mbq.plan import Budget
    from mbq.plan.bench import bench_specs
    from mbq.quant import load_artifact

    torch.set_num_threads(int(req["threads"]))
    device = req.get("device", "cpu")
    rss_start = peak_rss_bytes()
    template = load_model(req["model"])
    rss_template = peak_rss_bytes()
    loads = []
    model = None
    for _ in range(int(req.get("load_repeat", 3))):
        del model
        t = time.perf_counter()
        model = load_artifact(Path(req["artifact"]), template)
        loads.append(time.perf_counter() - t)
    model = model.to(device)
    budget = Budget(**req["budget"])
    specs = bench_specs(int(req["episodes"]))
    if req.get("warmup", True):
        throughput(model, budget, specs[:1])
    sync(device)
    r = throughput(model, budget, specs)
    return {
        "load_s": min(loads),
        "load_first_s": loads[0],
        "plan_s": r.batched_s,
        "plan_cpu_s": r.batched_cpu_s,
        "episodes": r.episodes,
        "success_rate": r.success_rate,
        "rss_start_bytes": rss_start,
        "rss_template_bytes": rss_template,
    }


def _loads(req: dict) -> dict:
    import torch

    from mbq.model import load_model
    from mbq.quant import load_artifact

    torch.set_num_threads(int(req["threads"]))
    template = load_model(req["model"])
    folders = {name: Path(f) for name, f in req["artifacts"].items()}
    for f in folders.values():
        load_artifact(f, template)  # untimed: file cache, first-call costs
    best = {name: float("inf") for name in folders}
    for _ in range(int(req.get("rounds", 7))):
        for name, f in folders.items():
            t = time.perf_counter()
            model = load_artifact(f, template)
            best[name] = min(best[name], time.perf_counter() - t)
            del model
    return {"load_s": best}


def _cli(req: dict) -> dict:
    from mbq.cli import main as cli_main

    sys.argv = ["mbq", *req["args"]]
    t = time.perf_counter()
    code = 0
    try:
        cli_main()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    return {"exit_code": code, "wall_s": time.perf_counter() - t}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    req = json.loads(Path(argv[0]).read_text())
    out = {"variant": _variant, "loads": _loads, "cli": _cli}[req["mode"]](req)
    out["peak_rss_bytes"] = peak_rss_bytes()
    Path(argv[1]).write_text(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
