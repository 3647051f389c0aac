"""`run_bench`: the whole benchmark of `mbq bench`, as one result record.

What it measures (all in one process, except the per-variant rows, each of which runs in a fresh
child process so its peak memory is its own; see mbq.bench.child):

1. planner throughput at bA and bB: one batched `plan_episodes` call over `episodes` episodes (the
   faster of two runs);
2. at bA, the same episodes once more with one call per episode (the per-episode loop): the ratio,
   and whether both gave bit-identical outcomes;
3. one CEM step's predictor rollouts (episodes x samples sequences of goal_H steps): FLOPs counted
   analytically (mbq.bench.flops) over the best wall time, against the fp32 2048^3 matmul peak
   measured in this process at the same thread count; and the same for one episode's rollouts (the
   per-episode loop's layout), whose ratio bounds what batching episodes can gain;
4. per variant: bytes on disk of its packed artifact, `load_artifact` time (best of LOAD_ROUNDS
   interleaved rounds over all variants in one child process, with its ratio to the fp32 artifact),
   planning time per episode at bA and the peak resident memory of a child of its own;
5. w8a8 against fp32: the rollout time ratio (same inputs, interleaved rounds) and the planning-time ratio;
6. the peak resident memory of a real `mbq plan` at bA (fp32, 10 episodes), in a child process;
7. the projected wall time of the `paper` study: its distinct cells (two names of one configuration
   run once) x episodes x the measured fp32 seconds per episode of the cell's budget. Fake-quantized
   rtn variants compute exactly what fp32 computes, so fp32's time per episode stands for them;
8. seconds per bA episode of the full DINO-WM shape (random weights), fp32 and each quantized kernel
   path that passes its probe here, projected from one timed model step (mbq.bench.episode);
9. where one thread's time goes in those rollouts (torch.profiler's self CPU time: GEMMs, attention,
   LayerNorm, other ops, between ops), the GEMMs' own rate at the model's shapes, and so the most that
   fusing every other op away could give (`RolloutBreakdown`);
11. each planner at its shipped budget (bA for CEM, gd_bA, mppi_bA) on the same episodes: seconds
   per episode and success, so "CEM against GD at equal success" is a measured ratio
   (`mbq bench --planners` measures only this);
10. the three targets of issue 22 side by side (`BenchReport.targets`): rollouts >= 55 % of the
   matmul peak, the `paper` study <= 8 minutes, the DINO-WM episode beside the original's 45 s.

`quick=True` shrinks everything (tiny budgets, 2 episodes, three variants, a 256^3 matmul) for tests;
its figures say nothing about speed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch

from mbq.bench.episode import EpisodeCost, episode_cost
from mbq.bench.machine import MachineInfo, machine_info
from mbq.bench.measure import (
    BREAKDOWN_KINDS, RolloutBreakdown, RolloutRate, Throughput, matmul_peak, matmul_rates, rollout_breakdown, rollout_rate, rollout_ratio,
    throughput,
)
from mbq.errors import ConfigError, InputError, MbqError
from mbq.plan import BUILTIN_BUDGETS, Budget, get_budget
from mbq.plan.bench import bench_specs

FULL_VARIANTS = ("fp32", "fp16", "uniform_int8", "uniform_int4", "w8a8")
QUICK_VARIANTS = ("fp32", "uniform_int4", "w8a8")
QUICK_BUDGETS = {
    "bA": Budget("bA_quick", goal_H=2, opt_steps=1, max_iter=1, samples=32, topk=4),
    "bB": Budget("bB_quick", goal_H=3, opt_steps=1, max_iter=2, samples=32, topk=4),
}
# Each planner at its shipped budget (mbq.plan.budgets): CEM's bA, GD's and MPPI's at about bA's cost.
PLANNER_BENCH_BUDGETS = ("bA", "gd_bA", "mppi_bA")
QUICK_PLANNER_BUDGETS = {
    "bA": QUICK_BUDGETS["bA"],
    "gd_bA": Budget("gd_quick", goal_H=2, opt_steps=3, max_iter=1, planner="gd"),
    "mppi_bA": Budget("mppi_quick", goal_H=2, opt_steps=1, max_iter=1, samples=32, topk=4, planner="mppi"),
}
CHILD_TIMEOUT_S = 3600
TARGET_ROLLOUT_FRACTION = 0.55  # issue 22: rollouts vs the fp32 2048^3 matmul peak
TARGET_STUDY_S = 8 * 60  # issue 22: the `paper` study on 2 cores


@dataclass(frozen=True)
class Target:
    """One target: what, the measured figure in words, the goal, met (None: nothing to meet), why."""

    name: str
    measured: str
    goal: str
    met: bool | None
    why: str = ""

    def to_dict(self) -> dict:
        return asdict(self)
LOAD_ROUNDS = 7  # interleaved rounds of artifact loads (best of each)


@dataclass(frozen=True)
class VariantRow:
    """One variant's packed artifact and its planning, measured in a child process."""

    variant: str
    content_hash: str
    method: str
    disk_bytes: int
    load_s: float
    plan_s_per_episode: float
    plan_cpu_s_per_episode: float
    peak_rss_bytes: int
    success_rate: float

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class StudyProjection:
    """Projected wall time of a study from measured seconds per episode per budget."""

    study: str
    runs: int  # distinct (configuration, budget, seed) cells
    declared_runs: int
    episodes: int
    seconds: float
    s_per_episode: dict[str, float]
    cpu_seconds: float | None = None  # the same sum over process CPU seconds per episode
    cores: int | None = None

    @property
    def idle_seconds(self) -> float | None:
        """cpu_seconds / cores: the wall time if the cores were ours alone and the threads scaled."""
        return None if self.cpu_seconds is None or not self.cores else self.cpu_seconds / self.cores

    def to_dict(self) -> dict:
        return {**asdict(self), "idle_seconds": self.idle_seconds}


@dataclass(frozen=True)
class CompiledRollout:
    """One CEM step's rollouts (the same inputs as `BenchReport.rollout`) with the predictor compiled:
    mode, the best time, and the first call's wall time (compilation included)."""

    mode: str
    rate: RolloutRate
    compile_s: float
    path: str

    def to_dict(self, eager: RolloutRate | None = None) -> dict:
        out = {"mode": self.mode, **self.rate.to_dict(), "compile_s": self.compile_s, "path": self.path}
        if eager is not None:
            out["speedup"] = eager.seconds / self.rate.seconds
        return out


def compiled_rollout(model, budget: Budget, episodes: int, mode: str = "inductor", repeat: int = 3) -> CompiledRollout | None:
    """`rollout_rate` under MBQ_COMPILE=mode, after one timed call that compiles; None where the
    predictor stayed eager (no C++ compiler, or compilation failed with its one warning line)."""
    import time

    from mbq.bench.measure import planner_inputs
    from mbq.kernels.compiled import compile_env, compiled_status, inductor_available
    from mbq.kernels.paths import kernel_path

    if not inductor_available():
        return None
    with compile_env(mode):
        z0, acts = planner_inputs(model, budget, episodes)
        t0 = time.perf_counter()
        with torch.inference_mode():
            model.rollout(z0, acts)
        compile_s = time.perf_counter() - t0
        status = compiled_status(model.predictor) or ""
        if not status.startswith("compiled"):
            return None
        rate = rollout_rate(model, budget, episodes, repeat=repeat)
        return CompiledRollout(mode, rate, compile_s, kernel_path(model))


@dataclass(frozen=True)
class BenchReport:
    """Everything `mbq bench` prints. Times in seconds, sizes in bytes, rates in FLOP/s."""

    machine: MachineInfo
    model: str
    quick: bool
    episodes: int
    throughput: list[Throughput]
    matmul_peak: float
    rollout: RolloutRate
    matmul_peak_cpu: float = math.nan  # FLOP per process CPU second of the same products
    variants: list[VariantRow] = field(default_factory=list)
    w8a8_rollout_ratio: float | None = None  # fp32 rollout time / w8a8 rollout time (> 1: w8a8 faster)
    plan_peak_rss_bytes: int | None = None  # a real `mbq plan` at bA (fp32)
    projection: StudyProjection | None = None
    notes: list[str] = field(default_factory=list)
    # the same rollouts in one episode's layout (samples sequences): what the per-episode loop runs
    rollout_one: RolloutRate | None = None
    episode: EpisodeCost | None = None  # seconds per bA episode of the DINO-WM shape, per kernel path
    # the same rollouts with the predictor compiled (MBQ_COMPILE, opt-in); None: not measured
    rollout_compiled: "CompiledRollout | None" = None
    # where one thread's rollout time goes (torch.profiler), and what fusing the non-GEMM work could give
    breakdown: RolloutBreakdown | None = None
    # each planner at its shipped budget (PLANNER_BENCH_BUDGETS), on the same episodes; CEM's row is bA's
    planners: list[Throughput] = field(default_factory=list)

    def targets(self) -> list[Target]:
        """The three targets of issue 22, measured in this run (module docstring, item 10)."""
        out = []
        frac, cpu_frac = self.rollout_fraction, self.rollout_cpu_fraction
        ok = frac >= TARGET_ROLLOUT_FRACTION
        c = self.rollout_compiled
        comp = "" if c is None else (f"; compiled ({c.mode}, opt-in) {c.rate.rate / self.matmul_peak:.1%} wall, "
                                     f"{c.rate.cpu_rate / self.matmul_peak_cpu:.1%} per CPU second")
        out.append(Target(
            "rollouts / fp32 2048^3 matmul peak (this model)", f"eager {frac:.1%} wall, {cpu_frac:.1%} per CPU second{comp}",
            f">= {TARGET_ROLLOUT_FRACTION:.0%}", None if self.quick else ok,
            "" if ok else self._rollout_gap()))
        p = self.projection
        if p is not None:
            best = p.idle_seconds if p.idle_seconds is not None else p.seconds
            ok = best <= TARGET_STUDY_S
            idle = "" if p.idle_seconds is None else f"{p.idle_seconds / 60:.1f} min on {p.cores} cores of our own (CPU time / cores), "
            out.append(Target(
                f"`{p.study}` study projected ({p.episodes} episodes)", f"{idle}{p.seconds / 60:.1f} min at this run's load",
                f"<= {TARGET_STUDY_S / 60:.0f} min", None if self.quick else ok,
                "" if ok else f"fp32 planning takes {p.s_per_episode.get('bA', float('nan')):.2f} s per bA episode here; "
                f"{TARGET_STUDY_S / max(p.episodes, 1):.2f} s per episode (wall, all workers) would meet it, "
                f"{best / TARGET_STUDY_S:.2f}x faster{self._fusion_bound()}"))
        e = self.episode
        if e is not None:
            f, q = e.fp32, e.fastest_quantized
            fs = "-" if f is None or f.s_per_episode is None else f"{f.s_per_episode:,.0f} s"
            qs = "none measured" if q is None else f"{q.s_per_episode:,.0f} s ({q.path})"
            ratio = "" if f is None or not f.s_per_episode else f"; fp32 is {f.s_per_episode / e.original_s:,.1f}x the original's time"
            out.append(Target(f"{e.model}: s per {e.budget} episode on this CPU", f"fp32 {fs}, fastest quantized {qs}",
                              f"the original: {e.original_s:.0f} s/episode on an M4 GPU", None,
                              f"projected from one timed model step{ratio}"))
        return out

    def _rollout_gap(self) -> str:
        """Why the rollouts miss the target, from the measured breakdown."""
        b = self.breakdown
        if b is None:
            return "no breakdown measured"
        rest = b.total_s - b.seconds["gemm"]
        allowed = b.flops / (TARGET_ROLLOUT_FRACTION * self.matmul_peak_cpu) - b.seconds["gemm"]
        parts = ", ".join(f"{k} {b.share(k):.0%}" for k in BREAKDOWN_KINDS if k != "gemm")
        gap = (f"the other {rest / b.total_s:.0%} ({parts}) would have to shrink by {1 - allowed / rest:.0%}"
               if allowed > 0 else "even with all the rest free the target is out of reach")
        return (f"one thread spends {b.share('gemm'):.0%} of a rollout in the Linear layers' GEMMs, which run at "
                f"{b.gemm_rate / self.matmul_peak_cpu:.0%} of the peak at the model's shapes; {gap}")

    def _fusion_bound(self) -> str:
        b = self.breakdown
        if b is None:
            return ""
        return (f"; fusing away every op but the GEMMs would make the rollouts at most {b.max_speedup:.2f}x "
                "faster (one thread, measured), and planning is more than its rollouts")

    @property
    def rollout_batching_gain(self) -> float | None:
        """Rollout FLOP rate with all episodes batched / with one episode: the most that batching
        episodes can speed up the planner's model work (the rest is call overhead)."""
        return None if self.rollout_one is None else self.rollout.rate / self.rollout_one.rate

    @property
    def rollout_fraction(self) -> float:
        """Rollout FLOP/s over the matmul peak, both per wall second."""
        return self.rollout.rate / self.matmul_peak

    @property
    def rollout_cpu_fraction(self) -> float:
        """The same per process CPU second (unchanged by other processes taking turns on the cores)."""
        return self.rollout.cpu_rate / self.matmul_peak_cpu

    def variant(self, name: str) -> VariantRow | None:
        return next((v for v in self.variants if v.variant == name), None)

    def w8a8_plan_ratio(self) -> float | None:
        """fp32 planning time per episode / w8a8's (> 1: w8a8 faster)."""
        a, b = self.variant("fp32"), self.variant("w8a8")
        return None if a is None or b is None else a.plan_s_per_episode / b.plan_s_per_episode

    def load_ratio(self, name: str) -> float | None:
        """load time of `name`'s artifact / the fp32 artifact's (<= 1: no slower)."""
        a, b = self.variant("fp32"), self.variant(name)
        return None if a is None or b is None else b.load_s / a.load_s

    def to_dict(self) -> dict:
        return {
            "machine": self.machine.to_dict(),
            "model": self.model,
            "quick": self.quick,
            "episodes": self.episodes,
            "throughput": [t.to_dict() for t in self.throughput],
            "planners": planner_dicts(self.planners),
            "matmul_peak": self.matmul_peak,
            "rollout": self.rollout.to_dict(),
            "rollout_fraction": self.rollout_fraction,
            "matmul_peak_cpu": self.matmul_peak_cpu,
            "rollout_cpu_fraction": self.rollout_cpu_fraction,
            "rollout_one": None if self.rollout_one is None else self.rollout_one.to_dict(),
            "rollout_batching_gain": self.rollout_batching_gain,
            "rollout_compiled": None if self.rollout_compiled is None else self.rollout_compiled.to_dict(self.rollout),
            "breakdown": None if self.breakdown is None else self.breakdown.to_dict(),
            "variants": [
                {**v.to_dict(), "load_ratio_vs_fp32": self.load_ratio(v.variant)} for v in self.variants
            ],
            "w8a8_rollout_ratio": self.w8a8_rollout_ratio,
            "w8a8_plan_ratio": self.w8a8_plan_ratio(),
            "plan_peak_rss_bytes": self.plan_peak_rss_bytes,
            "projection": None if self.projection is None else self.projection.to_dict(),
            "episode": None if self.episode is None else self.episode.to_dict(),
            "targets": [t.to_dict() for t in self.targets()],
            "notes": list(self.notes),
        }


def check_device(device: str) -> torch.device:
    """torch.device for 'cpu' or 'cuda[:i]'; ConfigError when CUDA is asked for but not available."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"unknown device {device!r}; valid: cpu, cuda") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        why = "this torch build has no CUDA support" if torch.version.cuda is None else "no CUDA device is visible"
        raise ConfigError(f"--device cuda: CUDA is not available ({why}, torch {torch.__version__}); use --device cpu")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"unknown device {device!r}; valid: cpu, cuda")
    return dev


def resolve_bench_model(ref: str, folder: Path | None):
    """(model on CPU in eval mode, checkpoint folder children can load (None without a folder),
    description, note).

    ref: 'default', a checkpoint path, or a preset name (random weights, seed 0). When 'default' is
    not installed yet, a random wall-small stands in and the description says so.
    """
    from mbq.model import PRESETS, build_model, load_model, save_checkpoint

    note = ""
    if ref in PRESETS and not Path(ref).exists():
        model, desc = build_model(ref, seed=0), f"preset {ref} (random weights)"
    else:
        try:
            model = load_model(ref)
            desc = f"{ref} (weights {str(model.info.get('weight_hash', '?'))[:12]})"
        except MbqError as e:
            if ref != "default":
                raise
            model = build_model("wall-small", seed=0)
            desc = "wall-small, random weights"
            note = f"the default model is not installed ({e}); a random wall-small stands in (same speed)"
    model = model.eval()
    ckpt = None if folder is None else save_checkpoint(model, folder / "model")
    return model, ckpt, desc, note


def _run_child(request: dict, folder: Path, tag: str) -> dict:
    req_path, out_path = folder / f"{tag}.request.json", folder / f"{tag}.result.json"
    req_path.write_text(json.dumps(request))
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", str(request.get("threads", torch.get_num_threads())))
    proc = subprocess.run(
        [sys.executable, "-m", "mbq.bench.child", str(req_path), str(out_path)],
        capture_output=True, text=True, env=env, timeout=CHILD_TIMEOUT_S, check=False,
    )
    if proc.returncode != 0 or not out_path.exists():
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-3:]
        raise InputError(f"benchmark child {tag} failed (exit {proc.returncode}): {' | '.join(tail)}")
    return json.loads(out_path.read_text())


def variant_rows(
    model, ckpt: Path, names: tuple[str, ...], budget: Budget, episodes: int, folder: Path, *,
    device: str = "cpu", on_row: Callable[[VariantRow], None] | None = None,
) -> list[VariantRow]:
    """Write each variant's packed artifact; time all their loads in one child process (interleaved
    rounds, best of each), then load and plan with each in a fresh child process of its own."""
    from mbq.quant import resolve_variant, write_artifact

    written = {}
    for name in names:
        rv = resolve_variant(name, model)
        written[name] = (rv, write_artifact(model, rv, folder / f"artifact-{name}"))
    threads = torch.get_num_threads()
    loads = _run_child(
        {"mode": "loads", "model": str(ckpt), "artifacts": {n: str(i.folder) for n, (_, i) in written.items()},
         "threads": threads, "rounds": LOAD_ROUNDS},
        folder, "loads",
    )["load_s"]
    rows = []
    for name, (rv, info) in written.items():
        res = _run_child(
            {"mode": "variant", "model": str(ckpt), "artifact": str(info.folder), "budget": budget.to_dict(),
             "episodes": episodes, "threads": threads, "device": device, "load_repeat": 1},
            folder, f"variant-{name}",
        )
        row = VariantRow(
            variant=name, content_hash=rv.content_hash, method=rv.method, disk_bytes=info.disk_bytes,
            load_s=loads[name], plan_s_per_episode=res["plan_s"] / res["episodes"],
            plan_cpu_s_per_episode=res["plan_cpu_s"] / res["episodes"], peak_rss_bytes=res["peak_rss_bytes"],
            success_rate=res["success_rate"],
        )
        rows.append(row)
        if on_row is not None:
            on_row(row)
    return rows


def plan_peak_rss(ckpt: Path, budget: Budget, episodes: int, folder: Path) -> int:
    """Peak resident bytes of `mbq plan --variant fp32` under `budget` (episodes of one seed), in a child."""
    budgets = folder / "budgets.toml"
    s = budget.settings()
    lines = [f"[budgets.{budget.name}]"] + [
        f"{k} = {json.dumps(v)}" for k, v in s.items()  # JSON scalars are TOML scalars (true, 1.0, "none")
    ]
    budgets.write_text("\n".join(lines) + "\n")
    args = ["plan", "--model", str(ckpt), "--variant", "fp32", "--budget", budget.name, "--seed", "1",
            "--episodes", str(episodes), "--db", str(folder / "rss.db")]
    if budget.name not in BUILTIN_BUDGETS:
        args += ["--budgets", str(budgets)]
    res = _run_child({"mode": "cli", "args": args, "threads": torch.get_num_threads()}, folder, "plan-rss")
    if res["exit_code"] != 0:
        raise InputError(f"mbq plan (for its memory) exited with {res['exit_code']}")
    return int(res["peak_rss_bytes"])


def project_study(
    study: str, model, s_per_episode: dict[str, float], cpu_s_per_episode: dict[str, float] | None = None,
    cores: int | None = None,
) -> StudyProjection:
    """Projected wall time of a study: its distinct cells x episodes x seconds per episode of the
    cell's budget (s_per_episode maps budget names to measured seconds); the same over CPU seconds
    when cpu_s_per_episode is given."""
    from mbq.quant import resolve_variant
    from mbq.study.spec import load_study

    spec = load_study(study)
    declared = spec.cells()
    hashes: dict[str, str] = {}
    seen: set[tuple[str, str, int]] = set()
    seconds, cpu, episodes = 0.0, 0.0, 0
    for c in declared:
        if c.variant not in hashes:
            hashes[c.variant] = resolve_variant(c.variant, model).content_hash
        key = (hashes[c.variant], c.budget, c.seed)
        if key in seen:
            continue
        seen.add(key)
        if c.budget not in s_per_episode:
            raise ConfigError(f"study {study!r} uses budget {c.budget!r}, which the benchmark did not time")
        seconds += c.episodes * s_per_episode[c.budget]
        if cpu_s_per_episode is not None:
            cpu += c.episodes * cpu_s_per_episode[c.budget]
        episodes += c.episodes
    return StudyProjection(spec.name, len(seen), len(declared), episodes, seconds, dict(s_per_episode),
                           None if cpu_s_per_episode is None else cpu, cores)


def run_bench(
    model_ref: str = "default",
    *,
    device: str = "cpu",
    quick: bool = False,
    episodes: int | None = None,
    variants: tuple[str, ...] | None = None,
    study: str = "paper",
    progress: Callable[[str], None] | None = None,
) -> BenchReport:
    """Run the benchmark (see the module docstring) and return its record.

    device 'cuda' runs the GPU comparison instead (`run_gpu_bench`). Raises ConfigError for an
    unavailable device.
    """
    dev = check_device(device)
    if dev.type == "cuda":
        raise ConfigError("use run_gpu_bench for --device cuda")
    say = progress or (lambda msg: None)
    n = episodes or (2 if quick else 10)
    names = variants or (QUICK_VARIANTS if quick else FULL_VARIANTS)
    budgets = {k: (QUICK_BUDGETS[k] if quick else get_budget(k)) for k in ("bA", "bB")}
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="mbq-bench-") as tmp:
        folder = Path(tmp)
        model, ckpt, desc, note = resolve_bench_model(model_ref, folder)
        if note:
            notes.append(note)
        specs = bench_specs(n)
        say("warming up")
        throughput(model, budgets["bA"], specs[:1])
        say(f"planner at {budgets['bA'].name}: batched, then the per-episode loop")
        reps = 1 if quick else 2  # best of two: the first run on a machine just freed can be much slower
        t_a = throughput(model, budgets["bA"], specs, loop=True, repeat=reps)
        say(f"planner at {budgets['bB'].name}")
        t_b = throughput(model, budgets["bB"], specs, repeat=reps)
        planners = [t_a] + planner_throughput(model, specs, quick=quick, repeat=reps, progress=say,
                                              names=PLANNER_BENCH_BUDGETS[1:])
        say("matmul peak and rollout FLOP rate")
        peak_n = 256 if quick else 2048
        peak, peak_cpu = matmul_rates("cpu", peak_n)
        roll = rollout_rate(model, budgets["bA"], n, repeat=1 if quick else 3)
        roll_one = rollout_rate(model, budgets["bA"], 1, repeat=1 if quick else 3)
        say("where one thread's rollout time goes (torch.profiler)")
        breakdown = rollout_breakdown(model, budgets["bA"], n)
        comp = None
        if not quick:
            say("the same rollouts with the predictor compiled (MBQ_COMPILE=inductor; compiling takes a minute or two)")
            comp = compiled_rollout(model, budgets["bA"], n)
        p2, c2 = matmul_rates("cpu", peak_n)  # best of before and after: drift on a shared machine
        peak, peak_cpu = max(peak, p2), max(peak_cpu, c2)
        rows: list[VariantRow] = []
        ratio = None
        if names:
            say("variants (one child process each)")
            rows = variant_rows(model, ckpt, tuple(names), budgets["bA"], n, folder,
                                on_row=lambda r: say(f"  {r.variant}: {r.plan_s_per_episode:.2f} s/episode"))
            if "w8a8" in names:
                from mbq.quant import apply_variant, resolve_variant

                w8 = apply_variant(model, resolve_variant("w8a8", model))
                t_fp, t_w8 = rollout_ratio([model, w8], budgets["bA"], n, repeat=1 if quick else 3)
                ratio = t_fp / t_w8
        say("mbq plan peak memory")
        rss = plan_peak_rss(ckpt, budgets["bA"], n, folder)
        s_ep = {"bA": t_a.s_per_episode, "bB": t_b.s_per_episode}
        cpu_ep = {"bA": t_a.batched_cpu_s / t_a.episodes, "bB": t_b.batched_cpu_s / t_b.episodes}
        cores = min(torch.get_num_threads(), machine_info("cpu").cores)
        proj = project_study(study, model, s_ep, cpu_ep, cores)
        say("DINO-WM shape: one model step per kernel path")
        episode = dinowm_episode_cost(quick=quick, progress=say)
        if quick:
            notes.append("--quick: tiny budgets and 2 episodes; the figures show the code runs, not its speed")
    return BenchReport(
        machine=machine_info("cpu"), model=desc, quick=quick, episodes=n, throughput=[t_a, t_b], matmul_peak=peak,
        matmul_peak_cpu=peak_cpu, rollout=roll, rollout_one=roll_one, variants=rows, w8a8_rollout_ratio=ratio, plan_peak_rss_bytes=rss, projection=proj, notes=notes,
        episode=episode, rollout_compiled=comp, breakdown=breakdown, planners=planners,
    )


def planner_throughput(model, specs, *, quick: bool = False, repeat: int = 1, names=PLANNER_BENCH_BUDGETS,
                       progress: Callable[[str], None] | None = None) -> list[Throughput]:
    """Each named shipped budget's batched planning of `specs` (the fastest of `repeat`), in order."""
    say = progress or (lambda msg: None)
    out = []
    for name in names:
        b = QUICK_PLANNER_BUDGETS[name] if quick else get_budget(name)
        say(f"planner {b.planner} at {b.name}")
        out.append(throughput(model, b, specs, repeat=repeat))
    return out


def planner_dicts(rows: list[Throughput]) -> list[dict]:
    """JSON rows of the planner comparison: each Throughput with its planner and its time against CEM's."""
    first = rows[0].s_per_episode if rows else math.nan
    out = []
    for r in rows:
        name = next((n for n, q in QUICK_PLANNER_BUDGETS.items() if q.name == r.budget), r.budget)
        planner = get_budget(name).planner if name in PLANNER_BENCH_BUDGETS else "?"
        out.append({**r.to_dict(), "planner": planner, "s_per_episode": r.s_per_episode,
                    "time_vs_first": r.s_per_episode / first})
    return out


@dataclass(frozen=True)
class PlannerReport:
    """`mbq bench --planners`: each planner's seconds per episode and success at its shipped budget."""

    machine: MachineInfo
    model: str
    episodes: int
    planners: list[Throughput]
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"machine": self.machine.to_dict(), "model": self.model, "episodes": self.episodes,
                "planners": planner_dicts(self.planners), "notes": list(self.notes)}


def run_planner_bench(model_ref: str = "default", *, quick: bool = False, episodes: int | None = None,
                      progress: Callable[[str], None] | None = None) -> PlannerReport:
    """Only the planner comparison: bA, gd_bA and mppi_bA (tiny ones with quick) on the same episodes."""
    n = episodes or (2 if quick else 10)
    model, _ckpt, desc, note = resolve_bench_model(model_ref, None)
    specs = bench_specs(n)
    (progress or (lambda m: None))("warming up")
    throughput(model, QUICK_PLANNER_BUDGETS["bA"] if quick else get_budget("bA"), specs[:1])
    rows = planner_throughput(model, specs, quick=quick, repeat=1 if quick else 2, progress=progress)
    notes = [note] if note else []
    if quick:
        notes.append("--quick: tiny budgets and 2 episodes; the figures show the code runs, not its speed")
    return PlannerReport(machine_info("cpu"), desc, n, rows, notes)


def dinowm_episode_cost(model_ref: str = "dinowm", *, quick: bool = False, progress: Callable[[str], None] | None = None) -> EpisodeCost:
    """Seconds per bA episode of the full DINO-WM shape (random weights), per kernel path
    (mbq.bench.episode). quick: the tiny preset under a tiny budget, to check the code runs."""
    from mbq.model import build_model

    if quick:
        return episode_cost(build_model("tiny", seed=0).eval(), "preset tiny (--quick)", QUICK_BUDGETS["bA"],
                            rows=8, repeat=0, progress=progress)
    model, _, desc, _ = resolve_bench_model(model_ref, None)
    return episode_cost(model, desc, get_budget("bA"), progress=progress)


@dataclass(frozen=True)
class EpisodeReport:
    """`mbq bench --model dinowm`: the machine and the DINO-WM episode's cost per kernel path."""

    machine: MachineInfo
    episode: EpisodeCost
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"machine": self.machine.to_dict(), "episode": self.episode.to_dict(), "notes": list(self.notes)}


def run_episode_bench(model_ref: str = "dinowm", *, quick: bool = False,
                      progress: Callable[[str], None] | None = None) -> EpisodeReport:
    """Only item 8 of the module docstring, for a large model (`mbq bench --model dinowm`)."""
    cost = dinowm_episode_cost(model_ref, quick=quick, progress=progress)
    return EpisodeReport(machine_info("cpu"), cost)


@dataclass(frozen=True)
class GpuReport:
    """`mbq bench --device cuda`: seconds per episode at bA for fp32 and fp16 compute on one GPU."""

    machine: MachineInfo
    model: str
    budget: str
    episodes: int
    fp32: Throughput
    fp16: Throughput
    matmul_peak: float
    notes: list[str] = field(default_factory=list)
    # fp16 with the predictor through torch.compile (Inductor), and the kernel path it really took
    fp16_compiled: Throughput | None = None
    compiled_path: str = ""

    def to_dict(self) -> dict:
        return {"machine": self.machine.to_dict(), "model": self.model, "budget": self.budget,
                "episodes": self.episodes, "fp32": self.fp32.to_dict(), "fp16": self.fp16.to_dict(),
                "fp16_compiled": None if self.fp16_compiled is None else self.fp16_compiled.to_dict(),
                "compiled_path": self.compiled_path, "matmul_peak": self.matmul_peak, "notes": list(self.notes)}


def run_gpu_bench(
    model_ref: str = "dinowm", *, device: str = "cuda", quick: bool = False, episodes: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> GpuReport:
    """Plan `episodes` (10) benchmark episodes at bA on the GPU with fp32 and with fp16 compute
    (the model cast to half precision), each after a one-episode warm-up."""
    dev = check_device(device)
    say = progress or (lambda msg: None)
    n = episodes or (2 if quick else 10)
    budget = QUICK_BUDGETS["bA"] if quick else get_budget("bA")
    model, _, desc, note = resolve_bench_model(model_ref, None)
    specs = bench_specs(n)
    model = model.to(dev)
    out = {}
    for label, m in (("fp32", model), ("fp16", None)):
        if m is None:
            m = model.half()
        say(f"{label}: warm-up, then {n} episodes at {budget.name}")
        throughput(m, budget, specs[:1])
        out[label] = throughput(m, budget, specs)
    from mbq.kernels.compiled import compile_env
    from mbq.kernels.paths import kernel_path

    compiled, cpath = None, ""
    if dev.type == "cuda":  # on the CPU the compiled path is measured by `mbq bench` itself
        with compile_env("inductor"):  # the warm-up compiles; a failure leaves it eager, with one warning line
            say(f"fp16, predictor compiled: warm-up, then {n} episodes at {budget.name}")
            throughput(m, budget, specs[:1])
            compiled = throughput(m, budget, specs)
            cpath = kernel_path(m)
    peak = matmul_peak(str(dev), 256 if quick else 4096)
    return GpuReport(machine_info(str(dev)), desc, budget.name, n, out["fp32"], out["fp16"], peak,
                     [note] if note else [], compiled, cpath)


__all__ = [
    "BenchReport",
    "EpisodeReport",
    "Target",
    "dinowm_episode_cost",
    "run_episode_bench",
    "GpuReport",
    "StudyProjection",
    "VariantRow",
    "check_device",
    "plan_peak_rss",
    "project_study",
    "resolve_bench_model",
    "run_bench",
    "run_gpu_bench",
    "variant_rows",
]

