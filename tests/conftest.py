"""Shared test fixtures: the real evaluation data beside the checkout."""

from __future__ import annotations

import json
import os
from pathlib import Path

# before torch is imported: spinning OpenMP waits collapse speed on a shared 2-core machine
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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
def kitti_rows() -> list[dict]:
    return manifest_rows("kitti00")
