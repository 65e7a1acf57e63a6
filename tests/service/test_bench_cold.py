"""``a2pm bench service --cold``: its pairs share no image (each is new to the server), and
its bad input is a clear error."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from a2pm.errors import DataError
from service.bench.cold import disjoint_pairs


def test_the_measured_pairs_share_no_image(tmp_path):
    rows = [("a", "b"), ("b", "c"), ("c", "d"), ("e", "e"), ("e", "f"), ("g", "h")]
    (tmp_path / "pairs.jsonl").write_text(
        "".join(json.dumps({"image0": x, "image1": y}) + "\n" for x, y in rows))
    got = [(a.name, b.name) for a, b in disjoint_pairs(str(tmp_path), 3)]
    assert got == [("a", "b"), ("c", "d"), ("e", "f")]
    assert len(disjoint_pairs(str(tmp_path), 10)) == 4
    with pytest.raises(DataError):
        disjoint_pairs(str(tmp_path / "missing"), 3)


def test_cold_with_the_ray_engine_is_refused():
    r = subprocess.run([sys.executable, "-m", "a2pm.cli", "bench", "service", "--cold",
                        "--engine", "ray"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--cold" in r.stderr
