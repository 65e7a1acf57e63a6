"""requirements.lock installs on the oldest Python the documented image bases ship (Ubuntu
22.04's python3.11 is 3.11.0, Debian 12's 3.11.2): every pinned version must exist for
CPython 3.11.0 on x86_64 Linux. Resolved with pip itself against the package index
(``pip install --dry-run --python-version``), nothing installed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

LOCK = Path(__file__).resolve().parents[2] / "requirements.lock"
OLDEST = "3.11.0"


def test_the_lock_resolves_for_the_oldest_supported_python(tmp_path):
    platforms = [f"manylinux_2_{v}_x86_64" for v in range(17, 36)]
    platforms += ["manylinux2014_x86_64", "linux_x86_64", "any"]
    cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--quiet", "--no-deps",
           "--ignore-installed", "--python-version", OLDEST, "--implementation", "cp",
           "--abi", "cp311", "--abi", "abi3", "--abi", "none",
           *[a for p in platforms for a in ("--platform", p)],
           "--target", str(tmp_path / "target"), "-r", str(LOCK)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    errors = [line for line in done.stderr.splitlines() if line.startswith("ERROR")]
    assert done.returncode == 0, "\n".join(errors[-3:]) or done.stderr[-2000:]
