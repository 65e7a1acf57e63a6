"""Localization (issue 26) on real fountain-P11 images with real pycolmap: one small map
(the even images of 0000-0006) built once, the odd ones localized through the library and
the CLI, the results file read back and resumed, EXIF and inferred intrinsics, a map built
with another matcher, an imported COLMAP model, the archive round trip, and every bad
input of the issue."""

from __future__ import annotations

import gzip
import io
import json
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.cli import main as cli
from a2pm.errors import ArchiveError, ConfigError, InputError
from a2pm.geometry import rotation_error_deg
from a2pm.localize import Localizer, Map, build, import_model, info, pack, unpack, verify
from a2pm.localize.localize import RESULT_KEYS
from a2pm.localize.files import ResultsWriter, read_queries, read_results
from a2pm.localize.retrieval import RetrievalIndex, vlad, widen
from a2pm.pipeline import Pipeline
from a2pm.sfm.reconstruction import umeyama

pytestmark = pytest.mark.slow

# a2pm sfm's defaults (ALIKED+LightGlue at 1024 px), on four images; queries retrieve k=2
CONF: dict = {}
LOC = {"k": 2}
NAMES = [f"{i:04d}.jpg" for i in range(7)]  # the map: 0000 0002 0004 0006; queries: the odd ones
# the issue's target: 0.03 % of fountain's extent (14.8 m: 4.4 mm) and 0.05 deg, for the dev
# protocol's six-image map; this four-image map's own cameras are 0.05-0.065 deg off the truth
# after the alignment (measured), a floor for every query, hence 0.08 deg (measured: 3.2 mm,
# 0.056 deg)
POSITION_BOUND_M = 0.0044
ROTATION_BOUND_DEG = 0.08


@pytest.fixture(scope="session")
def images(fountain, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fountain7")
    for n in NAMES:
        (root / n).symlink_to(fountain / "images" / n)
    return root


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory):
    return Pipeline(device="cpu", cache=Cache(tmp_path_factory.mktemp("cache")))


@pytest.fixture(scope="session")
def built(images, fountain, pipeline, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("maps") / "fountain"
    build(images, out, cameras=fountain / "cameras.jsonl", conf=CONF, subset="even",
          pipeline=pipeline, progress=False)
    return out


@pytest.fixture(scope="session")
def the_map(built) -> Map:
    return Map.load(built)


@pytest.fixture(scope="session")
def localizer(the_map, pipeline) -> Localizer:
    loc = Localizer(the_map, LOC, pipeline=pipeline)
    loc.warm()
    return loc


def errors(the_map, result, cam, truth) -> tuple[float, float]:
    """The pose's position (m) and rotation (deg) errors after aligning the map's database
    cameras to the truth (Umeyama), as a2pm bench localize does."""
    rec = the_map.models[result["model"]]
    ims = [im for im in rec.images.values() if im.has_pose]
    s, Ra, ta = umeyama(np.array([im.projection_center() for im in ims]),
                        np.array([truth[im.name].center for im in ims]))
    R, t = np.array(result["cam_from_world"]["R"]), np.array(result["cam_from_world"]["t"])
    c = s * Ra @ (-R.T @ t) + ta
    return float(np.linalg.norm(c - cam.center)), float(rotation_error_deg(R @ Ra.T, cam.R))


# ----------------------------------------------------------------------------- the map

def test_map_folder(built, the_map):
    manifest = json.loads((built / "map.json").read_text())
    assert manifest["format"] == "a2pm-map" and manifest["version"] == 1
    assert manifest["images"] == ["0000.jpg", "0002.jpg", "0004.jpg", "0006.jpg"]
    assert manifest["settings"]["matcher"] == "aliked_lightglue"
    assert manifest["settings"]["size"] == 1024 and manifest["settings"]["subset"] == "even"
    for rel in ("keypoints.h5", "retrieval.npz", "features.h5", "images/0000.jpg",
                "models/0/points3D.bin"):
        assert rel in manifest["files"] and len(manifest["files"][rel]["sha256"]) == 64
    # the images are the originals, byte for byte
    assert (built / "images" / "0002.jpg").read_bytes() == \
        (Path(the_map.image_path("0002.jpg")).read_bytes())
    assert len(the_map.models) == 1 and the_map.models[0].num_reg_images() == 4
    # keypoints and their 3D point ids agree with the model (COLMAP's +0.5 convention undone)
    rec = the_map.models[0]
    im = next(i for i in rec.images.values() if i.name == "0004.jpg")
    ids = the_map.point3D_ids["0004.jpg"][0]
    j = int(np.nonzero(ids >= 0)[0][0])
    assert im.points2D[j].point3D_id == ids[j]
    np.testing.assert_allclose(the_map.keypoints["0004.jpg"][j], im.points2D[j].xy - 0.5,
                               atol=1e-4)
    out = info(built)
    assert out["n_images"] == 4 and out["n_models"] == 1
    assert out["models"][0]["n_points3d"] > 500
    assert out["retrieval"]["matcher"] == "aliked_lightglue"


def test_map_info_cli(built, capsys):
    assert cli(["map", "info", str(built), "--verify"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_images"] == 4 and "images" not in out["models"][0]


# ----------------------------------------------------------------------------- localizing

def test_localize_held_back_images(localizer, the_map, images, truth):
    pos, rot = [], []
    for name in ("0001.jpg", "0003.jpg", "0005.jpg"):
        r = localizer.localize(images / name, K=truth[name].K)
        assert r["localized"], r["reason"]
        assert r["intrinsics_source"] == "request" and r["reason"] is None
        assert r["inliers"] >= 300 and r["model"] == 0
        assert set(r["timings"]) == {"decode", "features", "retrieval", "matching",
                                     "correspondences", "pose", "total"}
        assert [d["name"] for d in r["retrieved"]] and \
            sum(d["inliers"] for d in r["db_images"]) >= r["inliers"]
        q = np.array(r["cam_from_world"]["qvec"])
        assert abs(np.linalg.norm(q) - 1) < 1e-9 and q[0] >= 0
        json.dumps(r)  # JSON-ready
        p, a = errors(the_map, r, truth[name], truth)
        pos.append(p)
        rot.append(a)
    assert np.median(pos) <= POSITION_BOUND_M, pos
    assert np.median(rot) <= ROTATION_BOUND_DEG, rot


def test_turned_matching_adds_to_the_upright_matches(localizer, the_map, pipeline, images,
                                                    truth):
    """``rotations``: by default the map's own (this map was built upright: [0]).  With [0,
    180] a database image whose upright match lifts too few correspondences is also matched
    turned, the matches put back into the images' own pixels (they fit the upright matches'
    epipolar geometry); one that lifts enough is matched upright only.  The pose stays within
    the bounds; an angle not a multiple of 90 is refused."""
    from a2pm.geometry import estimate_fundamental, sampson_distance
    from a2pm.image_io import read_image
    assert localizer.conf["rotations"] == [0]
    query, db = read_image(images / "0003.jpg"), "0002.jpg"
    turned = Localizer(the_map, {**LOC, "rotations": [0, 180]}, pipeline=pipeline)
    upright, both = turned._match(query, db)
    assert len(both) == len(upright.matches)  # enough upright: no turned match
    n = len(upright.matches)
    every = Localizer(the_map, {**LOC, "rotations": [0, 180], "min_inliers": 100_000},
                      pipeline=pipeline)
    _, both = every._match(query, db)
    assert len(both) > n + 200  # the turned pairs' matches come after the upright ones
    F, _ = estimate_fundamental(upright.matches.points0, upright.matches.points1, 1.0)
    back = both.select(np.arange(n, len(both)))
    assert np.median(sampson_distance(F, back.points0, back.points1)) < 1.0
    name = "0003.jpg"
    r = turned.localize(images / name, K=truth[name].K)
    assert r["localized"], r["reason"]
    p, a = errors(the_map, r, truth[name], truth)
    assert p <= POSITION_BOUND_M and a <= ROTATION_BOUND_DEG, (p, a)
    with pytest.raises(ConfigError) as info:
        Localizer(the_map, {**LOC, "rotations": [0, 45]}, pipeline=pipeline)
    assert info.value.field == "rotations"


def test_a_rolled_query_is_matched_turned_against_the_database(the_map, pipeline, images,
                                                              truth):
    """A query rolled 180 deg against every database image (ALIKED+LightGlue is not rotation
    invariant): upright only it is not localized; with ``rotations`` [0, 180] the query
    turned back matches the upright database images and its pose is the true camera's,
    turned 180 deg about its optical axis."""
    from a2pm.image_io import read_image
    from a2pm.sfm._io import Camera
    name = "0003.jpg"
    image = read_image(images / name)
    rolled = np.ascontiguousarray(image[::-1, ::-1])
    cam = truth[name]
    h, w = image.shape[:2]
    K = cam.K.copy()
    K[0, 2], K[1, 2] = w - 1 - K[0, 2], h - 1 - K[1, 2]
    roll = np.diag([-1.0, -1.0, 1.0])
    rolled_cam = Camera(w, h, K, roll @ cam.R, roll @ cam.t)
    upright = Localizer(the_map, {**LOC, "rotations": [0]}, pipeline=pipeline).localize(
        rolled, K=K)
    assert not upright["localized"] or upright["inliers"] < 100, upright["inliers"]
    r = Localizer(the_map, {**LOC, "rotations": [0, 180]}, pipeline=pipeline).localize(
        rolled, K=K)
    assert r["localized"], r["reason"]
    assert r["inliers"] > 300, r["inliers"]
    p, a = errors(the_map, r, rolled_cam, truth)
    assert p <= POSITION_BOUND_M and a <= ROTATION_BOUND_DEG, (p, a)


def test_warm_map_recomputes_nothing(localizer, images, truth):
    pm = localizer.matcher
    before = pm.feature_stats["extractions"]
    localizer.localize(images / "0003.jpg", K=truth["0003.jpg"].K)
    # the query's features at most (once: retrieval and matching share them), none of the map's
    assert pm.feature_stats["extractions"] - before <= 1
    assert localizer.warm()["cached"] == 4


def test_exif_and_inferred_intrinsics(localizer, the_map, fountain, truth, tmp_path):
    from PIL import Image
    name = "0005.jpg"
    cam = truth[name]
    f35 = cam.K[0, 0] * 43.2666 / float(np.hypot(cam.width, cam.height))
    with Image.open(fountain / "images" / name) as im:
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0xA405] = int(round(f35))  # FocalLengthIn35mmFilm, Exif IFD
        buf = io.BytesIO()
        im.save(buf, "JPEG", quality=95, exif=exif)
    data = buf.getvalue()
    r = localizer.localize(data)  # bytes: EXIF read from them
    assert r["localized"] and r["intrinsics_source"] == "exif"
    assert abs(r["K"][0][0] - cam.K[0, 0]) / cam.K[0, 0] < 0.02
    r = localizer.localize(fountain / "images" / name)  # no K, no EXIF: inferred and refined
    assert r["localized"] and r["intrinsics_source"] == "inferred"
    assert abs(r["K"][0][0] - cam.K[0, 0]) / cam.K[0, 0] < 0.02, r["K"]
    p, a = errors(the_map, r, cam, truth)
    # a free focal length trades with depth: a 1 % focal error moves the camera ~1 % of its
    # distance to the scene (measured: 0.10 m at ~8 m); the recall bin (0.25 m, 2 deg)
    assert p < 0.25 and a < 2.0, (p, a)


def test_unrelated_query_is_refused_not_raised(localizer, data_dir):
    temple = sorted((data_dir / "sfm" / "temple-ring" / "images").iterdir())[0]
    r = localizer.localize(temple)
    assert r["localized"] is False and r["cam_from_world"] is None
    assert "too few" in r["reason"]
    r = localizer.localize(np.zeros((480, 640, 3), np.uint8))
    assert r["localized"] is False and r["reason"]


def test_bad_query_input(localizer):
    with pytest.raises(InputError) as e:
        localizer.localize(np.zeros((480, 640, 3), np.uint8), K=np.eye(2))
    assert e.value.field == "K"
    with pytest.raises(InputError):
        localizer.localize(b"not an image")
    with pytest.raises(ConfigError) as e:
        Localizer(localizer.map, {"k": 0}, pipeline=localizer.pipeline)
    assert e.value.field == "k"
    with pytest.raises(ConfigError):
        Localizer(localizer.map, {"nope": 1}, pipeline=localizer.pipeline)


def test_another_matcher_than_the_maps(the_map, pipeline, images, truth):
    loc = Localizer(the_map, {**LOC, "matcher": "xfeat_lighterglue",
                              "matcher_conf": {"max_keypoints": 2048}}, pipeline=pipeline)
    assert loc.warm()["computed"] == 4  # the map stores ALIKED's features, not XFeat's
    r = loc.localize(images / "0003.jpg", K=truth["0003.jpg"].K)
    assert r["localized"], r["reason"]
    p, a = errors(the_map, r, truth["0003.jpg"], truth)
    assert p < 0.05 and a < 0.5


# ----------------------------------------------------------------------------- the CLI

def test_cli_localize_results_and_resume(built, images, fountain, tmp_path, capsys, truth):
    out = tmp_path / "poses.txt"
    args = ["localize", "--map", str(built), "--queries", str(images), "--subset", "odd",
            "--cameras", str(fountain / "cameras.jsonl"), "--out", str(out), "--no-progress",
            "--k", "2"]
    assert cli(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["localized"] == 3 and summary["skipped"] == 0
    poses = read_results(out)
    assert sorted(poses) == ["0001.jpg", "0003.jpg", "0005.jpg"]
    for line in out.read_text().splitlines():
        assert len(line.split()) == 8
    # resume: everything there is skipped
    assert cli(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["skipped"] == 3
    # a run killed in the middle of a line: the cut line is dropped and redone
    lines = out.read_text().splitlines()
    out.write_text("\n".join(lines[:2]) + "\n" + lines[2][:20])
    assert cli(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["skipped"] == 2 and summary["localized"] == 1
    again = read_results(out)
    assert sorted(again) == sorted(poses)
    for name in poses:
        np.testing.assert_allclose(again[name][1], poses[name][1], atol=1e-6)


def _coloured(patch: np.ndarray) -> bool:
    """Some pixel far from gray (the images are drawn gray: colour is what was drawn)."""
    p = patch.reshape(-1, 3).astype(int)
    return bool((p.max(axis=1) - p.min(axis=1) > 60).any())


def test_viz_draws_each_database_image(localizer, images, truth, tmp_path):
    from a2pm.localize.viz import write_query
    from a2pm.viz import display_scale
    name = "0003.jpg"
    r, query, results = localizer.localize_matches(images / name, K=truth[name].K)
    assert tuple(r) == RESULT_KEYS and r["localized"] and r["inliers"] >= 300
    assert set(results) == {d["name"] for d in r["retrieved"]}
    assert query.shape == (truth[name].height, truth[name].width, 3)
    paths = write_query(tmp_path, name, query, r, results, localizer.map)
    ranked = [d["name"] for d in r["retrieved"]]
    assert [p.relative_to(tmp_path).as_posix() for p in paths] == \
        [f"{name}/{k}_{db}.png" for k, db in enumerate(ranked, start=1)]
    for path, db in zip(paths, ranked):
        picture = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        image = localizer.map.image(db)
        s = display_scale(query.shape, image.shape)
        width = int(round(query.shape[1] * s)) + int(round(image.shape[1] * s))
        assert picture.shape[1] == width
        assert picture.shape[0] > int(round(max(query.shape[0], image.shape[0]) * s))  # text
        m = results[db].matches
        assert len(m) > 100
        # a line ends at each drawn match, in the query (left) and the database image (right)
        drawn = np.unique(np.linspace(0, len(m) - 1, 500).round().astype(int))
        dx = int(round(query.shape[1] * s))
        for i in drawn[::25]:
            for (x, y), off in ((m.points0[i], 0), (m.points1[i], dx)):
                u, v = int(round((x + 0.5) * s - 0.5)) + off, int(round((y + 0.5) * s - 0.5))
                assert _coloured(picture[max(0, v - 1):v + 2, max(0, u - 1):u + 2]), (db, i)


def test_cli_localize_viz(built, images, truth, tmp_path, capsys):
    cam = truth["0005.jpg"]
    K = cam.K
    lst = tmp_path / "queries.txt"
    lst.write_text(f"{images / '0005.jpg'} PINHOLE {cam.width} {cam.height} "
                   f"{K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}\n")
    viz = tmp_path / "viz"
    assert cli(["localize", "--map", str(built), "--queries", str(lst), "--k", "2",
                "--out", str(tmp_path / "poses.txt"), "--viz", str(viz), "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["localized"] == 1
    # the query's name as the list gives it (its path), without its root: one folder of pictures
    (folder,) = {p.parent for p in viz.rglob("*.png")}
    assert folder.name == "0005.jpg"
    pictures = sorted(folder.glob("*.png"))
    assert [p.name.split("_", 1)[0] for p in pictures] == ["1", "2"]
    for p in pictures:
        assert p.name.split("_", 1)[1].removesuffix(".png") in \
            {"0000.jpg", "0002.jpg", "0004.jpg", "0006.jpg"}
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[1] == 1600  # two 3072 px images, capped


def test_query_list_with_cameras(images, truth, tmp_path):
    cam = truth["0003.jpg"]
    K = cam.K
    lst = tmp_path / "queries.txt"
    lst.write_text(f"# hloc style\n{images / '0003.jpg'} PINHOLE {cam.width} {cam.height} "
                   f"{K[0, 0]} {K[1, 1]} {K[0, 2] + 0.5} {K[1, 2] + 0.5}\n"
                   f"{images / '0001.jpg'}\n")
    qs = read_queries(lst)
    assert [q.K is None for q in qs] == [False, True]
    np.testing.assert_allclose(qs[0].K, K)
    lst.write_text(f"{images / '0003.jpg'} OPENCV 1 2 3\n")
    with pytest.raises(InputError, match="line 1"):
        read_queries(lst)


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "a2pm.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_errors_one_line_exit_2(tmp_path, built, capsys):
    r = run_cli("map", "info", str(tmp_path / "nowhere"))  # the real command, end to end
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert r.stderr.startswith("a2pm: error: unknown map"), r.stderr
    for args in (["localize", "--map", str(tmp_path / "nowhere"), "--queries", str(tmp_path),
                  "--out", str(tmp_path / "p.txt")],
                 ["map", "unpack", str(tmp_path / "none.tar.gz"), "--out", str(tmp_path / "m")],
                 ["localize", "--map", str(built), "--queries", str(tmp_path / "nope.txt"),
                  "--out", str(tmp_path / "p.txt")],
                 ["map", "build", "--images", str(tmp_path), "--out", str(tmp_path / "m")]):
        assert cli(args) == 2, args
        err = capsys.readouterr().err
        lines = [x for x in err.splitlines() if x.strip()]
        assert len(lines) == 1 and lines[0].startswith("a2pm: error:"), err
    assert not (tmp_path / "m").exists() and not (tmp_path / "p.txt").exists()


# ----------------------------------------------------------------------------- import

def test_import_colmap_text_model(the_map, built, pipeline, tmp_path, images, truth):
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    the_map.models[0].write_text(str(model))  # COLMAP's text format, as hloc can write it
    out = import_model(tmp_path / "sparse", built / "images", tmp_path / "imported",
                       conf=CONF, pipeline=pipeline)
    assert out["n_images"] == 4 and out["settings"]["source"] == "import"
    m = Map.load(tmp_path / "imported")
    np.testing.assert_allclose(m.keypoints["0002.jpg"], the_map.keypoints["0002.jpg"], atol=1e-4)
    r = Localizer(m, LOC, pipeline=pipeline).localize(images / "0001.jpg",
                                                      K=truth["0001.jpg"].K)
    assert r["localized"]
    with pytest.raises(InputError) as e:
        import_model(tmp_path / "sparse", tmp_path, tmp_path / "imported2", pipeline=pipeline)
    assert e.value.field == "images" and not (tmp_path / "imported2").exists()


# ----------------------------------------------------------------------------- archives

def test_archive_round_trip(built, tmp_path, pipeline, images, truth, localizer):
    archive = pack(built, tmp_path / "fountain.tar.gz")
    assert pack(built, tmp_path / "again.tar.gz").read_bytes() == archive.read_bytes()
    out = unpack(archive, tmp_path / "unpacked")
    verify(out, checksums=True, exact=True)
    m = Map.load(out)
    assert m.names == localizer.map.names
    loc = Localizer(m, LOC, pipeline=pipeline)
    warm = loc.warm()
    assert warm["computed"] == 0  # from the map's stored features or the cache
    a = loc.localize(images / "0005.jpg", K=truth["0005.jpg"].K)
    b = localizer.localize(images / "0005.jpg", K=truth["0005.jpg"].K)
    np.testing.assert_allclose(a["cam_from_world"]["t"], b["cam_from_world"]["t"], atol=1e-9)
    # CLI
    assert cli(["map", "pack", str(built), "--out", str(tmp_path / "cli.tar.gz")]) == 0
    assert cli(["map", "unpack", str(tmp_path / "cli.tar.gz"), "--out",
                str(tmp_path / "cli_map")]) == 0
    assert (tmp_path / "cli_map" / "map.json").is_file()


def _tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]]) -> Path:
    with tarfile.open(path, "w:gz") as tar:
        for info_, data in members:
            tar.addfile(info_, io.BytesIO(data) if data is not None else None)
    return path


def _file(name: str, data: bytes) -> tuple[tarfile.TarInfo, bytes]:
    ti = tarfile.TarInfo(name)
    ti.size = len(data)
    return ti, data


def _map_members(built: Path, top: str = "m", change: str | None = None):
    out = []
    for p in sorted(built.rglob("*")):
        if p.is_file():
            rel = p.relative_to(built).as_posix()
            data = p.read_bytes()
            if rel == change:
                data = data[:-1] + bytes([data[-1] ^ 1])
            out.append(_file(f"{top}/{rel}", data))
    return out


@pytest.mark.parametrize("case", ["corrupt", "truncated", "checksum", "escape", "absolute",
                                  "symlink", "hardlink", "oversize", "not_a_map", "two_tops",
                                  "unlisted"])
def test_bad_archives_refused(case, built, tmp_path):
    good = pack(built, tmp_path / "good.tar.gz")
    bad = tmp_path / "bad.tar.gz"
    limits = None
    expected = case
    if case == "corrupt":
        data = bytearray(good.read_bytes())
        data[len(data) // 2: len(data) // 2 + 64] = bytes(64)
        bad.write_bytes(bytes(data))
        expected = ("corrupt", "truncated")
    elif case == "truncated":
        bad.write_bytes(good.read_bytes()[: good.stat().st_size * 2 // 3])
    elif case == "checksum":
        _tar(bad, _map_members(built, change="keypoints.h5"))
    elif case == "escape":
        _tar(bad, _map_members(built) + [_file("m/../../evil.txt", b"x")])
        expected = "unsafe_path"
    elif case == "absolute":
        _tar(bad, [_file("/tmp/evil.txt", b"x")] + _map_members(built))
        expected = "unsafe_path"
    elif case in ("symlink", "hardlink"):
        ti = tarfile.TarInfo("m/images/link.jpg")
        ti.type = tarfile.SYMTYPE if case == "symlink" else tarfile.LNKTYPE
        ti.linkname = "/etc/passwd"
        _tar(bad, _map_members(built) + [(ti, None)])
        expected = "link"
    elif case == "oversize":
        bad = good
        limits = {"max_bytes": 100_000}
    elif case == "not_a_map":
        _tar(bad, [_file("m/hello.txt", b"hello")])
    elif case == "two_tops":
        _tar(bad, _map_members(built) + [_file("other/x.txt", b"x")])
        expected = "unsafe_path"
    elif case == "unlisted":
        _tar(bad, _map_members(built) + [_file("m/images/extra.jpg", b"x")])
        expected = "checksum"
    target = tmp_path / "out" / "map"
    with pytest.raises(ArchiveError) as e:
        unpack(bad, target, limits=limits)
    assert e.value.reason in ((expected,) if isinstance(expected, str) else expected), e.value
    assert e.value.field == "archive" and e.value.message
    assert not target.exists()
    assert not (tmp_path / "evil.txt").exists() and not Path("/tmp/evil.txt").exists()
    leftovers = list((tmp_path / "out").iterdir()) if (tmp_path / "out").exists() else []
    assert leftovers == [], leftovers  # nothing half-written beside it either


def test_oversize_archive_and_existing_target(built, tmp_path):
    good = pack(built, tmp_path / "good.tar.gz")
    with pytest.raises(ArchiveError) as e:
        unpack(good, tmp_path / "m", limits={"max_archive_bytes": 1000})
    assert e.value.reason == "oversize" and e.value.status == 413
    first = unpack(good, tmp_path / "m")
    with pytest.raises(ArchiveError) as e:
        unpack(good, first)
    assert e.value.reason == "exists"


def _zeros_bomb(path, members: int, size: int):
    """A gzip'd tar of ``members`` files of ``size`` zero bytes (~1000x smaller packed)."""
    class Zeros(io.RawIOBase):
        def __init__(self, n):
            self.n = n

        def readable(self):
            return True

        def readinto(self, b):
            k = min(len(b), self.n)
            b[:k] = bytes(k)
            self.n -= k
            return k
    with gzip.open(path, "wb", compresslevel=9) as gz, tarfile.open(fileobj=gz, mode="w") as tar:
        for i in range(members):
            ti = tarfile.TarInfo(f"m/part{i}.bin")
            ti.size = size
            tar.addfile(ti, io.BufferedReader(Zeros(size), 1 << 20))
    return path


def test_a_gzip_bomb_is_stopped_while_it_streams(built, tmp_path, monkeypatch):
    """Two members of 512 MiB of zeros (about 1 MB packed): refused by the ratio limit after
    about ratio_free_bytes of writing, nothing left; a real map's archive passes; a disk
    that would fill is refused with no_space (507); nonsense limits are named."""
    from a2pm.localize import archive as archive_module
    bomb = _zeros_bomb(tmp_path / "bomb.tar.gz", 2, 512 * 2 ** 20)
    assert bomb.stat().st_size < 2 * 2 ** 20
    written = []
    real_check = archive_module._check_written
    monkeypatch.setattr(archive_module, "_check_written",
                        lambda n, *a: (written.append(n), real_check(n, *a)))
    with pytest.raises(ArchiveError) as e:
        unpack(bomb, tmp_path / "out" / "m")
    assert e.value.reason == "oversize" and e.value.status == 413
    assert "inflates more than 20 times" in e.value.message
    assert max(written) <= 32 * 2 ** 20  # a bounded amount written before the refusal
    assert not (tmp_path / "out" / "m").exists() and not list((tmp_path / "out").iterdir())
    good = pack(built, tmp_path / "good.tar.gz")
    assert unpack(good, tmp_path / "real").is_dir()
    with pytest.raises(ArchiveError) as e:
        unpack(good, tmp_path / "full", limits={"min_free_bytes": 2 ** 62})
    assert e.value.reason == "no_space" and e.value.status == 507
    assert not (tmp_path / "full").exists()
    for bad in ({"max_ratio": 0.5}, {"min_free_bytes": -1}, {"max_bytes": "many"}):
        with pytest.raises(InputError, match=f"archive limit {next(iter(bad))}"):
            unpack(good, tmp_path / "never", limits=bad)


def test_damaged_map_folder(built, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    with open(copy / "retrieval.npz", "r+b") as f:
        f.seek(100)
        f.write(b"\0" * 8)
    with pytest.raises(InputError, match="checksum of retrieval.npz") as e:
        Map.load(copy)
    assert e.value.field == "map"
    with pytest.raises(InputError, match="unknown map"):
        Map.load(tmp_path / "nowhere")
    (copy / "map.json").write_text("{}")
    with pytest.raises(InputError, match="not an a2pm-map"):
        Map.load(copy)


def test_build_refuses_bad_input_and_writes_nothing(images, tmp_path, pipeline):
    out = tmp_path / "m"
    with pytest.raises(ConfigError) as e:
        build(images, out, conf={"sfm": {"matcher": "nope"}}, pipeline=pipeline)
    assert e.value.field == "matcher"
    with pytest.raises(InputError) as e:
        build(images, out, cameras=tmp_path / "none.jsonl", pipeline=pipeline)
    assert e.value.field == "cameras"
    with pytest.raises(ConfigError) as e:
        build(images, out, subset="third", pipeline=pipeline)
    assert e.value.field == "subset"
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


# ----------------------------------------------------------------------------- retrieval

def test_vlad_and_widening():
    rng = np.random.default_rng(0)
    words = rng.standard_normal((4, 30, 16)).astype(np.float32)  # 4 "places", 30 words each

    def image(place, n=200):
        return words[place][rng.integers(0, 30, n)] + \
            0.05 * rng.standard_normal((n, 16)).astype(np.float32)
    local = {f"{i}": image(i % 4) for i in range(8)}
    index = RetrievalIndex.fit(local, {"matcher": "x", "size": 1},
                               {"n_clusters": 8, "dim": None})
    assert index.descriptors.shape == (8, 128)
    np.testing.assert_allclose(np.linalg.norm(index.descriptors, axis=1), 1, atol=1e-5)
    top = [n for n, _ in index.search(index.describe(image(1, 150)), 2)]
    assert sorted(top) == ["1", "5"]  # the images of the same place
    projected = RetrievalIndex.fit(local, {}, {"n_clusters": 8, "dim": 32})
    assert projected.descriptors.shape == (8, 32)
    assert sorted(n for n, _ in projected.search(projected.describe(image(2, 150)), 2)) == \
        ["2", "6"]
    assert vlad(np.zeros((0, 16)), index.codebook).shape == (128,)
    cov = {"a": {"b": 5, "c": 9}, "b": {"a": 5}, "c": {"a": 9, "d": 2}}
    assert widen(["a"], cov, 1) == ["a", "c"]
    assert widen(["a", "b"], cov, 2) == ["a", "b", "c"]


def test_results_writer(tmp_path):
    path = tmp_path / "r.txt"
    pose = {"cam_from_world": {"qvec": [1.0, 0.0, 0.0, 0.0], "t": [1.0, 2.0, 3.0]}}
    with ResultsWriter(path) as w:
        w.write("a.jpg", pose)
    assert path.read_text() == "a.jpg 1 0 0 0 1 2 3\n"
    with ResultsWriter(path) as w:
        assert w.done == {"a.jpg"}
        with pytest.raises(InputError):
            w.write("with space.jpg", pose)


def test_rotation_error_keeps_small_angles():
    """The truth's R are orthonormal to ~1e-6 only (6 decimals): arccos of the trace lost
    the hundredths of a degree the targets speak of; atan2 keeps them."""
    from scipy.spatial.transform import Rotation
    R = Rotation.from_rotvec(np.radians(0.04) * np.array([0.6, 0.8, 0.0])).as_matrix()
    noisy = np.round(np.eye(3) + np.random.default_rng(0).normal(0, 5e-7, (3, 3)), 6)
    assert rotation_error_deg(R, noisy) == pytest.approx(0.04, abs=0.003)
    assert rotation_error_deg(np.eye(3), -np.diag([1.0, -1.0, 1.0])) == pytest.approx(180.0)


def test_bench_against_match_calls_and_alignment(built, images, fountain, pipeline, tmp_path):
    """a2pm bench localize --match-calls and a2pm bench alignment on the session's map."""
    from a2pm.bench.alignment import bench_alignment
    from a2pm.bench.localize import bench_localize
    rows = tmp_path / "rows.jsonl"
    out = bench_localize(built, images, [fountain / "cameras.jsonl"], conf=LOC, subset="odd",
                         pipeline=pipeline, details=str(rows), progress=False, match_calls=True)
    assert out["n_queries"] == out["n_localized"] == 3 and out["match_calls"] == LOC["k"]
    assert out["ratio_to_matches"] == pytest.approx(out["seconds_per_query_warm"] /
                                                    out["match_calls_seconds"])
    # the warm localization is its match calls and little more (loose: the machine is shared)
    assert 0 < out["ratio_to_matches"] < 2.0
    stages = out["stages_per_query"]  # per stage, summing to the query's total
    assert stages["matching"] > 0 and stages["features"] > 0
    assert sum(v for k, v in stages.items() if k != "total") <= stages["total"] + 1e-3
    a = bench_alignment(built, fountain / "cameras.jsonl", rows)
    assert [r["name"] for r in a["database"]] == NAMES[0::2] and len(a["queries"]) == 3
    assert out["n_judged"] == 3 and out["not_judged"] is None
    # a cameras file with the queries' truth only: the queries still count as localized,
    # and the answer says why their positions cannot be judged (no zeros, no silence)
    only = tmp_path / "queries.jsonl"
    only.write_text("".join(line + "\n" for line in
                            (fountain / "cameras.jsonl").read_text().splitlines()
                            if line.strip() and any(n in line for n in NAMES[1::2])))
    (tmp_path / "images").symlink_to(fountain / "images")
    out = bench_localize(built, images, [only], conf=LOC, subset="odd", pipeline=pipeline,
                         progress=False)
    assert out["n_queries"] == out["n_localized"] == 3 and out["n_judged"] == 0
    assert "cannot be aligned" in out["not_judged"] and out["position_error_median"] is None
    assert a["database_position_error_centres_fit_median"] < POSITION_BOUND_M
    assert a["queries_rotation_error_deg_centres_fit_median"] <= ROTATION_BOUND_DEG
    assert len(a["database_centres_singular_values"]) == 3 and a["fits_angle_deg"] >= 0
