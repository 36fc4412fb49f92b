"""Shared fixtures: simulated captures, rendered once per test session."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from rigdata.sim import simulate as sim


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory) -> Path:
    """One ``tiny`` capture (read-only: copy it before changing it)."""
    out = tmp_path_factory.mktemp("tiny")
    return sim.run(out, count=1, seed=7, preset="tiny", progress=False)[0]


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory) -> Path:
    """One ``small`` capture (read-only)."""
    out = tmp_path_factory.mktemp("small")
    return sim.run(out, count=1, seed=3, preset="small", progress=False)[0]


@pytest.fixture
def tiny_copy(tiny_capture, tmp_path) -> Path:
    """A private, writable copy of the tiny capture."""
    dst = tmp_path / tiny_capture.name
    shutil.copytree(tiny_capture, dst)
    return dst
