"""``a2pm bench sfm``: a2pm's SfM and COLMAP's SIFT pipeline on a small real set, and the
refusals of bad input (nothing run)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from a2pm.bench.sfm import bench_sfm
from a2pm.cli import main as cli
from a2pm.errors import InputError

SIDE = 384  # small: the whole file well under a minute on 2 cores
CONF = {"area": "none", "matcher": "xfeat_lighterglue", "size": SIDE,
        "matcher_conf": {"max_keypoints": 512}}


def small_set(data_dir: Path, dst: Path, n: int = 5) -> Path:
    """The first ``n`` fountain-P11 views downscaled to SIDE px, K scaled with them (pixel
    centres at integers: x' = s (x + 0.5) - 0.5), R and t kept."""
    src = data_dir / "sfm" / "fountain-P11"
    (dst / "images").mkdir(parents=True)
    lines = []
    for row in [json.loads(line) for line in (src / "cameras.jsonl").read_text().splitlines()][:n]:
        image = cv2.imread(str(src / row["image"]))
        s = SIDE / max(image.shape[:2])
        small = cv2.resize(image, (round(s * image.shape[1]), round(s * image.shape[0])),
                           interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(dst / row["image"]), small)
        K = np.array(row["K"], dtype=np.float64)
        K[:2] *= s
        K[:2, 2] += 0.5 * s - 0.5
        lines.append(json.dumps({**row, "width": small.shape[1], "height": small.shape[0],
                                 "K": K.tolist()}))
    (dst / "cameras.jsonl").write_text("\n".join(lines) + "\n")
    return dst


@pytest.mark.slow
def test_both_sides_on_the_same_pairs(data_dir, tmp_path):
    data = small_set(data_dir, tmp_path / "fountain5")
    out = bench_sfm([data], conf=CONF, pair_kw={"sequential": 2}, work=tmp_path / "work")
    (row,) = out["sets"]
    assert row["n_images"] == 5 and row["n_pairs"] == 7 and row["extent"] > 0
    a2pm, colmap = row["a2pm"], row["colmap"]
    assert set(a2pm["stages"]) == {"extraction", "matching", "export", "mapping"}
    assert set(colmap["stages"]) == {"extraction", "matching", "mapping"}
    for side in (a2pm, colmap):
        assert all(v > 0 for v in side["stages"].values()), side["stages"]
        assert side["seconds"] == pytest.approx(sum(side["stages"].values()))
        assert 0 <= side["n_registered"] <= side["n_images"] == 5
        assert side["n_models"] >= (1 if side["n_registered"] else 0)
    # COLMAP matched exactly a2pm's pairs, in a database of its own
    assert colmap["same_pairs"] and colmap["n_pairs_matched"] == a2pm["n_pairs_matched"] == 7
    assert (tmp_path / "work" / "fountain5" / "colmap" / "database.db").is_file()
    assert (tmp_path / "work" / "fountain5" / "a2pm" / "database.db").is_file()
    # at least one side places >= 3 cameras within 5 % of the extent (the truth: 0.04-0.3 %)
    good = [s for s in (a2pm, colmap) if s["n_registered"] >= 3
            and s["position_error_pct"] is not None and s["position_error_pct"] < 5.0]
    assert good, (a2pm, colmap)
    assert out["sets"][0]["ratio"]["seconds"] == pytest.approx(a2pm["seconds"] / colmap["seconds"])
    assert "mean" not in out  # one set only


def test_bad_set_refused_before_any_work(data_dir, tmp_path, capsys):
    good = small_set(data_dir, tmp_path / "good", n=2)
    bare = tmp_path / "bare"
    (bare / "images").mkdir(parents=True)
    cv2.imwrite(str(bare / "images" / "a.png"), np.zeros((8, 8), np.uint8))
    work = tmp_path / "work"
    # the bad folder last: the good one is not run first
    with pytest.raises(InputError) as e:
        bench_sfm([good, bare], conf=CONF, work=work)
    assert str(bare) in e.value.message and "cameras.jsonl" in e.value.message
    assert not work.exists()
    # cameras.jsonl without the truth
    rows = [json.loads(line) for line in (good / "cameras.jsonl").read_text().splitlines()]
    del rows[1]["R"], rows[1]["t"]
    no_truth = tmp_path / "no_truth"
    (no_truth / "images").mkdir(parents=True)
    for n in ("0000.jpg", "0001.jpg"):
        (no_truth / "images" / n).symlink_to(good / "images" / n)
    (no_truth / "cameras.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(InputError, match="no ground-truth pose.*0001.jpg"):
        bench_sfm([no_truth], conf=CONF, work=work)
    assert not work.exists()
    # through the command line: exit 2 and one line naming the folder
    assert cli(["bench", "sfm", "--data", str(good), str(bare), "--work", str(work)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bare) in err and "cameras.jsonl" in err, err
    assert not work.exists()
    # a --work holding a folder this bench did not make is refused, not emptied
    (work / "good").mkdir(parents=True)
    (work / "good" / "mine.txt").write_text("keep")
    assert cli(["bench", "sfm", "--data", str(good), "--work", str(work)]) == 2
    assert "not made by a2pm bench sfm" in capsys.readouterr().err
    assert (work / "good" / "mine.txt").read_text() == "keep"
    # --exhaustive is every pair: it takes no other pair flag (those combine)
    assert cli(["bench", "sfm", "--data", str(good), "--sequential", "2", "--exhaustive",
                "--work", str(tmp_path / "w2")]) == 2
    assert "does not combine" in capsys.readouterr().err and not (tmp_path / "w2").exists()
