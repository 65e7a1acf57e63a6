"""``Client.match_pairs`` and ``a2pm match-pairs --server``: a pair list matched through a real
service, written by the local exporters into the same database the local pipeline writes."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from a2pm.cli import main as cli
from a2pm_client import Client
from client_helpers import launch_with

pytestmark = pytest.mark.slow

SETTINGS = ["--size", "512", "--max-keypoints", "1024", "--area", "none",
            "--matcher", "xfeat_lighterglue", "--no-progress"]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = launch_with(tmp_path_factory, "none", "xfeat_lighterglue", 512)
    yield s
    s.stop()


def read_db(path):
    db = pycolmap.Database.open(str(path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        kps = {n: len(db.read_keypoints(i)) for n, i in ids.items()}
        matches = {p: len(db.read_matches(ids[p[0]], ids[p[1]]))
                   for p in [("0000.jpg", "0001.jpg"), ("0001.jpg", "0002.jpg")]}
        return kps, matches, db.num_verified_image_pairs()
    finally:
        db.close()


def test_match_pairs_remote_equals_local(server, data_dir, tmp_path, capsys):
    fountain = data_dir / "sfm" / "fountain-P11"
    pf = tmp_path / "chain.txt"
    pf.write_text("0000.jpg 0001.jpg\n0001.jpg 0002.jpg\n")
    K = json.loads((fountain / "cameras.jsonl").read_text().splitlines()[0])["K"]
    with Client(server.url) as c:
        got = c.match_pairs(fountain / "images", [("0000.jpg", "0001.jpg")], progress=False,
                            intrinsics={"0000.jpg": K, "0001.jpg": K}, size=512, area="none")
    (a, b, r), = got
    assert (a, b) == ("0000.jpg", "0001.jpg") and r.pose.model == "essential"
    assert r.pose.n_inliers > 200 and r.image0.width == 1536
    common = ["match-pairs", "--images", str(fountain / "images"), "--pairs", str(pf),
              "--cameras", str(fountain / "cameras.jsonl"), *SETTINGS]
    assert cli([*common, "--out", str(tmp_path / "remote"), "--server", server.url]) == 0
    remote = json.loads(capsys.readouterr().out)
    assert cli([*common, "--out", str(tmp_path / "local")]) == 0
    local = json.loads(capsys.readouterr().out)
    assert remote["n_matched"] == local["n_matched"] == 2
    assert remote["verified_pairs"] == local["verified_pairs"] == 2
    kr, mr, vr = read_db(tmp_path / "remote" / "database.db")
    kl, ml, vl = read_db(tmp_path / "local" / "database.db")
    assert kr.keys() == kl.keys() and vr == vl == 2
    for n in kl:  # the same pipeline on both sides: the same keypoints (up to float noise)
        assert abs(kr[n] - kl[n]) <= 0.02 * kl[n], (kr, kl)
    for p in ml:
        assert ml[p] > 300 and abs(mr[p] - ml[p]) <= 0.02 * ml[p], (mr, ml)
    # the remote folder resumes like the local one
    assert cli([*common, "--out", str(tmp_path / "remote"), "--server", server.url]) == 0
    assert json.loads(capsys.readouterr().out)["n_skipped"] == 2
