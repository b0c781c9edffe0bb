"""Fixtures of the report tests: tiny real shard sets written under tmp_path."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from report_sets import image_rows, robot_rows, sim_rows, write_set

# the CLI tests' helpers (invoke, run_cli), importable as ``helpers`` from these tests too
CLI_TESTS = str(Path(__file__).resolve().parents[1] / "cli")
if CLI_TESTS not in sys.path:
    sys.path.append(CLI_TESTS)


@pytest.fixture
def image_set(tmp_path) -> Path:
    return write_set(tmp_path / "annotated", image_rows())


@pytest.fixture
def robot_set(tmp_path) -> Path:
    return write_set(tmp_path / "robot-annotated", robot_rows())


@pytest.fixture
def sim_set(tmp_path) -> Path:
    return write_set(tmp_path / "sim-captures", sim_rows())
