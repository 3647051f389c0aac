"""Parse the original DINO-MBQuant pipeline's three CSV formats into mbq.records.

Formats (recognised from the header; see FORMATS):
- per-episode outcomes: variant, budget_id, seed, episode_id, success, goal_distance_init [, ...]
- run summaries: variant, budget_id, seed, success_rate [, episode_success_count, model_size_mb, ...]
- mechanistic metrics: variant, budget_id, seed, success_rate, mean_state_dist, mean_div_visual_emb,
  mean_div_proprio_emb [, model_size_mb, family]

Variant names: the original's ``fp16`` was its full-precision baseline stored as FP32, so it maps to
mbq's ``fp32``; ``encfp16_<pct>`` is tail-first INT4 encoder retention (mbq ``ret<pct>_tail``);
``uniform_intB``, ``mixed_intB`` (and eEpP) keep their names. Identity is the content hash that
mbq.quant gives the mapped name, so ``encfp16_0`` and ``uniform_int4`` (and ``encfp16_100`` and
``mixed_int4``) are one configuration: rows of the later name for the same (budget, seed, episode)
are duplicates. Duplicate rule (mbq.stats.units.DUPLICATE_RULE): the first occurrence in file order
is kept, the others are dropped and reported with their line numbers.

Rows that do not parse are skipped and reported with their line numbers; a file with missing columns
or no recognisable header raises InputError. Pure: stdlib csv; mbq.quant/mbq.model only in the default
resolver, imported lazily.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import re
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from mbq.errors import InputError, MbqError
from mbq.records import EpisodeRecord, RunRecord, VariantInfo
from mbq.stats._result import Result
from mbq.stats.units import DUPLICATE_RULE, first_occurrence

EPISODES, SUMMARY, MECH = "episodes", "summary", "mech"

# kind -> (required columns, a column whose presence identifies the format, description)
FORMATS: dict[str, tuple[tuple[str, ...], str, str]] = {
    EPISODES: (
        ("variant", "budget_id", "seed", "episode_id", "success", "goal_distance_init"),
        "episode_id",
        "per-episode outcomes",
    ),
    MECH: (
        ("variant", "budget_id", "seed", "success_rate", "mean_state_dist", "mean_div_visual_emb", "mean_div_proprio_emb"),
        "mean_div_visual_emb",
        "mechanistic metrics",
    ),
    SUMMARY: (("variant", "budget_id", "seed", "success_rate"), "success_rate", "run summaries"),
}
_DETECT_ORDER = (EPISODES, MECH, SUMMARY)

_ENC_RET = re.compile(r"^encfp16_(\d+)$")
_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")

# An mbq variant name -> VariantInfo (content hash, family, bits, size); raises an MbqError if unknown.
Resolver = Callable[[str], VariantInfo]


def mbq_name(original: str) -> str:
    """The mbq variant name of one of the original's names (fp16 -> fp32, encfp16_P -> retP_tail)."""
    if original == "fp16":
        return "fp32"  # the original's "FP16" baseline stored FP32 weights
    m = _ENC_RET.match(original)
    if m:
        return f"ret{int(m.group(1))}_tail"
    return original


_DEFAULT_CACHE: dict[str, VariantInfo] = {}


def dinowm_resolver(name: str) -> VariantInfo:
    """Resolve an mbq variant name against DINO-WM's Wall model shape (built on the meta device).

    The original study quantized that model, so hashes and paper-convention sizes refer to it.
    """
    if name not in _DEFAULT_CACHE:
        from mbq.model import build_model
        from mbq.quant import resolve_variant, size_report

        model = _DEFAULT_CACHE.setdefault("__model__", build_model("dinowm", device="meta"))  # type: ignore[arg-type]
        rv = resolve_variant(name, model)
        try:
            size = float(size_report(model, rv).total_mib)
        except MbqError:
            size = None
        _DEFAULT_CACHE[name] = VariantInfo(
            name=rv.name,
            content_hash=rv.content_hash,
            family=rv.family,
            encoder_bits=rv.encoder_bits,
            predictor_bits=rv.predictor_bits,
            retention_pct=rv.retention_pct,
            retention_order=rv.retention_order,
            size_mib=size,
        )
    return _DEFAULT_CACHE[name]


# --------------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class Problem(Result):
    """A row that was skipped (or a note about one), with its 1-based line number in the file."""

    file: str
    line: int
    message: str


@dataclass(frozen=True)
class Duplicate(Result):
    """A dropped row: same (variant hash, budget, seed[, episode]) as the kept row at kept_line."""

    file: str
    line: int
    kept_line: int
    variant: str  # the original name on the dropped line
    kept_variant: str  # the original name on the kept line
    key: str
    agrees: bool  # the dropped row's outcome equals the kept one's


@dataclass(frozen=True)
class ParsedFile(Result):
    """One parsed CSV file."""

    file: str
    kind: str  # EPISODES, SUMMARY or MECH
    n_rows: int  # data rows read
    episodes: tuple[EpisodeRecord, ...]
    runs: tuple[RunRecord, ...]
    problems: tuple[Problem, ...]
    duplicates: tuple[Duplicate, ...]
    names: dict[str, str]  # original name -> content hash, for the names that resolved


@dataclass(frozen=True)
class ImportBundle(Result):
    """Everything parsed from the files of one import, ready for Registry.import_external."""

    source: str
    files: tuple[ParsedFile, ...]
    episodes: tuple[EpisodeRecord, ...]
    runs: tuple[RunRecord, ...]
    variants: tuple[VariantInfo, ...]
    notes: tuple[str, ...]
    content_hash: str  # sha256 over the files' bytes, in order
    duplicate_rule: str = DUPLICATE_RULE

    @property
    def problems(self) -> tuple[Problem, ...]:
        return tuple(p for f in self.files for p in f.problems)

    @property
    def duplicates(self) -> tuple[Duplicate, ...]:
        return tuple(d for f in self.files for d in f.duplicates)


# --------------------------------------------------------------------------------------------------
# reading


def decode(data: bytes, file: str) -> str:
    """File bytes -> text (UTF-8, a leading BOM dropped); InputError if not UTF-8."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{file}: not UTF-8 text (byte {e.start}); save the CSV as UTF-8") from None


def read_rows(text: str, file: str) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """(header, [(line number, fields)]) of CSV text; InputError on CSV syntax errors or no header."""
    reader = csv.reader(io.StringIO(text, newline=""), strict=False)
    rows: list[tuple[int, list[str]]] = []
    header: list[str] | None = None
    try:
        for fields in reader:
            if not fields or all(not f.strip() for f in fields):
                continue
            if header is None:
                header = [h.strip() for h in fields]
                continue
            rows.append((reader.line_num, fields))
    except csv.Error as e:
        raise InputError(f"{file}: CSV syntax error at line {reader.line_num}: {e}") from None
    if header is None:
        raise InputError(f"{file}: empty file (no header line)")
    return header, rows


def detect_kind(header: Sequence[str], file: str) -> str:
    """Which of the original's formats a header belongs to; InputError if none."""
    cols = set(header)
    for kind in _DETECT_ORDER:
        if FORMATS[kind][1] in cols:
            return kind
    sig = "; ".join(f"{FORMATS[k][1]} ({FORMATS[k][2]})" for k in _DETECT_ORDER)
    raise InputError(f"{file}: cannot tell which of the original pipeline's formats this is; its header has none of: {sig}")


def check_columns(header: Sequence[str], kind: str, file: str) -> None:
    """InputError naming every required column of `kind` missing from header."""
    required, _, desc = FORMATS[kind]
    missing = [c for c in required if c not in set(header)]
    if missing:
        raise InputError(f"{file}: missing column{'s' if len(missing) > 1 else ''} {', '.join(missing)} (needed for {desc})")
    dup = [c for c, n in Counter(header).items() if n > 1 and c in required]
    if dup:
        raise InputError(f"{file}: column{'s' if len(dup) > 1 else ''} {', '.join(dup)} appear more than once in the header")


class _RowError(Exception):
    """A field of one row does not parse (turned into a Problem)."""


def _int(v: str, col: str) -> int:
    s = v.strip()
    try:
        return int(s)
    except ValueError:
        pass
    try:
        f = float(s)
    except ValueError:
        raise _RowError(f"{col}={v!r} is not an integer") from None
    if not math.isfinite(f) or f != int(f):
        raise _RowError(f"{col}={v!r} is not an integer")
    return int(f)


def _float(v: str, col: str, *, lo: float | None = None, hi: float | None = None, optional: bool = False) -> float | None:
    s = v.strip()
    if optional and s in ("", "nan", "NaN", "None", "null"):
        return None
    try:
        f = float(s)
    except ValueError:
        raise _RowError(f"{col}={v!r} is not a number") from None
    if not math.isfinite(f):
        if optional:
            return None
        raise _RowError(f"{col}={v!r} is not a finite number")
    # a small tolerance: the original wrote 0.30000000000000004 for 3/10
    if (lo is not None and f < lo - 1e-9) or (hi is not None and f > hi + 1e-9):
        raise _RowError(f"{col}={v!r} is outside [{lo}, {hi}]")
    return min(max(f, lo), hi) if lo is not None and hi is not None else f


def _bool(v: str, col: str) -> bool:
    s = v.strip().lower()
    if s in ("1", "1.0", "true", "yes"):
        return True
    if s in ("0", "0.0", "false", "no"):
        return False
    raise _RowError(f"{col}={v!r} is not 0/1 or true/false")


def _name(v: str, col: str) -> str:
    s = v.strip()
    if not s:
        raise _RowError(f"{col} is empty")
    return s


def parse_text(
    text: str, file: str, *, kind: str | None = None, resolver: Resolver = dinowm_resolver, source: str | None = None
) -> ParsedFile:
    """Parse one CSV file's text. kind None detects it from the header.

    Returns the records (duplicates already dropped by the rule), the problems and the duplicates.
    Raises InputError for an unreadable file, an unknown format or missing columns; never anything
    but an MbqError.
    """
    header, rows = read_rows(text, file)
    if kind is None:
        kind = detect_kind(header, file)
    elif kind not in FORMATS:
        raise InputError(f"unknown format {kind!r}; valid: {', '.join(FORMATS)}")
    check_columns(header, kind, file)
    col = {c: i for i, c in reversed(list(enumerate(header)))}  # first column of a name wins
    src = source or f"import:{file}"
    problems: list[Problem] = []
    resolved: dict[str, VariantInfo | MbqError] = {}

    def info_of(original: str) -> VariantInfo:
        if not _PLAIN_NAME.match(original):
            # a CSV must not make mbq read bit-map files named in it: only plain variant names resolve
            raise _RowError(f"variant {original!r} is not a variant name (letters, digits, _ . - only)")
        if original not in resolved:
            try:
                resolved[original] = resolver(mbq_name(original))
            except MbqError as e:
                resolved[original] = e
        r = resolved[original]
        if isinstance(r, MbqError):
            raise _RowError(f"variant {original!r} is not known to mbq ({r})")
        return r

    parsed: list[tuple[int, str, object]] = []  # (line, original name, record)
    for line, fields in rows:
        if len(fields) != len(header):
            problems.append(Problem(file, line, f"expected {len(header)} fields, found {len(fields)}"))
            continue
        get = {c: fields[i] for c, i in col.items()}
        try:
            original = _name(get["variant"], "variant")
            info = info_of(original)
            budget = _name(get["budget_id"], "budget_id")
            seed = _int(get["seed"], "seed")
            if kind == EPISODES:
                episode = _int(get["episode_id"], "episode_id")
                if episode < 0:
                    raise _RowError(f"episode_id={episode} is negative")
                rec: object = EpisodeRecord(
                    variant=info.name,
                    variant_hash=info.content_hash,
                    budget=budget,
                    seed=seed,
                    episode=episode,
                    success=_bool(get["success"], "success"),
                    init_dist=_float(get["goal_distance_init"], "goal_distance_init", lo=0.0),  # type: ignore[arg-type]
                    source=src,
                )
            else:
                rate = _float(get["success_rate"], "success_rate", lo=0.0, hi=1.0)
                n_eps = 0
                if "episode_success_count" in col:
                    count = _int(get["episode_success_count"], "episode_success_count")
                    if count < 0:
                        raise _RowError(f"episode_success_count={count} is negative")
                    if rate and rate > 0:
                        n_eps = int(round(count / rate))
                        if n_eps < count or abs(count / n_eps - rate) > 1e-6:
                            raise _RowError(f"episode_success_count={count} does not fit success_rate={rate}")
                    elif count > 0:
                        raise _RowError(f"episode_success_count={count} but success_rate=0")
                size = _float(get["model_size_mb"], "model_size_mb", lo=0.0, optional=True) if "model_size_mb" in col else None
                signals: dict[str, float] = {}
                final = None
                if kind == MECH:
                    final = _float(get["mean_state_dist"], "mean_state_dist", lo=0.0, optional=True)
                    for c, key in (("mean_div_visual_emb", "div_visual_emb"), ("mean_div_proprio_emb", "div_proprio_emb")):
                        v = _float(get[c], c, optional=True)
                        if v is not None:
                            signals[key] = v
                rec = RunRecord(
                    variant=info.name,
                    variant_hash=info.content_hash,
                    budget=budget,
                    seed=seed,
                    n_episodes=n_eps,  # 0 = not known from this row; filled in by load_bundle
                    success_rate=rate,  # type: ignore[arg-type]
                    mean_final_dist=final,
                    signals=signals,
                    size_mib=size,
                    source=src,
                )
        except _RowError as e:
            problems.append(Problem(file, line, str(e)))
            continue
        parsed.append((line, original, rec))

    def key(item: tuple[int, str, object]) -> tuple:
        r = item[2]
        if isinstance(r, EpisodeRecord):
            return (r.variant_hash, r.budget, r.seed, r.episode)
        assert isinstance(r, RunRecord)
        return (r.variant_hash, r.budget, r.seed)

    kept, dropped = first_occurrence(parsed, key)
    dups = []
    for d in dropped:
        line, orig, r = parsed[d.index]
        kline, korig, kr = parsed[d.kept_index]
        if isinstance(r, EpisodeRecord):
            agrees = r.success == kr.success  # type: ignore[union-attr]
            k = f"{r.budget}/seed {r.seed}/episode {r.episode}"
        else:
            agrees = abs(r.success_rate - kr.success_rate) <= 1e-9  # type: ignore[union-attr]
            k = f"{r.budget}/seed {r.seed}"  # type: ignore[union-attr]
        dups.append(Duplicate(file, line, kline, orig, korig, k, agrees))
    names = {o: r.content_hash for o, r in resolved.items() if isinstance(r, VariantInfo)}
    return ParsedFile(
        file=file,
        kind=kind,
        n_rows=len(rows),
        episodes=tuple(r for _, _, r in kept if isinstance(r, EpisodeRecord)),
        runs=tuple(r for _, _, r in kept if isinstance(r, RunRecord)),
        problems=tuple(problems),
        duplicates=tuple(dups),
        names=names,
    )


def read_file(path: Path) -> bytes:
    """The bytes of a file; InputError if it cannot be read."""
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise InputError(f"cannot read {path}: {e.strerror or e}") from None


def load_bundle(
    files: Sequence[tuple[Path | str, str | None]],
    *,
    source: str | None = None,
    resolver: Resolver = dinowm_resolver,
    data: Sequence[bytes] | None = None,
) -> ImportBundle:
    """Parse the files of one import [(path, kind or None to detect)] and merge them.

    source: the external source name (default: the first file's name). Run-level rows of a summary and a
    mechanistic file for the same (variant hash, budget, seed) merge into one RunRecord: success and
    size from the first file that has them, final distance and divergences from the mechanistic file.
    n_episodes comes from the per-episode file when it has the run, else from the summary's counts,
    else the most common run length of the import.
    """
    if not files:
        raise InputError("nothing to import: give at least one CSV file")
    blobs = list(data) if data is not None else [read_file(Path(p)) for p, _ in files]
    name = source or Path(files[0][0]).name
    src = f"import:{name}"
    parsed = []
    h = hashlib.sha256()
    for (p, kind), blob in zip(files, blobs):
        h.update(hashlib.sha256(blob).digest())
        parsed.append(parse_text(decode(blob, Path(p).name), Path(p).name, kind=kind, resolver=resolver, source=src))

    episodes: list[EpisodeRecord] = []
    for f in parsed:
        episodes.extend(f.episodes)
    episodes, ep_dropped = first_occurrence(episodes, lambda r: (r.variant_hash, r.budget, r.seed, r.episode))
    notes: list[str] = []
    if ep_dropped:
        notes.append(f"{len(ep_dropped)} episode rows repeated across files were dropped ({DUPLICATE_RULE})")
    per_run_eps = Counter((r.variant_hash, r.budget, r.seed) for r in episodes)

    merged: dict[tuple, RunRecord] = {}
    for f in parsed:
        for r in f.runs:
            k = (r.variant_hash, r.budget, r.seed)
            if k not in merged:
                merged[k] = r
                continue
            old = merged[k]
            if abs(old.success_rate - r.success_rate) > 1e-9:
                notes.append(
                    f"{f.file}: {r.variant} {r.budget}/seed {r.seed} success_rate {r.success_rate} differs from "
                    f"{old.success_rate} given earlier; the earlier value is kept"
                )
            merged[k] = replace(
                old,
                n_episodes=old.n_episodes or r.n_episodes,
                mean_final_dist=old.mean_final_dist if old.mean_final_dist is not None else r.mean_final_dist,
                signals={**r.signals, **old.signals},
                size_mib=old.size_mib if old.size_mib is not None else r.size_mib,
            )
    known_lengths = [per_run_eps[k] or r.n_episodes for k, r in merged.items() if per_run_eps[k] or r.n_episodes]
    mode = Counter(known_lengths).most_common(1)[0][0] if known_lengths else 0
    runs = []
    guessed = 0
    for k, r in merged.items():
        n = per_run_eps.get(k) or r.n_episodes
        if n:
            if per_run_eps.get(k) and r.n_episodes and per_run_eps[k] != r.n_episodes:
                notes.append(
                    f"{r.variant} {r.budget}/seed {r.seed}: {per_run_eps[k]} episodes in the per-episode file, "
                    f"{r.n_episodes} implied by the summary; the per-episode count is used"
                )
        else:
            n, guessed = mode, guessed + 1
        runs.append(replace(r, n_episodes=n))
    if guessed:
        notes.append(
            f"{guessed} runs have no episode count in the files (success rate 0 and no per-episode rows); "
            f"the import's most common run length {mode} is assumed"
        )

    # one VariantInfo per content hash; display name: a non-retention mbq name if the configuration has one
    first_name: dict[str, list[str]] = {}
    for f in parsed:
        for orig, hsh in f.names.items():
            lst = first_name.setdefault(hsh, [])
            if orig not in lst:
                lst.append(orig)
    variants = []
    display: dict[str, str] = {}
    for hsh, originals in first_name.items():
        infos = [resolver(mbq_name(o)) for o in originals]
        best = next((i for i in infos if i.family != "retention"), infos[0])
        # An original name becomes an alias only where mbq gives that very name the same configuration:
        # encfp16_50 does, but the original's "fp16" (an FP32 baseline) must not shadow mbq's real-half fp16.
        same = set()
        for o in originals:
            try:
                if resolver(o).content_hash == hsh:
                    same.add(o)
            except MbqError:
                pass
            if o not in same and o != mbq_name(o):
                notes.append(
                    f"the original's {o} is mbq's {mbq_name(o)}; {o!r} is not recorded as an alias because it "
                    "names a different configuration in mbq"
                )
        aliases = sorted({*(i.name for i in infos), *same} - {best.name})
        variants.append(replace(best, aliases=tuple(aliases)))
        display[hsh] = best.name
        if len(originals) > 1:
            notes.append(
                f"{', '.join(originals)} are one configuration (content hash {hsh[:12]}), shown as {best.name}: "
                "their rows for the same unit count once (first occurrence in file order kept)"
            )
    episodes = [replace(r, variant=display.get(r.variant_hash, r.variant)) for r in episodes]
    runs = [replace(r, variant=display.get(r.variant_hash, r.variant)) for r in runs]
    return ImportBundle(
        source=name,
        files=tuple(parsed),
        episodes=tuple(episodes),
        runs=tuple(runs),
        variants=tuple(variants),
        notes=tuple(notes),
        content_hash=h.hexdigest(),
    )
