"""``a2pm match --viz/--json`` and ``a2pm.viz.draw_match`` on a real rgbd pair (real models)."""

from __future__ import annotations

import contextlib
import io
import json

import cv2
import numpy as np
import pytest

from a2pm.cli import main
from a2pm.image_io import read_image
from a2pm.viz import (AREA_COLOURS, INLIER_COLOUR, OUTLIER_COLOUR, display_scale, draw_match,
                      match_view)

K = "518,519,325.5,253.5"


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _pair(data_dir):
    return str(data_dir / "rgbd" / "color" / "1.png"), str(data_dir / "rgbd" / "color" / "2.png")


def _match(data_dir, tmp, area: str, matcher: str) -> dict:
    im0, im1 = _pair(data_dir)
    viz, js = tmp / f"{area}.png", tmp / f"{area}.json"
    rc, out, err = _run(["match", im0, im1, "--area", area, "--matcher", matcher, "--size", "320",
                         "--K0", K, "--K1", K, "--viz", str(viz), "--json", str(js), "--no-cache"])
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    picture = cv2.imread(str(viz), cv2.IMREAD_COLOR)
    assert picture is not None
    return {"summary": json.loads(lines[0]), "doc": json.loads(js.read_text()),
            "picture": cv2.cvtColor(picture, cv2.COLOR_BGR2RGB),
            "image0": read_image(im0), "image1": read_image(im1)}


@pytest.fixture(scope="module")
def plain(data_dir, tmp_path_factory):
    return _match(data_dir, tmp_path_factory.mktemp("viz"), "none", "sift")


@pytest.fixture(scope="module")
def dmesa(data_dir, tmp_path_factory):
    return _match(data_dir, tmp_path_factory.mktemp("viz"), "dmesa", "xfeat_lighterglue")


def _near(patch: np.ndarray, colour, tol: int = 40) -> bool:
    return bool((np.abs(patch.reshape(-1, 3).astype(int) - np.array(colour)).max(axis=1)
                 <= tol).any())


def _coloured(patch: np.ndarray) -> bool:
    """Some pixel of ``patch`` is far from gray (the images are drawn gray)."""
    p = patch.reshape(-1, 3).astype(int)
    return bool((p.max(axis=1) - p.min(axis=1) > 60).any())


def _check_endpoints(picture, doc, image0, s: float, n: int = 12) -> None:
    p0 = np.asarray(doc["matches"]["points0"])
    p1 = np.asarray(doc["matches"]["points1"])
    mask = np.asarray(doc["pose"]["inlier_mask"], dtype=bool)
    dx = int(round(image0.shape[1] * s))
    for i in np.linspace(0, len(p0) - 1, min(n, len(p0))).astype(int):
        colour = INLIER_COLOUR if mask[i] else OUTLIER_COLOUR
        for (x, y), off in ((p0[i], 0), (p1[i], dx)):
            u, v = int(round((x + 0.5) * s - 0.5)) + off, int(round((y + 0.5) * s - 0.5))
            patch = picture[max(0, v - 1):v + 2, max(0, u - 1):u + 2]
            assert _coloured(patch), (i, u, v, patch)
            if not doc["areas"]:  # with areas a box may lie over the point
                assert _near(patch, colour) or _near(patch, INLIER_COLOUR) \
                    or _near(patch, OUTLIER_COLOUR)


def test_match_cli_plain_draws_lines_and_json_agrees(plain):
    doc, summary, picture = plain["doc"], plain["summary"], plain["picture"]
    assert summary["matches"] == doc["matches"]["count"] == len(doc["matches"]["points0"]) > 10
    assert summary["inliers"] == doc["pose"]["n_inliers"] == sum(doc["pose"]["inlier_mask"])
    assert summary["pose"] == doc["pose"]["model"] == "essential"
    assert set(summary["timings"]) == set(doc["timings"]) >= {"point_matching", "pose"}
    assert doc["areas"] == [] and doc["settings"]["matcher"] == "sift"
    im0, im1 = plain["image0"], plain["image1"]
    s = display_scale(im0.shape, im1.shape)
    assert s == 1.0 and picture.shape[1] == im0.shape[1] + im1.shape[1]
    assert picture.shape[0] > max(im0.shape[0], im1.shape[0])  # the text strip
    _check_endpoints(picture, doc, im0, s)
    # away from every match and box the picture is gray: the image itself, dimmed
    top = picture[:im0.shape[0], :im0.shape[1] + im1.shape[1]].astype(int)
    assert (top.max(axis=2) - top.min(axis=2) <= 60).mean() > 0.8


def test_draw_match_from_json_scaled(plain):
    """The service's JSON shape drawn at a capped width: coordinates follow the shared scale."""
    im0, im1, doc = plain["image0"], plain["image1"], plain["doc"]
    picture = draw_match(im0, im1, doc, max_width=800)
    s = display_scale(im0.shape, im1.shape, 800)
    assert s == pytest.approx(800 / 1280) and picture.shape[1] == 800
    assert picture.dtype == np.uint8 and picture.ndim == 3
    _check_endpoints(picture, doc, im0, s)
    view = match_view(doc)
    assert view["pose_kind"] == "essential" and view["n_inliers"] == doc["pose"]["n_inliers"]
    gray = draw_match(cv2.cvtColor(im0, cv2.COLOR_RGB2GRAY), im1, doc, max_lines=5,
                      inliers_only=True)
    assert gray.shape[1] == 1280


def test_match_cli_dmesa_draws_area_boxes(dmesa):
    doc, picture, im0 = dmesa["doc"], dmesa["picture"], dmesa["image0"]
    assert dmesa["summary"]["matches"] == doc["matches"]["count"]
    assert doc["settings"]["area"] == "dmesa" and doc["areas"], doc["n_area_pairs"]
    s = display_scale(im0.shape, dmesa["image1"].shape)
    dx = int(round(im0.shape[1] * s))
    # the last-drawn pair is on top: its colour on its box's top edge, in both images
    k = len(doc["areas"]) - 1
    area, colour = doc["areas"][k], AREA_COLOURS[k % len(AREA_COLOURS)]
    for box, off in ((area["box0"], 0), (area["box1"], dx)):
        x0, y0, x1, _ = (int(round(v * s)) for v in box)
        u, v = (x0 + x1) // 2 + off, max(0, y0)
        assert _near(picture[max(0, v - 2):v + 3, u - 1:u + 2], colour, tol=10), (box, colour)
    _check_endpoints(picture, doc, im0, s)


@pytest.mark.parametrize("extra, needle", [
    (["--matcher", "nope"], "unknown matcher"),
    (["--K0", "1,2,3"], "K0"),
    (["--K0", K], "K1"),
])
def test_match_cli_bad_input_exits_2(data_dir, tmp_path, extra, needle):
    im0, im1 = _pair(data_dir)
    rc, out, err = _run(["match", im0, im1, "--json", str(tmp_path / "x.json"), "--no-cache",
                         *extra])
    assert rc == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and needle in err
    assert not (tmp_path / "x.json").exists()


def test_match_cli_missing_file_exits_2(data_dir, tmp_path):
    rc, out, err = _run(["match", str(tmp_path / "missing.png"), _pair(data_dir)[1]])
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "no such file" in err
