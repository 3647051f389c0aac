"""The Python API under the CLI (mbq.api): a notebook plans, reads records and compares variants."""

from __future__ import annotations

import pytest

import mbq.api as api
from mbq.errors import InputError, UnknownNameError


def test_plan_read_and_compare_from_python_as_the_cli_does(tmp_path):
    db = tmp_path / "r.db"
    res = api.plan(["fp32", "uniform_int4"], "bA_nooracle", seeds=[1], episodes=2, db=db, device="cpu")
    assert res.planned == 4 and len(res.summaries) == 2 and res.budget.name == "bA_nooracle"
    assert {s.variant for s in res.summaries} == {"fp32", "uniform_int4"}
    again = api.plan(["fp32", "uniform_int4"], "bA_nooracle", seeds=[1], episodes=2, db=db, device="cpu")
    assert again.planned == 0 and again.run_ids == res.run_ids  # nothing counted twice
    rows = api.episodes(db)
    assert len(rows) == 4 and all(isinstance(r, dict) for r in rows) and {"variant", "success"} <= set(rows[0])
    assert [r.run.id for r in api.runs(db)] == sorted(res.run_ids)
    cmp = api.paired("fp32", "uniform_int4", db=db)
    (row,) = cmp.per_budget
    by = {(r["variant"], r["episode"]): r["success"] for r in rows}
    a = sum(by[("fp32", e)] for e in range(2))
    b = sum(by[("uniform_int4", e)] for e in range(2))
    assert row.stats.n_units == 2 and row.stats.delta == pytest.approx((a - b) / 2)
    with pytest.raises(UnknownNameError):
        api.paired("fp32", "fp33", db=db)
    with pytest.raises(InputError):
        api.plan([], "bA", db=db)
    with pytest.raises(UnknownNameError):
        api.plan(["uniform_int9x"], "bA", db=db)


def test_a_model_hash_prefix_works_wherever_a_model_name_does(tmp_path):
    import subprocess
    import sys

    db = tmp_path / "r.db"
    res = api.plan(["fp32"], "bA_nooracle", seeds=[1], episodes=1, db=db, device="cpu")
    prefix = res.summaries[0].model_hash[:8]

    def mbq(*args):
        return subprocess.run([sys.executable, "-m", "mbq", *args, "--db", str(db)], capture_output=True, text=True,
                              cwd=tmp_path, timeout=300)

    p = mbq("plan", "--model", prefix, "-v", "uniform_int4", "-b", "bA_nooracle", "--seeds", "1", "-n", "1")
    assert p.returncode == 0, p.stderr
    q = mbq("quantize", "uniform_int4", "--model", prefix, "-o", str(tmp_path / "art"))
    assert q.returncode == 0, q.stderr
    s = mbq("stats", "paired", "fp32", "uniform_int4", "--model", prefix)
    assert s.returncode == 0, s.stderr
    bad = mbq("plan", "--model", "00000z", "-v", "fp32", "-b", "bA_nooracle", "--seeds", "1", "-n", "1")
    assert bad.returncode == 1 and "unknown model" in bad.stderr
