"""The service image, built and served on this machine (issue 39).

``scripts/build-image.sh`` builds the Dockerfile with buildah on a Debian 12 base made by
mmdebstrap (no registry, no Docker engine), podman runs it with the flags the script's header
gives, and the SDK matches a Strecha pair through the published port. It takes many minutes (the
image installs the whole lock, torch's CUDA build included), so it runs only with
``A2PM_IMAGE_TEST=1`` and is not part of ``.ci/run``; README.md ("Deployment") says how to run it.
``A2PM_IMAGE_TAG`` names the image (removed after the test unless ``A2PM_IMAGE_KEEP=1``); the
script's own variables (``BASE``, ``CONTEXT``, ...) reach it from the environment.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from a2pm_client import Client

REPO = Path(__file__).resolve().parents[2]
TAG = os.environ.get("A2PM_IMAGE_TAG", "localhost/a2pm:image-test")
MISSING = [tool for tool in ("buildah", "podman", "runc") if shutil.which(tool) is None]

pytestmark = [
    pytest.mark.skipif(bool(MISSING), reason=f"{', '.join(MISSING)} not installed: the image test "
                       "needs buildah, podman and runc (apt-get install -y --no-install-recommends "
                       "buildah mmdebstrap podman runc fuse-overlayfs uidmap slirp4netns)"),
    pytest.mark.skipif(os.environ.get("A2PM_IMAGE_TEST") != "1", reason="the image test builds "
                       "the image (minutes): set A2PM_IMAGE_TEST=1"),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def podman(*args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(["podman", *args], capture_output=True, text=True, check=check,
                          timeout=timeout)


def run_args(name: str, port: int) -> list[str]:
    """``podman run`` as scripts/build-image.sh's header says works here: runc (crun refuses
    this machine's hybrid cgroups), rlimits at or under the hard ones (no CAP_SYS_RESOURCE),
    the port published through slirp4netns (netavark's bridge needs iptables)."""
    nofile = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    nproc = min(32768, resource.getrlimit(resource.RLIMIT_NPROC)[1])
    return ["run", "-d", "--name", name, "--runtime", "runc", "--network", "slirp4netns",
            "-p", f"127.0.0.1:{port}:8000", "--ulimit", f"nofile={nofile}:{nofile}",
            "--ulimit", f"nproc={nproc}:{nproc}", TAG]


def rotation_error_deg(R: np.ndarray, R_true: np.ndarray) -> float:
    c = (np.trace(R.T @ R_true) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def test_image_builds_serves_and_matches(data_dir, tmp_path):
    log = tmp_path / "build.log"
    start = time.monotonic()
    with log.open("w") as f:
        built = subprocess.run(["bash", "scripts/build-image.sh", TAG], cwd=REPO, stdout=f,
                               stderr=subprocess.STDOUT, timeout=5400, check=False)
    tail = log.read_text().splitlines()[-30:]
    assert built.returncode == 0, "scripts/build-image.sh failed:\n" + "\n".join(tail)
    print(f"build: {time.monotonic() - start:.0f} s;", *tail[-3:], sep="\n")

    row = json.loads((data_dir / "strecha" / "pairs.jsonl").read_text().splitlines()[0])
    name, port = f"a2pm-image-test-{uuid.uuid4().hex[:8]}", free_port()
    url = f"http://127.0.0.1:{port}"
    try:
        podman(*run_args(name, port))
        start = time.monotonic()
        with Client(url, timeout=300) as c:
            while not c.ready():
                state = podman("inspect", "-f", "{{.State.Running}}", name).stdout.strip()
                logs = podman("logs", "--tail", "40", name, check=False)
                assert state == "true", "the container stopped:\n" + logs.stdout + logs.stderr
                assert time.monotonic() - start < 900, \
                    "/readyz not 200 within 900 s:\n" + logs.stdout + logs.stderr
                time.sleep(5)
            print(f"/readyz 200 after {time.monotonic() - start:.0f} s at {url}")
            t = time.monotonic()
            r = c.match(data_dir / "strecha" / row["image0"], data_dir / "strecha" / row["image1"],
                        K0=row["K0"], K1=row["K1"])
            seconds = time.monotonic() - t
        err = rotation_error_deg(r.pose.R, np.asarray(row["T_0to1"])[:3, :3])
        print(f"{row['id']}: {len(r)} matches, {r.pose.n_inliers} inliers, area_used "
              f"{r.area_used}, rotation error {err:.2f} deg, {seconds:.1f} s")
        assert len(r) > 0 and r.pose.model == "essential"
        assert r.pose.R is not None and r.pose.t is not None and r.pose.n_inliers > 0
        assert err < 5.0  # strecha: the default matches every pair within a few degrees
    finally:
        podman("rm", "-f", "-t", "10", name, check=False)
        if os.environ.get("A2PM_IMAGE_KEEP") != "1":  # the image is GBs: kept only when asked
            podman("rmi", "-f", TAG, check=False)
