"""Study files: parsing, validation and expansion into cells.

A study file is TOML::

    [study]
    name = "demo"                 # required
    description = "..."
    model = "default"             # model reference (name, path or "default")
    goal_set = "wall"             # goal set name; goals are made on demand
    env = "wall"                  # the world its goals are drawn in (a registered task: "wall", "pusht")
    episodes = 10                 # paired episodes per cell
    sequential = false            # true: `mbq study run` plans the declared comparisons in looks
    baseline = "fp32"             # the report pairs every variant against it first (a stage's variant)

    [budgets.tiny]                # optional user budgets, same fields as mbq.plan.Budget
    goal_H = 3
    ...

    [[stage]]
    name = "frontier"
    budgets = ["bA"]
    seeds = [1, 2, 3]             # or seeds = 3 for 1..3
    variants = ["fp32", "uniform_int4", "mixed_int4"]
    episodes = 10                 # optional, overrides [study].episodes

    [[comparison]]                # optional; default: the study's standard comparisons
    a = "mixed_int4"
    b = "uniform_int4"
    budget = "bA"                 # optional: one budget (default: every budget both are planned at)
    delta = 0.2                   # optional design: smallest difference of interest (success rate)
    alpha = 0.05                  #   two-sided level (default 0.05)
    power = 0.8                   #   power wanted at delta (default 0.8)
    discordance = 0.25            #   prior discordance rate (share of pairs exactly one succeeds)
    max_pairs = 120               #   cap on pairs (default: the last look, else the pairs needed)
    looks = [30, 60, 90, 120]     #   pairs at each look of `mbq study run --sequential`

A comparison declared in the study file is a declared (pre-registered) question; the report marks
every other comparison it shows as exploratory. `delta` and `discordance` go together.

    [report]
    formats = ["markdown"]        # "markdown" and/or "latex"
    out = "report"                # relative to the study's output folder, never outside it

This module only parses names; resolving variants to content hashes (so two names of one
configuration run once) happens when the study is executed against a model.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from mbq.errors import ConfigError, UnknownNameError

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "studies"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")
_REPORT_FORMATS = ("markdown", "latex")


@dataclass(frozen=True)
class Cell:
    """One planned unit of work: a variant under a budget for one seed, `episodes` paired episodes."""

    stage: str
    variant: str
    budget: str
    seed: int
    episodes: int


@dataclass(frozen=True)
class Stage:
    name: str
    variants: tuple[str, ...]
    budgets: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int

    def cells(self) -> list[Cell]:
        return [
            Cell(self.name, v, b, s, self.episodes) for b in self.budgets for v in self.variants for s in self.seeds
        ]


@dataclass(frozen=True)
class Comparison:
    """A declared comparison A vs B, optionally with its design (see the module docstring)."""

    a: str
    b: str
    budget: str | None = None
    delta: float | None = None
    alpha: float = 0.05
    power: float = 0.8
    discordance: float | None = None
    max_pairs: int | None = None
    looks: tuple[int, ...] = ()

    @property
    def designed(self) -> bool:
        """A smallest difference and a discordance prior are declared (power and pairs can be computed)."""
        return self.delta is not None and self.discordance is not None

    @property
    def label(self) -> str:
        return f"{self.a} vs {self.b}" + (f" @ {self.budget}" if self.budget else "")


@dataclass(frozen=True)
class StudySpec:
    """A parsed, validated study file."""

    name: str
    description: str
    model: str
    goal_set: str
    stages: tuple[Stage, ...]
    budgets: dict[str, dict[str, Any]] = field(default_factory=dict)  # user budget tables, raw
    comparisons: tuple[Comparison, ...] = ()
    report_formats: tuple[str, ...] = ("markdown",)
    report_out: str = "report"
    source: str = ""
    env: str = "wall"  # the world of the goal set
    sequential: bool = False  # `mbq study run` plans the declared comparisons in looks (as with --sequential)
    baseline: str = "fp32"  # the report pairs every variant against it first

    def cells(self) -> list[Cell]:
        """Every declared cell, in stage order; the same (variant, budget, seed) declared twice appears once."""
        seen: set[tuple[str, str, int]] = set()
        out: list[Cell] = []
        for st in self.stages:
            for c in st.cells():
                key = (c.variant, c.budget, c.seed)
                if key not in seen:
                    seen.add(key)
                    out.append(c)
        return out

    @property
    def variants(self) -> list[str]:
        return list(dict.fromkeys(v for st in self.stages for v in st.variants))

    @property
    def budget_names(self) -> list[str]:
        return list(dict.fromkeys(b for st in self.stages for b in st.budgets))

    def report_dir(self, base: Path) -> Path:
        """The report folder under `base`; `report_out` was checked not to escape it."""
        return base / self.report_out


def list_shipped_studies() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def load_study(ref: str | Path) -> StudySpec:
    """Load a study by shipped name (`list_shipped_studies`: `demo`, `paper`, `pusht-demo`, ...) or by path to a TOML file."""
    path = Path(ref)
    # A bare name is a shipped study unless a file of that name exists (a folder called `paper` in the
    # working directory, such as a study's own output, must not hide the shipped `paper`).
    if not path.suffix and not path.is_file():
        shipped = SHIPPED_DIR / f"{ref}.toml"
        if not shipped.exists():
            raise UnknownNameError("study", str(ref), list_shipped_studies(), "or give a path to a .toml file")
        path = shipped
    if not path.is_file():
        raise UnknownNameError("study", str(ref), list_shipped_studies(), "or give a path to a .toml file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read study file {path}: {e}") from None
    return parse_study(text, source=str(path))


def parse_study(text: str, source: str = "<string>") -> StudySpec:
    """Parse study TOML text. Raises ConfigError (with the line for syntax errors)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: malformed study file: {e}") from None
    where = f"{source}"
    _only_keys(data, {"study", "stage", "budgets", "comparison", "report"}, where)
    study = _table(data.get("study"), f"{where}: [study]")
    _only_keys(study, {"name", "description", "model", "goal_set", "env", "episodes", "sequential", "baseline"},
               f"{where}: [study]")
    sequential = study.get("sequential", False)
    if not isinstance(sequential, bool):
        raise ConfigError(f"{where}: [study].sequential: expected true or false (got {sequential!r})")
    env = _name(study.get("env", "wall"), f"{where}: [study].env")
    name = _name(study.get("name"), f"{where}: [study].name")
    default_eps = _pos_int(study.get("episodes", 10), f"{where}: [study].episodes", hi=100_000)
    stages_raw = data.get("stage")
    if not isinstance(stages_raw, list) or not stages_raw:
        raise ConfigError(f"{where}: a study needs at least one [[stage]] table")
    stages = []
    for i, st in enumerate(stages_raw):
        w = f"{where}: stage {i + 1}"
        st = _table(st, w)
        _only_keys(st, {"name", "variants", "budgets", "seeds", "episodes"}, w)
        seeds_raw = st.get("seeds", 1)
        if isinstance(seeds_raw, bool):
            raise ConfigError(f"{w}: seeds must be a count or a list of integers")
        if isinstance(seeds_raw, int):
            seeds = tuple(range(1, _pos_int(seeds_raw, f"{w}.seeds", hi=10_000) + 1))
        else:
            seeds = tuple(_pos_int(s, f"{w}.seeds", lo=0, hi=2**31 - 1) for s in _str_or_list(seeds_raw, f"{w}.seeds", int))
        stages.append(
            Stage(
                name=_name(st.get("name", f"stage{i + 1}"), f"{w}.name"),
                variants=tuple(_str_or_list(st.get("variants"), f"{w}.variants", str)),
                budgets=tuple(_str_or_list(st.get("budgets"), f"{w}.budgets", str)),
                seeds=tuple(dict.fromkeys(seeds)),
                episodes=_pos_int(st.get("episodes", default_eps), f"{w}.episodes", hi=100_000),
            )
        )
    budgets = _table(data.get("budgets", {}), f"{where}: [budgets]")
    for bname, b in budgets.items():
        _name(bname, f"{where}: budget name")
        _table(b, f"{where}: [budgets.{bname}]")
    comps = []
    for i, c in enumerate(data.get("comparison", []) or []):
        c = _table(c, f"{where}: comparison {i + 1}")
        comps.append(_comparison(c, f"{where}: comparison {i + 1}"))
    names = {b for st in stages for b in st.budgets}
    for i, c in enumerate(comps):
        if c.budget is not None and c.budget not in names:
            raise ConfigError(f"{where}: comparison {i + 1}.budget: {c.budget!r} is not a budget of the study's "
                              f"stages; valid: {', '.join(sorted(names))}")
    baseline = str(study.get("baseline", "fp32"))
    planned = list(dict.fromkeys(v for st in stages for v in st.variants))
    if "baseline" in study and baseline not in planned:
        raise ConfigError(f"{where}: [study].baseline: {baseline!r} is not a variant of the study's stages; "
                          f"valid: {', '.join(planned)}")
    report = _table(data.get("report", {}), f"{where}: [report]")
    _only_keys(report, {"formats", "out"}, f"{where}: [report]")
    formats = tuple(_str_or_list(report.get("formats", ["markdown"]), f"{where}: [report].formats", str))
    for f in formats:
        if f not in _REPORT_FORMATS:
            raise ConfigError(f"{where}: [report].formats: unknown format {f!r}; valid: {', '.join(_REPORT_FORMATS)}")
    out = _safe_relative(report.get("out", "report"), f"{where}: [report].out")
    return StudySpec(
        name=name,
        description=str(study.get("description", "")),
        model=str(study.get("model", "default")),
        goal_set=_name(study.get("goal_set", "wall"), f"{where}: [study].goal_set"),
        stages=tuple(stages),
        budgets={k: dict(v) for k, v in budgets.items()},
        comparisons=tuple(comps),
        report_formats=formats,
        report_out=out,
        source=source,
        env=env,
        sequential=sequential,
        baseline=baseline,
    )


_COMPARISON_KEYS = {"a", "b", "budget", "delta", "alpha", "power", "discordance", "max_pairs", "looks"}


def _comparison(c: dict, w: str) -> Comparison:
    _only_keys(c, _COMPARISON_KEYS, w)
    a, b = _name(c.get("a"), f"{w}.a"), _name(c.get("b"), f"{w}.b")
    if a == b:
        raise ConfigError(f"{w}: a and b are the same variant {a!r}")
    budget = _name(c["budget"], f"{w}.budget") if "budget" in c else None
    delta = _fraction(c["delta"], f"{w}.delta") if "delta" in c else None
    disc = _fraction(c["discordance"], f"{w}.discordance") if "discordance" in c else None
    if (delta is None) != (disc is None):
        raise ConfigError(f"{w}: give delta and discordance together (the smallest difference and the prior "
                          "discordance rate the pairs needed are computed from)")
    if delta is not None and delta > disc:
        raise ConfigError(f"{w}: delta {delta} cannot exceed the discordance rate {disc} (a difference needs "
                          "discordant pairs)")
    alpha = _fraction(c.get("alpha", 0.05), f"{w}.alpha", open_hi=True)
    power = _fraction(c.get("power", 0.8), f"{w}.power", open_hi=True)
    looks: tuple[int, ...] = ()
    if "looks" in c:
        looks = tuple(_pos_int(n, f"{w}.looks", hi=1_000_000) for n in _str_or_list(c["looks"], f"{w}.looks", int))
        if any(y <= x for x, y in zip(looks, looks[1:])):
            raise ConfigError(f"{w}.looks: pair counts must increase (got {list(looks)})")
    max_pairs = _pos_int(c["max_pairs"], f"{w}.max_pairs", hi=1_000_000) if "max_pairs" in c else None
    if looks and max_pairs is not None and looks[-1] > max_pairs:
        raise ConfigError(f"{w}: the last look ({looks[-1]} pairs) is beyond max_pairs ({max_pairs})")
    return Comparison(a, b, budget, delta, alpha, power, disc, max_pairs, looks)


def _fraction(v: Any, where: str, open_hi: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0 < v < 1 or (v == 1 and not open_hi)):
        raise ConfigError(f"{where}: expected a number in (0, {'1)' if open_hi else '1]'} (got {v!r})")
    return float(v)


def _only_keys(d: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(d) - allowed)
    if extra:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(extra)}; valid: {', '.join(sorted(allowed))}")


def _table(v: Any, where: str) -> dict:
    if v is None:
        raise ConfigError(f"{where}: missing table")
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: expected a table, got {type(v).__name__}")
    return v


def _name(v: Any, where: str) -> str:
    if not isinstance(v, str) or not _NAME_RE.match(v):
        raise ConfigError(f"{where}: expected a name of letters, digits, '_', '-', '.' (got {v!r})")
    return v


def _pos_int(v: Any, where: str, lo: int = 1, hi: int = 10**9) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{where}: expected an integer in [{lo}, {hi}] (got {v!r})")
    return v


def _str_or_list(v: Any, where: str, typ: type) -> list:
    if isinstance(v, typ) and not isinstance(v, bool):
        v = [v]
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{where}: expected a non-empty list")
    for x in v:
        if typ is str:
            _name(x, where)
        elif isinstance(x, bool) or not isinstance(x, typ):
            raise ConfigError(f"{where}: expected {typ.__name__} values (got {x!r})")
    return v


def _safe_relative(v: Any, where: str) -> str:
    """A relative path that stays inside the output folder (no absolute paths, no '..')."""
    if not isinstance(v, str) or not v.strip():
        raise ConfigError(f"{where}: expected a relative folder name")
    p = PurePosixPath(v.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or re.match(r"^[A-Za-z]:", v) or "\x00" in v:
        raise ConfigError(f"{where}: {v!r} must be a relative path inside the study's output folder (no '..', not absolute)")
    return str(p)
