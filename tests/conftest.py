"""Shared test fixtures: the real evaluation data beside the checkout."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__import__("os").environ.get("A2PM_TEST_DATA", REPO.parent / "shared" / "data"))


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
