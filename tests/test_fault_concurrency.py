"""Two and four real `mbq plan` processes on one registry, with overlapping (not identical) cells: every
episode anyone asked for is stored exactly once, with the outcome a serial run gives, and no process
fails with "database is locked".

tests/test_db_processes.py runs three processes on identical cells; here the requests overlap only in
part, start on a registry none of them has created yet (so they race to create and migrate it and to
make the same goals), and in the two-process case ask for different numbers of episodes of a shared
cell (one raises the cell's target while the other may be planning it).
"""

from __future__ import annotations

import pytest

from helpers.fault_common import assert_consistent, n_episodes, outcomes, plan_cmd, query, run, start, tiny_env

pytestmark = pytest.mark.slow


def _run_together(commands, env, timeout=400):
    procs = [start(c, env) for c in commands]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=timeout)
        results.append((p.returncode, out, err))
    for rc, out, err in results:
        assert rc == 0, out + err
        assert "locked" not in (out + err).lower(), out + err
        assert "Traceback" not in err, err
    return results


def _expected(requests):
    return sorted(
        {(v, "tiny", s, e) for variants, seeds, n in requests for v in variants for s in seeds for e in range(n)}
    )


def test_two_processes_with_overlapping_cells_and_targets(tmp_path):
    env = tiny_env(tmp_path)
    requests = [
        (["fp32", "uniform_int4"], [1, 2], 2),
        (["uniform_int4", "mixed_int4"], [2], 3),  # uniform_int4/seed 2 is shared, with a larger target
    ]
    ref_db, db = tmp_path / "serial.db", tmp_path / "shared.db"
    for variants, seeds, n in requests:
        r = run(plan_cmd(ref_db, variants, seeds, n), env)
        assert r.returncode == 0, r.stdout + r.stderr
    reference = outcomes(ref_db)
    assert sorted(reference) == _expected(requests)

    _run_together([plan_cmd(db, v, s, n) for v, s, n in requests], env)
    got = outcomes(db)
    assert sorted(got) == _expected(requests), "missing or extra episodes"
    assert got == reference
    assert n_episodes(db) == len(reference)
    assert_consistent(db)
    assert query(db, "SELECT COUNT(*) FROM goals") == [(2 + 3,)]  # seed 1: episodes 0-1, seed 2: 0-2; made once
    assert query(db, "SELECT COUNT(*) FROM schema_version") == query(ref_db, "SELECT COUNT(*) FROM schema_version")


def test_four_processes_with_overlapping_cells(tmp_path):
    env = tiny_env(tmp_path)
    all_variants, all_seeds = ["fp32", "uniform_int4", "mixed_int4"], [1, 2, 3]
    requests = [
        (["fp32", "uniform_int4"], [1, 2], 2),
        (["uniform_int4", "mixed_int4"], [2, 3], 2),
        (["mixed_int4", "fp32"], [1, 3], 2),
        (all_variants, all_seeds, 2),  # the union, so one serial run of it is the reference
    ]
    ref_db, db = tmp_path / "serial.db", tmp_path / "shared.db"
    r = run(plan_cmd(ref_db, all_variants, all_seeds, 2), env)
    assert r.returncode == 0, r.stdout + r.stderr
    reference = outcomes(ref_db)

    _run_together([plan_cmd(db, v, s, n) for v, s, n in requests], env)
    got = outcomes(db)
    assert sorted(got) == _expected(requests) == sorted(reference)
    assert got == reference
    assert n_episodes(db) == 18
    assert_consistent(db)


def test_a_target_raised_while_another_process_plans_the_cell_is_completed(tmp_path):
    """B asks for more episodes of a cell that A is planning: B leaves the run to A (its owner is alive),
    so A must plan up to the raised target before it lets the run go; no episode may be left unplanned."""
    import signal

    from helpers.fault_common import wait_until

    env = tiny_env(tmp_path)
    db = tmp_path / "shared.db"
    a = start(plan_cmd(db, ["uniform_int4"], [2], 2, budget="slow"), env)
    try:
        held = "SELECT COUNT(*) FROM runs WHERE state = 'running'"
        assert wait_until(lambda: query(db, held) == [(1,)], a, timeout=240, poll=0.01), a.communicate()
        a.send_signal(signal.SIGSTOP)  # A holds the run (alive, fresh heartbeat) for as long as B needs
        try:
            b = run(plan_cmd(db, ["uniform_int4"], [2], 3, budget="slow"), env)
        finally:
            a.send_signal(signal.SIGCONT)
        assert b.returncode == 0, b.stdout + b.stderr
        assert "skipped run 1: being planned by pid" in b.stdout, b.stdout
        out, err = a.communicate(timeout=300)
    finally:
        if a.poll() is None:
            a.kill()
    assert a.returncode == 0, out + err
    assert query(db, "SELECT episode FROM episodes ORDER BY episode") == [(0,), (1,), (2,)]
    assert_consistent(db)
