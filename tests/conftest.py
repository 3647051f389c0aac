"""Shared test fixtures: every test gets its own registry and home folder under tmp_path."""

from __future__ import annotations

import os

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def _kernel_cache(tmp_path_factory):
    # kernel probes (mbq.kernels.probe) run once per test session, not once per test's home folder
    return tmp_path_factory.mktemp("kernel-cache")


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch, _kernel_cache):
    monkeypatch.setenv("MBQ_KERNEL_CACHE", str(_kernel_cache))
    for var in ("MBQ_DEVICE", "MBQ_MAX_MEMORY"):  # a developer's own setting must not steer the tests
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MBQ_DB", str(tmp_path / "mbq.db"))
    monkeypatch.setenv("MBQ_HOME", str(tmp_path / "home"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    os.makedirs(tmp_path / "home", exist_ok=True)
    yield
