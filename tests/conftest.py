"""Shared test fixtures: the real evaluation data beside the checkout."""

from __future__ import annotations

import json
import os
from pathlib import Path

# before torch is imported: spinning OpenMP waits collapse speed on a shared 2-core machine
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# under pytest-xdist (one test process a core) each process takes one core's threads
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("A2PM_TEST_DATA", REPO.parent / "shared" / "data"))


def pytest_configure(config):
    if not (DATA / "kitti00" / "pairs.jsonl").is_file():
        raise pytest.UsageError(f"the evaluation data is missing: expected it at {DATA} "
                                "(../shared/data beside the checkout, or set A2PM_TEST_DATA)")


def manifest_rows(name: str) -> list[dict]:
    return [json.loads(line) for line in (DATA / name / "pairs.jsonl").read_text().splitlines()
            if line.strip()]


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def fountain(data_dir) -> Path:
    """fountain-P11 (11 views, cameras.jsonl with K and the true poses)."""
    return data_dir / "sfm" / "fountain-P11"


@pytest.fixture(scope="session")
def truth(fountain) -> dict:
    """fountain-P11's true cameras by image name."""
    from a2pm.sfm._io import read_camera_lines
    return {p.name: cam for p, cam in read_camera_lines(fountain / "cameras.jsonl").items()}


@pytest.fixture(scope="session")
def kitti_rows() -> list[dict]:
    return manifest_rows("kitti00")


def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): one test process a core, at most 2. Measured on this
    project's 2-core machines (the closing note of issue 30): the service tests wait on their
    servers and the models run no faster on 2 torch threads than on 1, so two processes of one
    thread each finish the suite sooner; more than 2 was never measured (each process may start
    its own Ray cluster)."""
    return max(1, min(2, os.cpu_count() or 1))
