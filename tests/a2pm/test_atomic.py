"""a2pm.atomic: the project's one atomic writer (a killed writer leaves the old file)."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from a2pm.atomic import TMP_PREFIX, atomic_path, json_safe, write_bytes_atomic, write_json_atomic


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("the writer failed")
    assert json.loads(target.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_a_folder_replaces_the_old_folder_whole(tmp_path):
    target = tmp_path / "model"
    for content in ("old", "new"):
        with atomic_path(target) as tmp:
            tmp.mkdir()
            (tmp / content).write_text(content)
    assert sorted(p.name for p in target.iterdir()) == ["new"]


def test_a_folder_is_swapped_in_one_step_so_it_is_never_missing(tmp_path):
    """On Linux the new folder and the old trade places in one renameat2(RENAME_EXCHANGE):
    a reader polling the target never finds it missing while it is replaced."""
    import threading

    from a2pm.atomic import _exchange
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "x").write_text("a"), (b / "x").write_text("b")
    if not _exchange(a, b):
        pytest.skip("no renameat2(RENAME_EXCHANGE) here: the two-step replace is used")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"
    target = tmp_path / "map"
    target.mkdir()
    (target / "v").write_text("0")
    missing, stop = [], threading.Event()

    def watch():
        while not stop.is_set():
            if not (target / "v").exists():
                missing.append(1)
    t = threading.Thread(target=watch)
    t.start()
    try:
        for i in range(1, 30):
            with atomic_path(target, sync=False) as tmp:
                tmp.mkdir()
                (tmp / "v").write_text(str(i))
    finally:
        stop.set()
        t.join()
    assert (target / "v").read_text() == "29" and not missing
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(TMP_PREFIX)]


def test_strict_json_and_permissions(tmp_path):
    doc = {"x": float("nan"), "y": [np.float32(1.5), float("inf")], "z": np.int64(3)}
    assert json_safe(doc) == {"x": None, "y": [1.5, None], "z": 3}
    path = write_json_atomic(tmp_path / "d.json", doc)
    assert json.loads(path.read_text()) == {"x": None, "y": [1.5, None], "z": 3}
    write_bytes_atomic(tmp_path / "m.onnx", b"graph", mode=0o644)
    assert (os.stat(tmp_path / "m.onnx").st_mode & 0o777) == 0o644


def test_a_writer_killed_mid_write_leaves_the_old_file(tmp_path):
    """A real process SIGKILLed while it writes: the target keeps its old bytes."""
    target = tmp_path / "big.bin"
    write_bytes_atomic(target, b"old")
    started = tmp_path / "started"
    code = (
        "import sys, pathlib\n"
        "from a2pm.atomic import atomic_path\n"
        f"with atomic_path({str(target)!r}) as tmp:\n"
        "    with open(tmp, 'wb') as f:\n"
        "        f.write(b'x' * 1024)\n"
        "        f.flush()\n"
        f"        pathlib.Path({str(started)!r}).touch()\n"
        "        while True:\n"
        "            f.write(b'x' * 1024)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    try:
        deadline = time.monotonic() + 60
        while not started.exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert target.read_bytes() == b"old"
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(TMP_PREFIX)]
    assert len(leftovers) == 1 and leftovers[0].startswith(TMP_PREFIX + "big.bin.")
