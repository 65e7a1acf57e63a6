"""SfM export on real fountain-P11 images: pair lists, the merged keypoints, the COLMAP
database and hloc's h5 files read back with their own libraries, tracks across a chain,
resume after a killed run, a real reconstruction, and the bad input of issue 12."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from a2pm.cache import Cache
from a2pm.cli import main as cli
from a2pm.errors import ConfigError, InputError
from a2pm.pipeline import Pipeline
from a2pm.sfm import match_pairs, sfm
from a2pm.sfm import h5 as h5io
from a2pm.sfm._io import PairStore
from a2pm.sfm.merge import one_to_one
from a2pm.sfm.pairs import exhaustive_pairs, read_pairs, sequential_pairs

pytestmark = pytest.mark.slow

# small: the whole file stays within a few minutes on 2 cores
CONF = {"area": "none", "matcher": "xfeat_lighterglue", "size": 512,
        "matcher_conf": {"max_keypoints": 1024}}


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """One pipeline (models loaded once) on one cache: each image's features extracted once."""
    return Pipeline(device="cpu", cache=Cache(tmp_path_factory.mktemp("cache")))


def pairs_file(path: Path, pairs) -> Path:
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


@pytest.fixture(scope="module")
def chain(fountain, pipeline, tmp_path_factory):
    """0000-0001 and 0001-0002 only, matched and mapped: a point seen in 0000 and 0002 can
    only reach both through 0001's merged keypoints."""
    root = tmp_path_factory.mktemp("chain")
    pf = pairs_file(root / "chain.txt", [("0000.jpg", "0001.jpg"), ("0001.jpg", "0002.jpg")])
    out = root / "out"
    summary = sfm(CONF, fountain / "images", out, cameras=fountain / "cameras.jsonl",
                  pairs=pf, progress=False, pipeline=pipeline)
    return out, summary


def test_pair_lists(fountain, tmp_path):
    names = [f"{i:04d}.jpg" for i in range(5)]
    assert len(exhaustive_pairs(names)) == 10
    assert sequential_pairs(names, 2) == [("0000.jpg", "0001.jpg"), ("0000.jpg", "0002.jpg"),
                                          ("0001.jpg", "0002.jpg"), ("0001.jpg", "0003.jpg"),
                                          ("0002.jpg", "0003.jpg"), ("0002.jpg", "0004.jpg"),
                                          ("0003.jpg", "0004.jpg")]
    pf = tmp_path / "p.txt"
    pf.write_text("# comment\n0000.jpg 0001.jpg\n\n0001.jpg 0000.jpg\n0002.jpg   0003.jpg\n")
    assert read_pairs(pf, names) == [("0000.jpg", "0001.jpg"), ("0002.jpg", "0003.jpg")]
    pf.write_text("0000.jpg 0001.jpg\n0000.jpg\n")
    with pytest.raises(InputError, match=r"p\.txt line 2: expected two image names"):
        read_pairs(pf, names)
    pf.write_text("0000.jpg 0001.jpg\n0001.jpg 0002.jpg\n0003.jpg 9999.jpg\n"
                  "x.jpg 0000.jpg\n9999.jpg 0001.jpg\n")
    with pytest.raises(InputError, match=r"2 image name\(s\) not in the images folder: "
                                         r"'9999\.jpg' \(line 3\), 'x\.jpg' \(line 4\)$"):
        read_pairs(pf, names)


def test_one_to_one_keeps_the_best_match_per_keypoint():
    k0 = np.array([0, 0, 1, 2, 2, 3])
    k1 = np.array([5, 6, 6, 7, 7, 8])
    keep = one_to_one(k0, k1, np.array([0.9, 0.5, 0.8, 0.3, 0.4, 0.1]))
    kept = {(int(a), int(b)) for a, b in zip(k0[keep], k1[keep])}
    assert kept == {(0, 5), (1, 6), (2, 7), (3, 8)}


def test_merge_joins_points_that_differ_between_pairs():
    """B's points differ by 0.3 px (at the matching size) between its two pairs, as area crops
    and XFeat* make them: on the grid they become one keypoint, so A-B-C chain up."""
    from a2pm.sfm._io import PairRecord
    from a2pm.sfm.merge import main as merge

    rng = np.random.default_rng(0)
    b = rng.uniform(10, 500, (50, 2)).round() + 0.1
    ones = np.ones(50)
    ab = PairRecord("A", "B", b + 5, b, ones, ones > 0)
    bc = PairRecord("B", "C", b + 0.3 / 0.5, b - 7, ones, ones > 0)  # scale 0.5: 0.6 px full size
    merged = merge({"grid_px": 1.0}, [ab, bc], {"A": 0.5, "B": 0.5, "C": 0.5})
    assert len(merged.keypoints["B"]) == 50
    m_ab, m_bc = merged.pairs[("A", "B")].matches, merged.pairs[("B", "C")].matches
    assert set(m_ab[:, 1]) == set(m_bc[:, 0])  # every B keypoint in both pairs: tracks of 3
    def rows(p):
        return p[np.lexsort(p.T[::-1])]
    assert np.allclose(rows(merged.keypoints["B"]), rows(b + 0.3))  # at the mean of the two
    exact = merge({"grid_px": 0.0}, [ab, bc], {"A": 0.5, "B": 0.5, "C": 0.5})
    assert len(exact.keypoints["B"]) == 100  # without the grid: two keypoints each, no tracks


def test_chain_database_and_h5_read_back(chain):
    out, summary = chain
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        images = {im.name: im.image_id for im in db.read_all_images()}
        assert sorted(images) == ["0000.jpg", "0001.jpg", "0002.jpg"]
        assert db.num_cameras() == 1  # fountain-P11: one K for all images
        cam = db.read_all_cameras()[0]
        assert cam.model_name == "PINHOLE" and cam.width == 1536 and cam.height == 1024
        assert np.allclose(cam.params, [1379.74, 1382.08, 760.595, 503.655])
        total_kps = 0
        for name, image_id in images.items():
            kps = db.read_keypoints(image_id)
            h5 = h5io.read_features(out / "features.h5", name)
            assert len(kps) == len(h5) > 300
            assert np.allclose(kps[:, :2], h5 + 0.5, atol=1e-3)  # COLMAP's pixel convention
            total_kps += len(kps)
        assert db.num_keypoints() == total_kps
        n_matches = 0
        for a, b in [("0000.jpg", "0001.jpg"), ("0001.jpg", "0002.jpg")]:
            m = db.read_matches(images[a], images[b]).astype(np.int64)
            h5m, scores = h5io.read_matches(out / "matches.h5", a, b)
            assert len(m) > 300 and len(h5m) == len(m) and (scores > 0).all()
            assert {tuple(x) for x in m} == {tuple(x) for x in h5m}
            assert len(np.unique(m[:, 0])) == len(m) == len(np.unique(m[:, 1]))  # one-to-one
            tvg = db.read_two_view_geometry(images[a], images[b])
            assert tvg.config == pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            inl = {tuple(x) for x in tvg.inlier_matches.astype(np.int64)}
            assert 0.5 * len(m) < len(inl) <= len(m) and inl <= {tuple(x) for x in m}
            n_matches += len(m)
        assert db.num_matches() == n_matches
    finally:
        db.close()
    assert (out / "pairs.txt").read_text() == "0000.jpg 0001.jpg\n0001.jpg 0002.jpg\n"
    assert not [p for p in out.rglob(".tmp-*")]


def test_chain_gives_tracks_of_length_three(chain):
    out, summary = chain
    assert summary["n_registered"] == 3
    rec = pycolmap.Reconstruction(out / "model")
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    assert (lengths == 3).sum() > 100, np.bincount(lengths)
    assert set(json.loads((out / "summary.json").read_text())) == {
        "n_images", "n_registered", "n_points3d", "mean_reprojection_error_px",
        "mean_track_length", "n_pairs", "seconds", "position_error_median",
        "rotation_error_median_deg", "registered_names", "timings", "skipped_images"}
    assert set(summary["timings"]) == {"images", "pairs", "export", "mapping"}
    assert all(v >= 0 for v in summary["timings"].values())


def test_five_image_reconstruction_registers_all(fountain, pipeline, tmp_path):
    pf = pairs_file(tmp_path / "p.txt", exhaustive_pairs([f"{i:04d}.jpg" for i in range(5)]))
    summary = sfm(CONF, fountain / "images", tmp_path / "out", cameras=fountain / "cameras.jsonl",
                  pairs=pf, progress=False, pipeline=pipeline)
    assert summary["n_registered"] == summary["n_images"] == 5 and summary["n_pairs"] == 10
    assert summary["n_points3d"] > 500 and summary["mean_reprojection_error_px"] < 1.5
    assert summary["mean_track_length"] > 3.0
    gt = [json.loads(line) for line in (fountain / "cameras.jsonl").read_text().splitlines()][:5]
    centres = np.array([-np.array(c["R"]).T @ np.array(c["t"]) for c in gt])
    extent = max(np.linalg.norm(a - b) for a in centres for b in centres)
    assert summary["position_error_median"] < 0.02 * extent
    # (5 neighbouring cameras on an arc align less well in rotation than all 11: 0.05 deg)
    assert summary["rotation_error_median_deg"] < 2.0
    # the global mapper on the same database registers every image too
    from a2pm.sfm.reconstruction import map_database
    models = map_database({"method": "global"}, tmp_path / "out", fountain / "images", True)
    assert len(models) == 1 and models[0].num_reg_images() == 5
    # the per-image features: 5 images extracted once (by this test or the chain's), 10 pairs
    pm = pipeline._part("matcher", "xfeat_lighterglue", CONF["matcher_conf"])
    assert pm.feature_stats["extractions"] <= 5 and pm.feature_stats["hits"] >= 20 - 5


def test_without_intrinsics_fundamental_matrices(fountain, pipeline, tmp_path):
    pf = pairs_file(tmp_path / "p.txt", [("0004.jpg", "0005.jpg")])
    done = match_pairs(CONF, fountain / "images", tmp_path / "out", pairs=pf, progress=False,
                       pipeline=pipeline)
    assert done["verified_pairs"] == 1 and done["cameras"] == 1
    db = pycolmap.Database.open(str(tmp_path / "out" / "database.db"))
    try:
        cam = db.read_all_cameras()[0]
        assert cam.model_name == "SIMPLE_RADIAL" and not cam.has_prior_focal_length
        assert np.isclose(cam.params[0], 1.2 * 1536)
        tvg = db.read_two_view_geometries()[1][0]
        assert tvg.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
        assert len(tvg.inlier_matches) > 100
    finally:
        db.close()


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "a2pm.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})


def test_resume_after_a_killed_run(fountain, tmp_path):
    # 4 images, 6 pairs (CI time): the kill lands after the first pair, the rest resume
    pf = pairs_file(tmp_path / "p.txt", exhaustive_pairs([f"{i:04d}.jpg" for i in range(6, 10)]))
    out = tmp_path / "out"
    args = ["match-pairs", "--images", fountain / "images", "--pairs", pf, "--out", out,
            "--matcher", "sift", "--size", 320, "--no-progress"]
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE", "A2PM_CACHE_DIR": str(tmp_path / "c")}
    proc = subprocess.Popen([sys.executable, "-m", "a2pm.cli", *map(str, args)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    def stored():  # whole pairs only: a pair being written is a ".tmp-*.npz" until renamed
        return [p for p in (out / "pairs").glob("*.npz") if not p.name.startswith(".tmp-")]
    while time.monotonic() < deadline and not stored():
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = {p: p.stat().st_mtime_ns for p in stored()}
    assert 1 <= len(done) < 6 and not (out / "database.db").exists()
    for p in done:  # every stored pair is whole
        np.load(p)["points0"]
    again = subprocess.run([sys.executable, "-m", "a2pm.cli", *map(str, args)], env=env,
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    report = json.loads(again.stdout)
    assert report["n_skipped"] == len(done) and report["n_matched"] == 6 - len(done)
    assert all(p.stat().st_mtime_ns == t for p, t in done.items())  # not redone
    assert report["verified_pairs"] >= 4 and (out / "database.db").is_file()
    assert not [p for p in out.rglob(".tmp-*")]
    # the same files, in content, as a run that was never killed (a cache of its own)
    whole = tmp_path / "whole"
    clean = subprocess.run([sys.executable, "-m", "a2pm.cli",
                            *map(str, [*args[:6], whole, *args[7:]])],
                           env={**env, "A2PM_CACHE_DIR": str(tmp_path / "c2")},
                           capture_output=True, text=True, timeout=600)
    assert clean.returncode == 0, clean.stderr
    assert_same_outputs(out, whole)
    # the same folder with other settings is refused, and nothing in it changes
    before = (out / "database.db").stat().st_mtime_ns
    other = run_cli(*args[:-3], "--size", 256)
    assert other.returncode == 2 and other.stderr.count("\n") == 1
    assert "other settings" in other.stderr and "size 320 (now 256)" in other.stderr
    assert (out / "database.db").stat().st_mtime_ns == before


def assert_same_outputs(a: Path, b: Path) -> None:
    """Two SfM folders hold the same pairs, stored matches, h5 datasets and database rows."""
    import h5py
    assert (a / "pairs.txt").read_bytes() == (b / "pairs.txt").read_bytes()
    stored_a, stored_b = sorted((a / "pairs").glob("*.npz")), sorted((b / "pairs").glob("*.npz"))
    assert [p.name for p in stored_a] == [p.name for p in stored_b]
    for pa, pb in zip(stored_a, stored_b):
        with np.load(pa) as za, np.load(pb) as zb:
            assert za.files == zb.files
            for k in za.files:
                np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{pa.name} {k}")
    for name in ("features.h5", "matches.h5"):
        with h5py.File(a / name) as fa, h5py.File(b / name) as fb:
            keys_a, keys_b = [], []
            fa.visititems(lambda k, v: keys_a.append(k) if isinstance(v, h5py.Dataset) else None)
            fb.visititems(lambda k, v: keys_b.append(k) if isinstance(v, h5py.Dataset) else None)
            assert keys_a == keys_b and keys_a
            for k in keys_a:
                np.testing.assert_array_equal(fa[k][()], fb[k][()], err_msg=f"{name} {k}")
    da, db = (pycolmap.Database.open(str(x / "database.db")) for x in (a, b))
    try:
        ia = {im.name: im.image_id for im in da.read_all_images()}
        ib = {im.name: im.image_id for im in db.read_all_images()}
        assert ia == ib
        for image_id in ia.values():
            np.testing.assert_array_equal(da.read_keypoints(image_id), db.read_keypoints(image_id))
        pa, ga = da.read_two_view_geometries()
        pb, gb = db.read_two_view_geometries()
        assert list(pa) == list(pb)
        for x, y in zip(ga, gb):
            np.testing.assert_array_equal(x.inlier_matches, y.inlier_matches)
        for pair_id in pa:
            pair = pycolmap.pair_id_to_image_pair(pair_id)
            np.testing.assert_array_equal(da.read_matches(*pair), db.read_matches(*pair))
    finally:
        da.close()
        db.close()


def write_blank(path: Path) -> None:
    cv2.imwrite(str(path), np.full((240, 320), 128, np.uint8))


def test_bad_input_one_line_exit_2_nothing_written(fountain, tmp_path, capsys):
    out = tmp_path / "out"
    empty = tmp_path / "empty"
    empty.mkdir()

    def fails(*args, expect):
        assert cli([*map(str, args), "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and expect in err, err
        assert not out.exists()
    fails("match-pairs", "--images", empty, expect="no images in")
    pf = tmp_path / "p.txt"
    pf.write_text("0000.jpg 0001.jpg\n0001.jpg,0002.jpg\n")
    fails("sfm", "--images", fountain / "images", "--pairs", pf, expect="p.txt line 2")
    pf.write_text("0000.jpg 0001.jpg\n0001.jpg missing.jpg\n")
    fails("sfm", "--images", fountain / "images", "--pairs", pf,
          expect="not in the images folder: 'missing.jpg' (line 2)")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.jpg").write_bytes(b"not a jpeg at all")
    write_blank(bad / "blank.png")
    fails("match-pairs", "--images", bad, expect="image broken.jpg: cannot read")
    fails("match-pairs", "--images", fountain / "images", "--matcher", "magic",
          expect="unknown matcher 'magic'")
    fails("match-pairs", "--images", fountain / "images", "--cameras", tmp_path / "nope.jsonl",
          expect="--cameras: cannot read")
    out.mkdir()
    (out / "database.db").write_bytes(b"someone else's")
    assert cli(["match-pairs", "--images", str(fountain / "images"), "--out", str(out)]) == 2
    assert "without a settings.json" in capsys.readouterr().err
    assert (out / "database.db").read_bytes() == b"someone else's"


def test_pair_without_matches_and_nothing_registered(fountain, tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    write_blank(images / "blank.png")
    os.symlink(fountain / "images" / "0000.jpg", images / "0000.jpg")
    out = tmp_path / "out"
    assert cli(["sfm", "--images", str(images), "--out", str(out), "--size", "320",
                "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "no image was registered" in captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_registered"] == 0 and summary["n_images"] == 2 and summary["n_pairs"] == 1
    assert json.loads(captured.out) == summary
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        assert db.num_images() == 2 and db.num_matches() == 0
        assert db.num_verified_image_pairs() == 0
    finally:
        db.close()
    m, _ = h5io.read_matches(out / "matches.h5", "0000.jpg", "blank.png")
    assert len(m) == 0
    assert not (out / "model").exists()


def test_unknown_preset_and_setting():
    from a2pm.sfm import resolve_conf
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve_conf("fastest")
    with pytest.raises(ConfigError, match="unknown setting 'grid'"):
        resolve_conf({"grid": 2})
    assert resolve_conf(None)["matcher"] == "aliked_lightglue"
    conf = resolve_conf("dmesa-xfeat", size=640)
    assert (conf["area"], conf["matcher"], conf["size"]) == ("dmesa", "xfeat_lighterglue", 640)


def test_pair_without_baseline_is_panoramic():
    """An E pair that its rotation alone explains (one camera twice) is written PANORAMIC, with
    no translation; a pair with a baseline stays CALIBRATED (COLMAP's 4 px, ratio 0.8)."""
    from a2pm.sfm._io import PairRecord
    from a2pm.sfm.colmap import _two_view_geometry
    rng = np.random.default_rng(0)
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    X = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(4, 6, 200)]
    R, _ = cv2.Rodrigues(np.array([0.0, 0.1, 0.02]))

    def project(t):
        x = (K @ (X @ R.T + t).T).T
        return x[:, :2] / x[:, 2:]

    p0 = (K @ X.T).T
    p0 = p0[:, :2] / p0[:, 2:]
    conf = pycolmap.TwoViewGeometryConfiguration
    for t, expected in ((np.zeros(3), conf.PANORAMIC),
                        (np.array([1.0, 0, 0]), conf.CALIBRATED)):
        t_unit = t / np.linalg.norm(t) if t.any() else np.array([0.0, 0, 1])  # E's arbitrary t
        rec = PairRecord("a", "b", p0, project(t), np.ones(len(X)), np.ones(len(X), bool), "E",
                         F=np.eye(3), E=np.eye(3), R=R, t=t_unit)
        tvg = _two_view_geometry(pycolmap, rec, np.c_[np.arange(len(X)), np.arange(len(X))],
                                 K, K)
        assert tvg.config == expected
        if expected == conf.PANORAMIC:
            assert np.allclose(tvg.cam2_from_cam1.translation, 0)


def test_unknown_mapping_method(fountain, tmp_path, capsys):
    """A bad mapping setting is refused before any matching: the library, and ``a2pm sfm
    --mapping`` in one line with exit status 2 and nothing written."""
    from a2pm.sfm import resolve_conf
    from a2pm.sfm.reconstruction import map_database
    with pytest.raises(ConfigError, match="mapping method"):
        map_database({"method": "hierarchical"}, ".", ".", True)
    with pytest.raises(ConfigError, match="mapper.nope"):
        resolve_conf(None, mapping={"options": {"mapper.nope": 1}})
    assert resolve_conf(None, mapping={"method": "global"})["mapping"]["method"] == "global"
    out = tmp_path / "out"
    for flag, expect in (("method=hierarchical", "mapping method"),
                         ("mapper.nope=1", "mapper.nope")):
        assert cli(["sfm", "--images", str(fountain / "images"), "--out", str(out),
                    "--mapping", flag, "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expect in err[0], err
        assert not out.exists()


def test_rotated_points_map_back_to_their_pixels():
    from a2pm.sfm.match import rotate_image, unrotate_points
    image = np.arange(4 * 6).reshape(4, 6)  # 6 wide, 4 high
    for angle in (0, 90, 180, 270):
        turned = rotate_image(image, angle)
        ys, xs = np.mgrid[0:turned.shape[0], 0:turned.shape[1]]
        back = unrotate_points(np.c_[xs.ravel(), ys.ravel()], angle, 6, 4).astype(int)
        assert (image[back[:, 1], back[:, 0]] == turned.ravel()).all(), angle


def test_bad_rotations_refused(tmp_path, capsys):
    from a2pm.sfm import resolve_conf
    from a2pm.sfm.match import check_rotations
    for bad in ([180], [0, 45], [0, 180, 180], 180, [0, True]):
        with pytest.raises(ConfigError, match="rotations"):
            check_rotations(bad, 15)
    with pytest.raises(ConfigError, match="rotation_min_inliers"):
        check_rotations([0, 180], 0)
    assert resolve_conf(None)["rotations"] == [0]
    assert cli(["sfm", "--images", str(tmp_path), "--out", str(tmp_path / "o"),
                "--rotations", "0,x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rotations" in err[0]


def _sampson(p0, p1, cam0, cam1) -> np.ndarray:
    R = cam1.R @ cam0.R.T
    t = cam1.t - R @ cam0.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(cam1.K).T @ tx @ R @ np.linalg.inv(cam0.K)
    x0, x1 = np.c_[p0, np.ones(len(p0))], np.c_[p1, np.ones(len(p1))]
    Fx0, Ftx1 = x0 @ F.T, x1 @ F
    return np.abs(np.sum(x1 * Fx0, 1)) / np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 +
                                                  Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)


def test_rotations_match_a_pair_rolled_180_deg(data_dir, pipeline, tmp_path):
    """temple-ring 0005 and 0013 stand 25 deg apart on the ring, 0013's camera rolled 180 deg:
    upright, ALIKED+LightGlue verifies next to nothing; with rotations [0, 180] the pair is
    matched turned, and its verified matches, put back into 0013's pixels, lie on the true
    epipolar lines."""
    from a2pm.sfm._io import PairStore, read_camera_lines
    temple = data_dir / "sfm" / "temple-ring"
    a, b = "templeSR0005.png", "templeSR0013.png"
    pf = pairs_file(tmp_path / "pair.txt", [(a, b)])
    conf = {"area": "none", "matcher": "aliked_lightglue", "size": 640,
            "matcher_conf": {"max_keypoints": 1024}}
    kw = dict(cameras=temple / "cameras.jsonl", pairs=pf, progress=False, pipeline=pipeline)
    match_pairs(conf, temple / "images", tmp_path / "upright", **kw)
    match_pairs({**conf, "rotations": [0, 180]}, temple / "images", tmp_path / "turned", **kw)
    up = PairStore(tmp_path / "upright").read(a, b)
    turned = PairStore(tmp_path / "turned").read(a, b)
    assert up.inliers.sum() < 15
    assert turned.model == "E" and turned.inliers.sum() >= 100
    cams = {p.name: c for p, c in read_camera_lines(temple / "cameras.jsonl").items()}
    d = _sampson(turned.points0[turned.inliers], turned.points1[turned.inliers], cams[a], cams[b])
    assert np.median(d) < 1.0
    settings = json.loads((tmp_path / "turned" / "settings.json").read_text())
    assert settings["rotations"] == [0, 180]
    assert "rotations" not in json.loads((tmp_path / "upright" / "settings.json").read_text())


def test_verification_estimator_option(fountain, tmp_path):
    from a2pm.sfm import resolve_conf
    assert resolve_conf(None)["estimator"] is None  # the pipeline's MAGSAC++
    with pytest.raises(ConfigError, match="estimator"):
        match_pairs({**CONF, "estimator": "ransac"}, fountain / "images", tmp_path / "o",
                    progress=False)
    with pytest.raises(ConfigError, match="threshold"):
        match_pairs({**CONF, "estimator": "poselib", "estimator_threshold": -1},
                    fountain / "images", tmp_path / "o", progress=False)
    assert not (tmp_path / "o").exists()


def mixed_scenes(data_dir: Path, root: Path, per_scene: int = 3) -> Path:
    """A folder of two scenes' first images, names prefixed by scene."""
    images = root / "mixed"
    images.mkdir()
    for scene, prefix in (("fountain-P11", "fountain"), ("Herz-Jesus-P8", "herzjesu")):
        for i in range(per_scene):
            os.symlink(data_dir / "sfm" / scene / "images" / f"{i:04d}.jpg",
                       images / f"{prefix}-{i:04d}.jpg")
    return images


def test_retrieval_pairs_find_the_scenes_and_join_sequential(data_dir, tmp_path):
    """Each image with its 2 nearest by the retrieval descriptor, on two scenes of 3: the
    pairs stay inside their scene; every image is extracted once, before any pair."""
    images = mixed_scenes(data_dir, tmp_path)
    pipeline = Pipeline(device="cpu", cache=Cache(tmp_path / "cache"))
    done = match_pairs(CONF, images, tmp_path / "r", retrieval=2, progress=False,
                       pipeline=pipeline)
    pairs = [tuple(line.split()) for line in (tmp_path / "r" / "pairs.txt").read_text().splitlines()]
    assert len(pairs) == 6 and all(a.split("-")[0] == b.split("-")[0] for a, b in pairs), pairs
    pm = pipeline._part("matcher", CONF["matcher"], CONF["matcher_conf"])
    assert pm.feature_stats["extractions"] == 6
    assert done["n_matched"] == 6 and set(done["timings"]) == {"images", "pairs", "export"}
    # with --sequential 1: the neighbours too (one of them across the scenes), each pair once
    done = match_pairs(CONF, images, tmp_path / "rs", retrieval=2, sequential=1,
                       progress=False, pipeline=pipeline)
    both = [tuple(line.split()) for line in (tmp_path / "rs" / "pairs.txt").read_text().splitlines()]
    assert set(both) == set(pairs) | {("fountain-0002.jpg", "herzjesu-0000.jpg")}
    assert len(both) == 7 and pm.feature_stats["extractions"] == 6
    with pytest.raises(InputError, match="--exhaustive takes every pair"):
        match_pairs(CONF, images, tmp_path / "x", retrieval=2, exhaustive=True, progress=False,
                    pipeline=pipeline)
    with pytest.raises(InputError, match="--retrieval must be a positive whole number"):
        match_pairs(CONF, images, tmp_path / "x", retrieval=0, progress=False, pipeline=pipeline)
    assert not (tmp_path / "x").exists()


def test_a_second_run_on_the_same_folder_is_refused(fountain, tmp_path):
    """The folder's lock: held by a live process, a second run is refused at once; the
    lock dies with its holder (SIGKILL), and the temporary files it left are removed."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "pairs").mkdir()
    (out / "pairs" / ".tmp-left.npz.abc").write_bytes(b"half")
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom a2pm.sfm._io import PairStore\n"
         f"with PairStore({str(out)!r}).lock():\n    print('held', flush=True)\n"
         "    time.sleep(600)\n"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert not (out / "pairs" / ".tmp-left.npz.abc").exists()
        with pytest.raises(ConfigError, match=f"pid {holder.pid}"):
            with PairStore(out).lock():
                pass
    finally:
        holder.kill()
        holder.wait()
    with PairStore(out).lock():  # freed by the kernel
        pass


def test_unreadable_truncated_and_duplicate_images_are_skipped_not_fatal(fountain, tmp_path,
                                                                          caplog):
    """A folder with a file that is no image, a JPEG cut in half (its header reads, its
    pixels do not) and a second copy of an image: each skipped with a warning naming it,
    listed in the answer with its pairs left out; the other pairs matched and exported."""
    images = tmp_path / "images"
    images.mkdir()
    for i in range(4):
        os.symlink(fountain / "images" / f"{i:04d}.jpg", images / f"{i:04d}.jpg")
    (images / "0001b.jpg").write_bytes((fountain / "images" / "0001.jpg").read_bytes())
    (images / "0002x.jpg").write_bytes((fountain / "images" / "0002.jpg").read_bytes()[:20000])
    (images / "notes.jpg").write_text("not an image")
    conf = {"matcher": "sift", "size": 320}
    with caplog.at_level("WARNING"):
        done = match_pairs(conf, images, tmp_path / "out", sequential=2, progress=False)
    skipped = done["skipped_images"]
    assert set(skipped) == {"0001b.jpg", "0002x.jpg", "notes.jpg"}, skipped
    assert "the same file content as 0001.jpg" in skipped["0001b.jpg"]
    assert "cannot decode" in skipped["0002x.jpg"] and "cannot read" in skipped["notes.jpg"]
    for name in skipped:
        assert any(name in r.getMessage() and r.levelname == "WARNING" for r in caplog.records)
    pairs = [tuple(x.split()) for x in (tmp_path / "out" / "pairs.txt").read_text().splitlines()]
    assert pairs and not {n for p in pairs for n in p} & set(skipped)
    assert done["n_pairs"] == len(pairs) == done["n_matched"] and done["images"] == 4
