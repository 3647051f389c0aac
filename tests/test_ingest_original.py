"""mbq.ingest.original: the original pipeline's three CSV formats, problems, duplicates, fuzzing."""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mbq.errors import InputError, MbqError, UnknownNameError
from mbq.ingest import original as O
from mbq.records import VariantInfo

# copies of ../shared/testdata (the original study's files), so the tests run from a clean clone
TESTDATA = Path(__file__).resolve().parent / "data" / "original"
EPISODES = TESTDATA / "dino-mbquant_episode_outcomes_transition_run_v2.csv"
SUMMARY = TESTDATA / "dino-mbquant_summary_transition_run_v2.csv"
MECH = TESTDATA / "dino-mbquant_mechanistic_metrics.csv"

# A resolver that needs no model: configurations by a toy rule, with ret0_tail == uniform_int4 as in mbq.
_CANON = {"ret0_tail": "uniform_int4", "ret100_tail": "mixed_int4", "encfp16_0": "uniform_int4"}


def fake_resolver(name: str) -> VariantInfo:
    ok = name in {"fp32", "fp16", "uniform_int4", "mixed_int4", "uniform_int8", "ret50_tail", "ret0_tail", "ret100_tail", "encfp16_0"}
    if not ok:
        raise UnknownNameError("variant", name, ["fp32", "uniform_int4", "mixed_int4"])
    ident = _CANON.get(name, name)
    fam = "retention" if name.startswith(("ret", "enc")) else "full" if name.startswith("fp") else name.split("_")[0]
    return VariantInfo(name, hashlib.sha256(ident.encode()).hexdigest(), fam)


HEADER = "run_name,variant,budget_id,seed,opt_steps,episode_id,success,goal_distance_init,pair_id,run_dir\n"


def parse(text: str, **kw):
    return O.parse_text(text, "t.csv", resolver=fake_resolver, **kw)


def test_name_mapping():
    assert O.mbq_name("fp16") == "fp32"  # the original's "FP16" stored FP32
    assert O.mbq_name("encfp16_25") == "ret25_tail"
    assert O.mbq_name("mixed_int3") == "mixed_int3"


def test_bad_rows_are_reported_with_line_numbers():
    text = HEADER + (
        "r,uniform_int4,bA,1,2,0,1,30.5,p,d\n"  # line 2 ok
        "r,uniform_int4,bA,x,2,1,1,30.5,p,d\n"  # line 3 bad seed
        "r,uniform_int4,bA,1,2,2,maybe,30.5,p,d\n"  # line 4 bad success
        "r,nonsense,bA,1,2,3,1,30.5,p,d\n"  # line 5 unknown variant
        "r,uniform_int4,bA,1,2,4,1\n"  # line 6 short row
        "r,uniform_int4,bA,1,2,5,0,inf,p,d\n"  # line 7 non-finite distance
        "\n"
        "r,mixed_int4,bA,1,2,0,0,30.5,p,d\n"  # line 9 ok (blank line 8 skipped)
    )
    f = parse(text)
    assert f.kind == O.EPISODES and f.n_rows == 7
    assert [(p.line, p.message.split("=")[0].split(" ")[0]) for p in f.problems] == [
        (3, "seed"), (4, "success"), (5, "variant"), (6, "expected"), (7, "goal_distance_init")
    ]
    assert "nonsense" in f.problems[2].message and "not known" in f.problems[2].message
    assert [(r.variant, r.episode, r.success) for r in f.episodes] == [("uniform_int4", 0, True), ("mixed_int4", 0, False)]


def test_duplicates_first_occurrence_wins_and_aliases_collide():
    text = HEADER + (
        "r,encfp16_0,bA,1,2,0,1,30.5,p,d\n"  # line 2 kept
        "r,uniform_int4,bA,1,2,0,0,30.5,p,d\n"  # line 3: same configuration and unit -> dropped, disagrees
        "r,encfp16_0,bA,1,2,0,1,30.5,p,d\n"  # line 4: plain repeat -> dropped, agrees
        "r,uniform_int4,bA,1,2,1,0,31.0,p,d\n"  # line 5: another unit, kept
    )
    f = parse(text)
    assert [(d.line, d.kept_line, d.agrees) for d in f.duplicates] == [(3, 2, False), (4, 2, True)]
    assert len(f.episodes) == 2 and f.episodes[0].success is True


def test_missing_columns_fail_with_one_clear_error():
    with pytest.raises(InputError, match=r"missing columns success, goal_distance_init"):
        parse("variant,budget_id,seed,episode_id\nuniform_int4,bA,1,0\n")
    with pytest.raises(InputError, match=r"missing column mean_div_proprio_emb"):
        parse("variant,budget_id,seed,success_rate,mean_state_dist,mean_div_visual_emb\n")
    with pytest.raises(InputError, match="cannot tell"):
        parse("a,b,c\n1,2,3\n")
    with pytest.raises(InputError, match="empty"):
        parse("\n\n")
    with pytest.raises(InputError, match="missing"):
        parse("variant,budget_id,seed\nfp32,bA,1\n", kind=O.SUMMARY)


def test_summary_rows_and_counts():
    text = (
        "variant,budget_id,seed,success_rate,episode_success_count,model_size_mb\n"
        "fp16,bA,1,0.30000000000000004,3,204.9\n"
        "fp16,bA,2,0.0,0,204.9\n"
        "fp16,bA,3,0.5,3,204.9\n"  # 3/0.5 = 6 episodes: fine
        "fp16,bA,4,0.4,3,204.9\n"  # 3/0.4 is not whole: reported
        "fp16,bA,5,1.5,3,204.9\n"  # rate out of range
    )
    f = parse(text)
    assert f.kind == O.SUMMARY
    assert [(r.seed, r.n_episodes, r.success_rate) for r in f.runs] == [(1, 10, pytest.approx(0.3)), (2, 0, 0.0), (3, 6, 0.5)]
    assert [p.line for p in f.problems] == [5, 6]
    assert f.runs[0].variant == "fp32" and f.runs[0].size_mib == 204.9


def test_bom_and_quoted_fields():
    text = "\ufeff" + HEADER + 'r,uniform_int4,bA,1,2,0,1,30.5,"a,b","x\ny"\n'
    f = O.parse_text(O.decode(text.encode("utf-8"), "t.csv"), "t.csv", resolver=fake_resolver)
    assert len(f.episodes) == 1 and not f.problems
    with pytest.raises(InputError, match="UTF-8"):
        O.decode(b"\xff\xfe\x00a", "t.csv")


_cell = st.one_of(
    st.text(alphabet=list('01.,"\n\r\x00ab-e+ufinxyz_4'), max_size=12),
    st.sampled_from(["encfp16_0", "uniform_int4", "bA", "nan", "1", "0", "0.5", "-3", "1e400"]),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    header=st.sampled_from(
        [HEADER.strip(), "variant,budget_id,seed,success_rate,episode_success_count,model_size_mb",
         "variant,budget_id,seed,success_rate,mean_state_dist,mean_div_visual_emb,mean_div_proprio_emb", "x,y"]
    ),
    rows=st.lists(st.lists(_cell, max_size=11), max_size=6),
    junk=st.text(max_size=40),
)
def test_fuzz_any_input_parses_or_raises_mbq_error(header, rows, junk):
    text = header + "\n" + "\n".join(",".join(r) for r in rows) + junk
    try:
        f = parse(text)
    except MbqError:
        return
    for p in f.problems:
        assert p.line >= 2
    assert len(f.episodes) + len(f.runs) + len(f.problems) + len(f.duplicates) == f.n_rows


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=200))
def test_fuzz_raw_bytes(data):
    try:
        O.load_bundle([("f.csv", None)], data=[data], resolver=fake_resolver)
    except MbqError:
        pass


# ---------------------------------------------------------------------------------------------- shared files


@pytest.fixture(scope="module")
def bundle():
    return O.load_bundle([(EPISODES, None), (SUMMARY, None), (MECH, None)])


def _plain_rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_shared_files_import(bundle):
    kinds = [f.kind for f in bundle.files]
    assert kinds == [O.EPISODES, O.SUMMARY, O.MECH]
    assert not bundle.problems
    raw = _plain_rows(EPISODES)
    # identical configurations: encfp16_0 == uniform_int4 and encfp16_100 == mixed_int4 at bA, seeds 1-2
    n_dup = sum(1 for r in raw if r["variant"] in ("uniform_int4", "mixed_int4") and r["budget_id"] == "bA" and r["seed"] in ("1", "2"))
    assert n_dup == 40
    assert len(bundle.episodes) == len(raw) - n_dup == 350
    assert all(d.agrees for d in bundle.duplicates)  # the original re-ran them with the same outcomes
    assert len(bundle.runs) == 39 - 4
    names = {v.name: v for v in bundle.variants}
    assert set(names) == {
        "fp32", "uniform_int8", "mixed_int8", "uniform_int4", "mixed_int4", "uniform_int3", "mixed_int3",
        "ret25_tail", "ret50_tail", "ret75_tail",
    }
    assert "encfp16_0" in names["uniform_int4"].aliases and "ret100_tail" in names["mixed_int4"].aliases
    assert "fp16" not in names["fp32"].aliases  # in mbq, fp16 is a different (real half) configuration
    # the paper-convention sizes of the dinowm shape reproduce the original's model_size_mb column
    sizes = {r["variant"]: float(r["model_size_mb"]) for r in _plain_rows(SUMMARY)}
    assert names["uniform_int4"].size_mib == pytest.approx(sizes["uniform_int4"], abs=0.01)
    assert names["mixed_int4"].size_mib == pytest.approx(sizes["mixed_int4"], abs=0.01)
    assert names["fp32"].size_mib == pytest.approx(sizes["fp16"], abs=0.01)
    runs = {(r.variant, r.budget, r.seed): r for r in bundle.runs}
    r = runs["uniform_int3", "bB", 1]
    assert r.n_episodes == 10 and r.success_rate == 0.0 and r.signals["div_visual_emb"] == pytest.approx(2119.851806640625)
    assert r.mean_final_dist == pytest.approx(46.06631052805982)


def test_statistics_on_shared_files_match_plain_python(bundle):
    """paired fp32 vs uniform_int4 at bA, recomputed from the raw CSV with the csv module only."""
    import mbq.stats as S

    raw = _plain_rows(EPISODES)
    out: dict[tuple, dict[str, int]] = {}
    for r in raw:  # first occurrence wins; encfp16_0 is uniform_int4
        v = {"encfp16_0": "uniform_int4", "fp16": "fp32"}.get(r["variant"], r["variant"])
        out.setdefault((r["budget_id"], int(r["seed"]), int(r["episode_id"])), {}).setdefault(v, int(r["success"]))
    units = [u for u, vs in out.items() if u[0] == "bA" and "fp32" in vs and "uniform_int4" in vs]
    a_only = sum(1 for u in units if out[u]["fp32"] == 1 and out[u]["uniform_int4"] == 0)
    b_only = sum(1 for u in units if out[u]["fp32"] == 0 and out[u]["uniform_int4"] == 1)
    delta = sum(out[u]["fp32"] - out[u]["uniform_int4"] for u in units) / len(units)

    idx = S.VariantIndex.build(bundle.variants)
    res = S.paired_result(list(bundle.episodes), idx.resolve("fp32"), idx.resolve("encfp16_0"), "bA", seed=1)
    assert res.stats.n_units == len(units) == 30
    assert (res.stats.a_only, res.stats.b_only) == (a_only, b_only) == (15, 1)
    assert res.stats.delta == pytest.approx(delta)
    # exact two-sided sign test by hand: 2 * P(X <= 1), X ~ Bin(16, 1/2)
    assert res.stats.p_sign == pytest.approx(2 * (1 + 16) / 2**16)
    # stable across runs: a fresh parse and the same seed give identical numbers
    again = O.load_bundle([(EPISODES, None), (SUMMARY, None), (MECH, None)])
    res2 = S.paired_result(list(again.episodes), idx.resolve("fp32"), idx.resolve("uniform_int4"), "bA", seed=1)
    assert res2.to_dict() == res.to_dict()
    mech = S.mechanistic(list(bundle.runs), seed=0, n_resamples=500)
    assert mech.n_points == 35
    assert mech.to_dict() == S.mechanistic(list(again.runs), seed=0, n_resamples=500).to_dict()


def test_difficulty_bins_on_shared_files_match_plain_python(bundle):
    import mbq.stats as S

    idx = S.VariantIndex.build(bundle.variants)
    v = [idx.resolve("fp32"), idx.resolve("mixed_int4")]
    res = S.difficulty_bins(list(bundle.episodes), v, "bB")  # protocol: halves at bB
    raw = [r for r in _plain_rows(EPISODES) if r["budget_id"] == "bB"]
    dists = sorted({(r["seed"], r["episode_id"]): float(r["goal_distance_init"]) for r in raw}.values())
    n = len(dists)
    median = (dists[n // 2 - 1] + dists[n // 2]) / 2 if n % 2 == 0 else dists[n // 2]
    assert res.n_bins == 2 and res.edges[1] == pytest.approx(median)
    fp_low = [int(r["success"]) for r in raw if r["variant"] == "fp16" and float(r["goal_distance_init"]) <= median]
    cell = next(c for c in res.cells if c.variant == "fp32" and c.bin == 0)
    assert (cell.n, cell.successes) == (len(fp_low), sum(fp_low))


def test_variant_names_never_name_files(tmp_path):
    bitmap = tmp_path / "evil.toml"
    bitmap.write_text('default = 4\n')
    text = HEADER + f"r,{bitmap},bA,1,2,0,1,30.5,p,d\n"
    f = O.parse_text(text, "t.csv")  # the real resolver
    assert not f.episodes and "not a variant name" in f.problems[0].message


@settings(max_examples=40, deadline=None)
@given(name=st.one_of(
    st.from_regex(r"\A(uniform_int|mixed_int|encfp16_|ret|e)[0-9]{0,4}(p[0-9]{0,3})?(_tail|_head|_g[0-9]{1,3}|_asym)?\Z"),
    st.text(max_size=15),
))
def test_fuzz_variant_names_with_the_real_resolver(name):
    text = HEADER + "r," + name.replace(",", "").replace('"', "").replace("\n", "").replace("\r", "") + ",bA,1,2,0,1,30.5,p,d\n"
    try:
        f = O.parse_text(text, "t.csv")
    except MbqError:
        return
    assert len(f.episodes) + len(f.problems) == f.n_rows


def test_vendored_copies_equal_the_shared_reference():
    shared = Path(__file__).resolve().parents[2] / "shared" / "testdata"
    if not shared.is_dir():
        pytest.skip("the shared reference folder is not beside this checkout")
    for p in (EPISODES, SUMMARY, MECH):
        assert p.read_bytes() == (shared / p.name).read_bytes()
