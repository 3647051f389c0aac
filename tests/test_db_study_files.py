"""Migration study_files: study file hashes and sequential looks, on a blank and on checked-in old registries."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest

from mbq.db import SCHEMA_VERSION, open_registry
from mbq.errors import IntegrityError

DATA = Path(__file__).parent / "data"


def _use(reg):
    info = reg.register_study_file("s", "h1", "[study]\nname = 's'\n", "s.toml", 0)
    assert info.preregistered and info.id
    again = reg.register_study_file("s", "h1", "changed text is not stored twice", "s.toml", 5)
    assert again == info
    later = reg.register_study_file("s", "h2", "[study]\n", "s.toml", 12)
    assert not later.preregistered and [f.content_hash for f in reg.study_files("s")] == ["h1", "h2"]
    reg.record_look(info.id, "a vs b @ t1", 1, 10, 4, 1, "undecided")
    reg.record_look(info.id, "a vs b @ t1", 1, 10, 4, 1, "undecided")  # the same look again is fine
    with pytest.raises(IntegrityError, match="changed under the design"):
        reg.record_look(info.id, "a vs b @ t1", 1, 10, 5, 1, "undecided")
    assert [(lk.look, lk.a_only) for lk in reg.looks(info.id)] == [(1, 4)]


def test_blank_registry_has_the_study_tables(tmp_path):
    reg = open_registry(tmp_path / "r.db")
    with sqlite3.connect(tmp_path / "r.db") as c:
        names = [r[0] for r in c.execute("SELECT name FROM schema_version ORDER BY version")]
    assert "study_files" in names and reg.schema_version() == SCHEMA_VERSION
    _use(reg)


@pytest.mark.parametrize("old", ["registry_v1.db", "registry_r7.db"])
def test_old_registries_are_migrated_and_keep_their_episodes(tmp_path, old):
    path = tmp_path / "old.db"
    shutil.copy(DATA / old, path)
    with sqlite3.connect(path) as c:
        before = c.execute("SELECT MAX(version) FROM schema_version").fetchone()[0]
        n_eps = c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
    assert before < SCHEMA_VERSION
    reg = open_registry(path)
    assert reg.schema_version() == SCHEMA_VERSION
    assert len(reg.episode_records()) == n_eps and reg.study_files("s") == []
    _use(reg)
