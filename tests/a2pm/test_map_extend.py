"""Maps that grow, offline (issue 38): :func:`a2pm.localize.extend.extend` and ``a2pm map
extend`` on a real map of fountain-P11 (SIFT at 512 px, images 0000, 0002, 0004, 0006),
grown with 0001 and 0003 and queried with 0005 against the truth; the refusals, a second
extension at once, and an extension killed while it writes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.localize import Localizer, Map, build, info, verify
from a2pm.localize.extend import NewImage, extend, read_new_images
from a2pm.locks import exclusive
from a2pm.pipeline import Pipeline
from a2pm.sfm.reconstruction import umeyama

CONF = {"sfm": {"matcher": "sift", "size": 512}}
NEW = ("0001.jpg", "0003.jpg")


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    return Pipeline(device="cpu", cache=Cache(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="module")
def base(fountain, pipeline, tmp_path_factory) -> Path:
    images = tmp_path_factory.mktemp("even")
    for i in (0, 2, 4, 6):
        (images / f"{i:04d}.jpg").symlink_to(fountain / "images" / f"{i:04d}.jpg")
    out = tmp_path_factory.mktemp("base") / "fountain"
    build(images, out, cameras=fountain / "cameras.jsonl", conf=CONF, pipeline=pipeline,
          progress=False)
    return out


@pytest.fixture(scope="module")
def new_dir(fountain, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("new")
    for n in NEW:
        (root / n).symlink_to(fountain / "images" / n)
    return root


def _copy(base: Path, root: Path) -> Path:
    out = root / "fountain"
    shutil.copytree(base, out)
    return out


def _position_error(the_map: Map, R, t, cam, truth) -> float:
    """The query's position error (m) after aligning the map's cameras to the truth."""
    rec = the_map.models[0]
    names = [im.name for im in rec.images.values() if im.has_pose and im.name in truth]
    src = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()
                    if rec.images[i].name in names])
    dst = np.array([truth[rec.images[i].name].center for i in rec.reg_image_ids()
                    if rec.images[i].name in names])
    s, Ra, ta = umeyama(src, dst)
    c = s * Ra @ (-np.asarray(R).T @ np.asarray(t)) + ta
    return float(np.linalg.norm(c - cam.center))


def test_extend_registers_triangulates_and_localizes(base, new_dir, fountain, truth, pipeline,
                                                     tmp_path):
    """Both new images are added to the one reconstruction with observations and new points
    under the reprojection limit; the grown map checks exactly against its manifest, its
    tracks and keypoints agree, its first two images (the frame) did not move, and a
    held-back query localizes on it within 5 cm, retrieving a new image."""
    out = tmp_path / "grown"
    r = extend(base, read_new_images(new_dir, fountain / "cameras.jsonl"), out,
               pipeline=pipeline)
    assert r["written"] and [a["name"] for a in r["added"]] == list(NEW) and not r["refused"]
    for a in r["added"]:
        assert a["model"] == 0 and a["observations"] > 20 and a["points_added"] > 0
        assert a["reprojection_error_px"]["after"] < 4.0
    assert r["n_images"] == 6 and r["points_added"] == sum(a["points_added"] for a in r["added"])
    verify(out, checksums=True, exact=True)
    old, grown = Map.load(base), Map.load(out)
    assert sorted(grown.index.names) == sorted(old.names + list(NEW)) == grown.names
    rec = grown.models[0]
    assert rec.num_points3D() > old.models[0].num_points3D()
    for name in grown.names:  # keypoints.h5 says what the model says
        im = next(i for i in rec.images.values() if i.name == name)
        ids = grown.point3D_ids[name][0]
        assert len(ids) == len(im.points2D)
        assert all((p.point3D_id if p.has_point3D() else -1) == int(ids[j])
                   for j, p in enumerate(im.points2D))
    first = sorted(old.models[0].reg_image_ids())[:2]
    for iid in first:
        a, b = old.models[0].images[iid], rec.images[iid]
        assert np.allclose(a.cam_from_world().matrix(), b.cam_from_world().matrix())
    history = info(out)["history"]
    assert len(history) == 1 and history[0]["images_added"] == list(NEW)
    loc = Localizer(grown, pipeline=pipeline)
    q = loc.localize(fountain / "images" / "0005.jpg", K=truth["0005.jpg"].K)
    assert q["localized"]
    assert {d["name"] for d in q["retrieved"]} & set(NEW)
    R, t = q["cam_from_world"]["R"], q["cam_from_world"]["t"]
    assert _position_error(grown, R, t, truth["0005.jpg"], truth) < 0.05


def test_refusals_are_named_and_write_nothing(base, fountain, data_dir, pipeline, tmp_path):
    """A copy of a map image, a taken name and an image of another place are refused with
    their reasons; with nothing added nothing is written; a non-image raises."""
    images = [NewImage("copy.jpg", (base / "images" / "0002.jpg").read_bytes()),
              NewImage("0004.jpg", (fountain / "images" / "0005.jpg").read_bytes()),
              NewImage("temple.png", (data_dir / "sfm" / "temple-ring" / "images" /
                                      "templeSR0001.png").read_bytes())]
    out = tmp_path / "never"
    r = extend(base, images, out, pipeline=pipeline)
    assert not r["written"] and not out.exists() and not r["added"]
    reasons = {x["name"]: x for x in r["refused"]}
    assert reasons["copy.jpg"]["reason"] == "duplicate" and "0002.jpg" in \
        reasons["copy.jpg"]["message"]
    assert reasons["0004.jpg"]["reason"] == "name_taken"
    assert reasons["temple.png"]["reason"] == "not_localized"
    from a2pm.errors import InputError
    with pytest.raises(InputError, match="junk.jpg"):
        extend(base, [NewImage("junk.jpg", b"not an image")], out, pipeline=pipeline)
    with pytest.raises(InputError):
        NewImage("../escape.jpg", b"x")


def _cli(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "a2pm.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_cli_extends_in_place_then_refuses_the_same_images(base, new_dir, fountain, tmp_path):
    """``a2pm map extend MAP`` replaces the map (its history in ``map info``); the same images
    again are all duplicates: exit 1, the map unchanged; a second extension while one holds
    the map's lock is refused at once, naming the holder."""
    target = _copy(base, tmp_path)
    env = {**os.environ, "A2PM_CACHE_DIR": str(tmp_path / "cache")}
    args = ["map", "extend", str(target), "--images", str(new_dir), "--cameras",
            str(fountain / "cameras.jsonl"), "--no-progress", "--device", "cpu"]
    p = _cli(*args, env=env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert [a["name"] for a in json.loads(out)["added"]] == list(NEW)
    shown = subprocess.run([sys.executable, "-m", "a2pm.cli", "map", "info", str(target)],
                           capture_output=True, text=True, check=True)
    assert json.loads(shown.stdout)["history"][0]["images_added"] == list(NEW)
    manifest = (target / "map.json").read_bytes()
    p = _cli(*args, env=env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 1, err
    assert {x["reason"] for x in json.loads(out)["refused"]} == {"duplicate"}
    assert (target / "map.json").read_bytes() == manifest
    with exclusive(target.parent / f".{target.name}.a2pm-lock"):
        p = _cli(*args, env=env)
        _, err = p.communicate(timeout=600)
    assert p.returncode != 0 and "being extended by another" in err and str(os.getpid()) in err


def test_an_extension_killed_while_it_writes_leaves_the_old_map(base, new_dir, fountain,
                                                                tmp_path):
    """SIGKILL the moment the grown copy starts being written: the map is the old one, whole
    (it checks exactly against its manifest and loads); the next extension removes what
    the killed one left and lands."""
    target = _copy(base, tmp_path)
    before = (target / "map.json").read_bytes()
    env = {**os.environ, "A2PM_CACHE_DIR": str(tmp_path / "cache")}
    args = ["map", "extend", str(target), "--images", str(new_dir), "--cameras",
            str(fountain / "cameras.jsonl"), "--no-progress", "--device", "cpu"]
    p = _cli(*args, env=env)
    staging = None
    end = time.monotonic() + 600
    while p.poll() is None and time.monotonic() < end:
        staging = next(target.parent.glob(f".tmp-{target.name}.*"), None)
        if staging is not None:
            os.kill(p.pid, signal.SIGKILL)
            break
        time.sleep(0.002)
    p.communicate(timeout=60)
    assert staging is not None, "the extension finished before its copy was seen"
    assert (target / "map.json").read_bytes() == before
    verify(target, checksums=True, exact=True)
    Map.load(target)
    p = _cli(*args, env=env)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert not list(target.parent.glob(f".tmp-{target.name}.*"))
    assert len(Map.load(target).names) == 6
