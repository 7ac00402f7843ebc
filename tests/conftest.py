"""Shared fixtures: catalogue robots (loaded once per session), seeded generators, the shared data folder."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from hybrid_felan.robots import RobotModel

ROBOT_NAMES = ("panda", "z1", "b1", "b1_z1", "go2", "anymal", "anymal_kinova", "solo12")


@pytest.fixture(scope="session")
def robots() -> dict[str, RobotModel]:
    return {name: RobotModel.from_name(name) for name in ROBOT_NAMES}


@pytest.fixture(scope="session")
def b1(robots) -> RobotModel:
    return robots["b1"]


@pytest.fixture(scope="session")
def panda(robots) -> RobotModel:
    return robots["panda"]


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def shared_data_dir() -> Path | None:
    """``../shared/data`` beside the repository (or $HYBRID_FELAN_SHARED_DATA), None when absent."""
    env = os.environ.get("HYBRID_FELAN_SHARED_DATA")
    path = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return path if path.is_dir() else None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if path is None:
        pytest.skip("../shared/data is absent (a fresh clone has no reference data sets)")
    return path


def digest_files(paths) -> dict:
    """sha256 of each existing file of ``paths`` (to check that a command left its inputs alone)."""
    return {str(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths if Path(p).is_file()}


def run_cli(args, capsys) -> tuple[int, str, str]:
    """``hybrid-felan ARGS`` in-process: (exit code, stdout, stderr) of this call only."""
    from hybrid_felan.tools.cli import main

    capsys.readouterr()
    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err
