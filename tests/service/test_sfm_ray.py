"""``a2pm match-pairs --engine ray``: a real Ray cluster (``ray start --head``, its own temp
folder, loopback) and a real redis-server as the shared cache; the driver is a separate
process, as a user runs it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from a2pm.errors import ConfigError
from a2pm.sfm import match_pairs
from service.launch import free_port

RAY = Path(sys.executable).parent / "ray"


def _kill_tree_of(marker: str) -> None:
    """SIGKILL every process whose command line holds ``marker`` (the cluster's temp
    folder): `ray stop` would stop every Ray on the machine, other tests' included."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if marker in cmdline and int(proc.name) != os.getpid():
            try:
                os.kill(int(proc.name), signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.fixture(scope="module")
def ray_head():
    """``ray start --head --block`` on a free port with 2 CPUs; its address."""
    import tempfile
    temp = tempfile.mkdtemp(prefix="a2pm-ray-", dir="/tmp")  # short: Ray's socket paths
    port = free_port()
    proc = subprocess.Popen(
        [str(RAY), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
         "--node-ip-address=127.0.0.1", "--include-dashboard=false", "--disable-usage-stats",
         f"--temp-dir={temp}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert time.monotonic() < deadline, "ray start --head did not come up"
            time.sleep(0.5)
        time.sleep(2)  # the raylet registers after the GCS listens
        yield f"127.0.0.1:{port}"
    finally:
        proc.send_signal(signal.SIGTERM)
        _kill_tree_of(temp)
        proc.wait(timeout=60)


def fountain_images(data_dir: Path, root: Path, n: int) -> Path:
    images = root / "images"
    images.mkdir()
    for i in range(n):
        os.symlink(data_dir / "sfm" / "fountain-P11" / "images" / f"{i:04d}.jpg",
                   images / f"{i:04d}.jpg")
    return images


def ray_match_pairs(images: Path, out: Path, address: str, pairs: list, size: int,
                    keypoints: int) -> list[str]:
    """The command line of a 2-worker Ray run of xfeat_lighterglue."""
    return [sys.executable, "-m", "a2pm.cli", "match-pairs", "--images", str(images), "--out",
            str(out), *pairs, "--matcher", "xfeat_lighterglue", "--size", str(size),
            "--max-keypoints", str(keypoints), "--engine", "ray", "--address", address,
            "--workers", "2"]


def test_two_actors_share_each_image_once_and_the_driver_writes(ray_head, redis_server,
                                                                  data_dir, tmp_path):
    images = fountain_images(data_dir, tmp_path, 5)
    out = tmp_path / "out"
    cmd = ray_match_pairs(images, out, ray_head, ["--sequential", "2"], 384, 512) + [
        "--cameras", str(tmp_path / "cams.jsonl")]
    # the cameras of the 5 images (their lines of the set's file, paths made relative here)
    lines = [json.loads(x) for x in
             (data_dir / "sfm" / "fountain-P11" / "cameras.jsonl").read_text().splitlines() if x]
    (tmp_path / "cams.jsonl").write_text("".join(
        json.dumps({**x, "image": "images/" + Path(x["image"]).name}) + "\n"
        for x in lines if Path(x["image"]).name in {p.name for p in images.iterdir()}))
    env = {**os.environ, "A2PM_REDIS_URL": redis_server.url,
           "A2PM_CACHE_DIR": str(tmp_path / "cache"), "RAY_USAGE_STATS_ENABLED": "0"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout)
    assert report["engine"] == "ray" and report["n_matched"] == 7 == report["n_pairs"]
    assert report["verified_pairs"] == 7 and (out / "database.db").is_file()
    workers = report["workers"]
    assert len({w["pid"] for w in workers}) == 2 and os.getpid() not in {w["pid"] for w in workers}
    # each image prepared once on the whole cluster; the pairs found them in the cache
    assert sum(w["extractions"] for w in workers) == 5
    assert sum(w["hits"] for w in workers) >= 2 * 7
    assert "a2pm: images" in done.stderr and "a2pm: pairs" in done.stderr
    # run again: nothing left to match, the cluster is not even asked
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert json.loads(again.stdout)["n_skipped"] == 7


def actor_pids() -> list[int]:
    """The processes of this machine's MatchActor workers (Ray names them ray::MatchActor)."""
    out = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(
                    b"ray::MatchActor"):
                out.append(int(proc.name))
        except OSError:
            pass
    return out


def test_a_worker_killed_mid_run_is_restarted_and_the_run_completes(ray_head, data_dir,
                                                                      tmp_path):
    images = fountain_images(data_dir, tmp_path, 8)
    out = tmp_path / "out"
    cmd = ray_match_pairs(images, out, ray_head, ["--exhaustive"], 512, 1024) + ["--no-progress"]
    env = {**os.environ, "A2PM_CACHE_DIR": str(tmp_path / "cache"),
           "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("A2PM_REDIS_URL", None)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 300
        while not list((out / "pairs").glob("*.npz")) if (out / "pairs").is_dir() else True:
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline
            time.sleep(0.05)
        victims = actor_pids()
        assert victims, "no MatchActor process found"
        os.kill(victims[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    report = json.loads(stdout)  # Ray's notices of the dead worker went to stderr
    assert "retried" in stderr or "died" in stderr
    assert report["n_pairs"] == 28 == report["n_matched"] and report["verified_pairs"] >= 20
    assert victims[0] not in {w["pid"] for w in report["workers"]}  # its successor answered


def test_an_unreachable_cluster_fails_before_any_work(tmp_path, data_dir):
    port = free_port()  # nothing listens there
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "a2pm.cli", "match-pairs", "--images",
                           str(data_dir / "sfm" / "fountain-P11" / "images"), "--out", str(out),
                           "--engine", "ray", "--address", f"127.0.0.1:{port}"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "does not answer" in done.stderr, done.stderr
    assert not out.exists()


def test_engine_flags_checked_before_anything(tmp_path, data_dir):
    images = data_dir / "sfm" / "fountain-P11" / "images"
    with pytest.raises(ConfigError, match="--address is the Ray cluster's"):
        match_pairs({"matcher": "sift", "size": 320}, images, tmp_path / "o", sequential=1,
                    address="127.0.0.1:6379", progress=False)
    with pytest.raises(ConfigError, match="unknown engine 'spark'"):
        match_pairs({"matcher": "sift", "size": 320}, images, tmp_path / "o", sequential=1,
                    engine="spark", progress=False)
    with pytest.raises(ConfigError, match="give one"):
        match_pairs({"matcher": "sift", "size": 320}, images, tmp_path / "o", sequential=1,
                    engine="ray", server="http://127.0.0.1:1", progress=False)


def test_the_kuberay_job_runs_a_command_a2pm_takes():
    """deploy/rayjob-sfm.yaml's entrypoint parses as `a2pm sfm` (its flags exist) with the
    Ray engine, and the Ray version is the lock's."""
    import shlex

    import yaml

    from a2pm.cli import build_parser
    repo = Path(__file__).resolve().parents[2]
    job = yaml.safe_load((repo / "deploy" / "rayjob-sfm.yaml").read_text())
    argv = shlex.split(job["spec"]["entrypoint"])
    assert argv[0] == "a2pm"
    args = build_parser().parse_args(argv[1:])
    assert args.engine == "ray" and args.address == "auto" and args.retrieval == 10
    lock = (repo / "requirements.lock").read_text()
    assert f"ray=={job['spec']['rayClusterSpec']['rayVersion']}" in lock
