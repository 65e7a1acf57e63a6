"""The ``a2pm eval`` command end to end on small subsets of the real sets."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from a2pm.cli import main
from a2pm.eval import find_sets, json_safe
from a2pm.errors import DataError

TOP_KEYS = {"data", "kind", "matcher", "area", "size", "estimator", "estimator_threshold", "n_pairs",
            "seconds_per_pair", "summary", "pairs"}


def subset(data_dir: Path, name: str, ids: list[str], dest: Path) -> Path:
    """A set of a few pairs of ``name``: links to the real images, the manifest rewritten."""
    src = data_dir / name
    dest.mkdir(parents=True)
    rows = [json.loads(l) for l in (src / "pairs.jsonl").read_text().splitlines() if l.strip()]
    rows = [r for r in rows if r["id"] in ids]
    assert len(rows) == len(ids)
    for entry in src.iterdir():
        if entry.name != "pairs.jsonl":
            (dest / entry.name).symlink_to(entry)
    (dest / "pairs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return dest


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "a2pm.cli", *args], capture_output=True,
                          text=True, timeout=900, cwd=cwd)


def strict_load(path: Path):
    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_eval_pose_subset_end_to_end(data_dir, tmp_path):
    s = subset(data_dir, "kitti00", ["kitti00_0_1", "kitti00_2_3"], tmp_path / "k")
    out = tmp_path / "out.json"
    r = run_cli("eval", "--data", str(s), "--matcher", "xfeat", "--size", "640", "--json", str(out))
    assert r.returncode == 0, r.stderr
    doc = strict_load(out)
    assert set(doc) == TOP_KEYS
    assert doc["kind"] == "pose" and doc["matcher"] == "xfeat" and doc["area"] == "none"
    assert doc["size"] == 640 and doc["n_pairs"] == 2 and doc["seconds_per_pair"] > 0
    assert {"auc5", "auc10", "auc20", "n_failed"} <= set(doc["summary"])
    assert 0 <= doc["summary"]["auc5"] <= doc["summary"]["auc10"] <= doc["summary"]["auc20"] <= 100
    assert doc["summary"]["auc20"] > 50  # XFeat gets these easy KITTI pairs within a few degrees
    assert [p["id"] for p in doc["pairs"]] == ["kitti00_0_1", "kitti00_2_3"]
    assert all(p["err_pose"] < 10 for p in doc["pairs"])
    # the table and the per-pair errors are printed
    assert "AUC@5" in r.stdout and "kitti00_2_3" in r.stdout


def test_eval_markdown_and_every_kind(data_dir, tmp_path):
    root = tmp_path / "sets"
    subset(data_dir, "rgbd", ["rgbd_1_2"], root / "rgbd")
    subset(data_dir, "homography", ["lebeda_BostonLib", "graffiti_1_2"], root / "homography")
    subset(data_dir, "fundamental", ["fund_Brussels"], root / "fundamental")
    subset(data_dir, "stereo_rectified", ["middlebury_Adirondack"], root / "stereo_rectified")
    out = tmp_path / "all.json"
    r = run_cli("eval", "--data", str(root), "--matcher", "sift", "--json", str(out), "--markdown")
    assert r.returncode == 0, r.stderr
    assert "| matcher |" in r.stdout
    docs = {Path(d["data"]).name: d for d in strict_load(out)}
    assert set(docs) == {"rgbd", "homography", "fundamental", "stereo_rectified"}
    assert all(set(d) == TOP_KEYS for d in docs.values())
    assert {"auc5", "mma3", "mma5", "mma7"} <= set(docs["rgbd"]["summary"])
    rgbd = docs["rgbd"]["summary"]
    assert 0 <= rgbd["mma3"] <= rgbd["mma5"] <= rgbd["mma7"] <= 100
    h = docs["homography"]["summary"]
    assert {"median_transfer_px", "median_corner_px"} <= set(h)
    assert h["median_transfer_px"] < 5 and h["median_corner_px"] < 10
    f = docs["fundamental"]["summary"]
    assert {"median_epi_px", "share_lt1", "share_lt2"} <= set(f) and f["median_epi_px"] < 3
    rect = docs["stereo_rectified"]
    assert rect["kind"] == "rectified"
    assert {"auc5", "auc10", "auc20", "n_failed", "share_dy_lt1"} <= set(rect["summary"])
    assert rect["summary"]["share_dy_lt1"] > 80


def test_infinite_errors_are_written_as_null():
    doc = json_safe({"a": float("inf"), "b": [1.0, float("nan")], "c": {"d": -float("inf")}})
    assert doc == {"a": None, "b": [1.0, None], "c": {"d": None}}
    json.dumps(doc, allow_nan=False)


def bad_run(tmp_path, capsys, *args):
    """``a2pm eval`` on bad input, in this process (the error path is the same as from the
    shell, which the other tests here run; a process each would cost the import 10 times)."""
    out = tmp_path / "never.json"
    try:
        rc = main(["eval", *map(str, args), "--json", str(out)])
    except SystemExit as exc:  # argparse's own refusals
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert not out.exists()
    return lines[0]


def test_bad_input_one_line_exit_2_nothing_written(data_dir, tmp_path, capsys):
    good = subset(data_dir, "kitti00", ["kitti00_0_1"], tmp_path / "good")
    msg = bad_run(tmp_path, capsys, "--data", str(tmp_path / "nowhere"), "--matcher", "sift")
    assert "no such folder" in msg
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no pairs.jsonl" in bad_run(tmp_path, capsys, "--data", str(empty), "--matcher", "sift")
    msg = bad_run(tmp_path, capsys, "--data", str(good), "--matcher", "superglue")
    assert "superglue" in msg and "sift" in msg
    assert "positive" in bad_run(tmp_path, capsys, "--data", str(good), "--matcher", "sift", "--size", "0")
    assert "positive" in bad_run(tmp_path, capsys, "--data", str(good), "--matcher", "sift", "--size", "-5")
    msg = bad_run(tmp_path, capsys, "--data", str(good), "--matcher", "sift", "--area", "magic")
    assert "magic" in msg and "none" in msg

    malformed = subset(data_dir, "kitti00", ["kitti00_0_1"], tmp_path / "malformed")
    (malformed / "pairs.jsonl").write_text('{"id": "x", "kind": "pose", "image0": \n')
    assert "line 1" in bad_run(tmp_path, capsys, "--data", str(malformed), "--matcher", "sift")

    nokey = subset(data_dir, "kitti00", ["kitti00_0_1"], tmp_path / "nokey")
    row = json.loads((nokey / "pairs.jsonl").read_text())
    del row["K1"]
    (nokey / "pairs.jsonl").write_text(json.dumps(row) + "\n")
    assert "K1" in bad_run(tmp_path, capsys, "--data", str(nokey), "--matcher", "sift")

    unreadable = tmp_path / "unreadable"
    unreadable.mkdir()
    (unreadable / "a.png").write_bytes(b"this is not an image")
    row["K1"] = row["K0"]
    row["image0"] = row["image1"] = "a.png"
    (unreadable / "pairs.jsonl").write_text(json.dumps(row) + "\n")
    msg = bad_run(tmp_path, capsys, "--data", str(unreadable), "--matcher", "sift")
    assert "a.png" in msg and "decode" in msg
    # a file with an image signature but truncated data fails during the run, still in one line
    png = (data_dir / "kitti00" / "image_0" / "000000.png").read_bytes()
    (unreadable / "a.png").write_bytes(png[:200])
    msg = bad_run(tmp_path, capsys, "--data", str(unreadable), "--matcher", "sift")
    assert "a.png" in msg and "decode" in msg


def test_bad_segmenter_settings_are_refused_by_field_before_any_work(data_dir, tmp_path,
                                                                      capsys):
    good = subset(data_dir, "rgbd", ["rgbd_1_2"], tmp_path / "good")
    args = ("--data", str(good), "--matcher", "xfeat", "--area", "dmesa", "--no-cache")
    msg = bad_run(tmp_path, capsys, *args, "--segmenter-preset", "turbo")
    assert "preset" in msg and "turbo" in msg and "fast, balanced, quality" in msg
    msg = bad_run(tmp_path, capsys, *args, "--segmenter-conf", "{points_per_side: 8}")
    assert "--segmenter-conf" in msg and "JSON" in msg
    assert "JSON object" in bad_run(tmp_path, capsys, *args, "--segmenter-conf", "[8]")
    msg = bad_run(tmp_path, capsys, *args, "--segmenter-conf", '{"points_per_sid": 8}')
    assert "points_per_sid" in msg and "points_per_side" in msg
    msg = bad_run(tmp_path, capsys, *args, "--segmenter-conf", '{"points_per_side": 0}')
    assert "points_per_side" in msg


def test_find_sets_names_the_missing_image(data_dir, tmp_path):
    s = subset(data_dir, "kitti00", ["kitti00_0_1"], tmp_path / "s")
    row = json.loads((s / "pairs.jsonl").read_text())
    row["image1"] = "image_0/999999.png"
    (s / "pairs.jsonl").write_text(json.dumps(row) + "\n")
    with pytest.raises(DataError, match="999999.png") as exc:
        find_sets(s)
    assert exc.value.field == "image1"


def test_every_shared_set_loads(data_dir):
    sets = {s.name: s for s in find_sets(data_dir)}
    assert {"kitti00", "rgbd", "stereo_rectified", "homography", "fundamental"} <= set(sets)
    assert sets["rgbd"].has_depth and not sets["kitti00"].has_depth
    assert len(sets["stereo_rectified"].pairs) == 42


def test_results_page_with_saved_runs_and_the_comparison(data_dir, tmp_path, capsys):
    """`a2pm results --runs-dir`: each run saved as it finishes, reused on the next
    invocation; --saved-only renders what is saved and names what is not."""
    sub = subset(data_dir, "kitti00", ["kitti00_0_1", "kitti00_1_2"], tmp_path / "kitti00")
    runs, page = tmp_path / "runs", tmp_path / "page.md"
    args = ["results", "--data", str(sub), "--matchers", "sift", "--area", "none", "dmesa", "mesa",
            "--size", "320", "--runs-dir", str(runs), "--cache-dir", str(tmp_path / "cache"),
            "--no-progress", "--out", str(page)]
    done = run_cli(*args)
    assert done.returncode == 0, done.stderr
    saved = sorted(p.name for p in runs.iterdir())
    assert saved == ["kitti00__sift__dmesa__320.json", "kitti00__sift__mesa__320.json",
                     "kitti00__sift__none__320.json"]
    text = page.read_text()
    assert "## Area-to-point matching against plain matching" in text
    assert "| kitti00 | sift | 320 | dmesa | AUC@10 |" in text
    assert "| kitti00 | sift | 320 | mesa | AUC@10 |" in text and "`mesa`: " in text
    assert "change % | time x plain | fusion |" in text and "| screened |" in text
    assert "| raw precision | area precision |" in text      # before and after the support screen
    assert "## Which combination is best" in text and "| mean (kitti00) | sets run |" in text
    doc = json.loads((runs / "kitti00__sift__dmesa__320.json").read_text())
    assert 0 <= doc["summary"]["raw_precision"] <= 1 and all(
        len(p["raw_right"]) >= len(p["right"]) for p in doc["pairs"])
    stamp = (runs / saved[0]).stat().st_mtime_ns
    # in this process: rendering saved runs only (the first run went through the shell)
    assert main([*args[:4], "sift", "xfeat", *args[5:], "--saved-only"]) == 0, capsys.readouterr()
    assert (runs / saved[0]).stat().st_mtime_ns == stamp          # reused, not redone
    assert ("Not run (no saved result): kitti00 none+xfeat@320, kitti00 dmesa+xfeat@320, "
            "kitti00 mesa+xfeat@320") in page.read_text()
    assert main(["results", "--data", str(sub), "--saved-only", "--out", str(page)]) == 2
    assert "--saved-only needs --runs-dir" in capsys.readouterr().err


def test_bench_match_mesa_reports_mesa_against_dmesa_pruning_cold_pair_and_budget(data_dir,
                                                                                tmp_path):
    from a2pm.bench.match import bench_match
    sub = subset(data_dir, "rgbd", ["rgbd_4_5"], tmp_path / "rgbd")
    out = bench_match(str(sub), matcher="xfeat_lighterglue", area="mesa", size=320, cold=True)
    # a never-seen pair pays both segmentations (cached in the warm runs)
    assert out["cold_seconds_per_pair"] > out["a2pm_seconds_per_pair"]
    assert out["cold_stages"]["segmentation"] > 10 * out["stages"]["segmentation"]
    assert out["cold_ratio"] == pytest.approx(out["cold_seconds_per_pair"]
                                              / out["cold_plain_seconds_per_pair"])
    for key in ("mesa_area_seconds_per_pair", "dmesa_area_seconds_per_pair", "mesa_over_dmesa",
                "similarity_evaluations", "similarity_evaluations_unpruned", "ratio"):
        assert out[key] > 0, key
    assert out["mesa_over_dmesa"] == pytest.approx(out["mesa_area_seconds_per_pair"]
                                                   / out["dmesa_area_seconds_per_pair"])
    assert out["similarity_evaluations"] < out["similarity_evaluations_unpruned"]
    assert out["similarity_pruned"] > 0 and out["mesa_areas_per_pair"] >= 1
    assert json.loads(json.dumps(out))["n_pairs"] == 1
    # LighterGlue's crops get 1024 of its 4096 keypoints; the whole budget is timed beside it
    assert out["crop_keypoints"] == 1024 and out["whole_budget_seconds_per_pair"] > 0
    assert out["whole_budget_ratio"] == pytest.approx(out["whole_budget_seconds_per_pair"]
                                                      / out["plain_seconds_per_pair"])


def test_bench_match_times_both_crop_routes_seen_again_and_never_seen(data_dir, tmp_path):
    from a2pm.bench.match import bench_match
    sub = subset(data_dir, "rgbd", ["rgbd_4_5"], tmp_path / "rgbd")
    out = bench_match(str(sub), matcher="xfeat", area="dmesa", size=320, cold=True,
                      crop_features="both")
    assert set(out["routes"]) == {"extract", "shared"} and out["crop_features"] == "extract"
    for mode, r in out["routes"].items():  # (no timing order asserted: a shared machine)
        assert r["repeat_seconds_per_pair"] > 0 and r["cold_seconds_per_pair"] > 0
        # never seen: both images segmented in the call; seen: the segmentations cached
        assert r["cold_stages"]["segmentation"] > 10 * r["stages"].get("segmentation", 0.0)
        assert r["ratio"] == pytest.approx(r["seconds_per_pair"] / out["plain_seconds_per_pair"])
    assert out["decode_seconds_per_pair"] > 0
    assert "point_matching" in out["plain_stages"] and "point_matching" in out["cold_plain_stages"]
    # memory: the cache holds every image's products (segmentation, maps, features, levels)
    assert 10_000 < out["cache_bytes_per_image"] < 200 * 2 ** 20
    assert out["max_rss_bytes"] > 2 ** 28


@pytest.mark.parametrize("bad", ["0", "1.5", "half", "-3"])
def test_bench_match_refuses_crop_keypoints_that_are_not_a_count(bad, capsys):
    from a2pm.cli import main
    with pytest.raises(SystemExit) as e:
        main(["bench", "match", "--data", "nowhere", "--crop-keypoints", bad])
    assert e.value.code == 2 and "--crop-keypoints" in capsys.readouterr().err


def test_bench_match_without_crop_keypoints_takes_the_fusion_default(tmp_path, capsys):
    from a2pm.cli import main
    code = main(["bench", "match", "--data", str(tmp_path / "missing")])  # fails on --data only
    err = capsys.readouterr().err
    assert code != 0 and "--crop-keypoints" not in err and "missing" in err


def test_eval_with_the_poselib_estimator_end_to_end(data_dir, tmp_path):
    s = subset(data_dir, "kitti00", ["kitti00_0_1", "kitti00_2_3"], tmp_path / "k")
    out = tmp_path / "out.json"
    r = run_cli("eval", "--data", str(s), "--matcher", "xfeat", "--estimator", "poselib",
                "--estimator-threshold", "1.5", "--json", str(out))
    assert r.returncode == 0, r.stderr
    doc = strict_load(out)
    assert set(doc) == TOP_KEYS
    assert doc["estimator"] == "poselib" and doc["estimator_threshold"] == 1.5
    assert all(p["err_pose"] < 10 and p["n_inliers"] > 20 for p in doc["pairs"])
    for bad in (["--estimator", "ransac"], ["--estimator-threshold", "0"],
                ["--estimator-threshold", "abc"]):
        r = run_cli("eval", "--data", str(s), "--matcher", "xfeat", *bad)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_area_conf_is_a_json_object_of_the_area_matchers_settings(data_dir, tmp_path, capsys):
    good = subset(data_dir, "rgbd", ["rgbd_1_2"], tmp_path / "good")
    base = ("--data", good, "--matcher", "xfeat", "--area", "dmesa")
    assert "JSON" in bad_run(tmp_path, capsys, *base, "--area-conf", "{patch_features: aliked}")
    assert "JSON object" in bad_run(tmp_path, capsys, *base, "--area-conf", '["aliked"]')
    msg = bad_run(tmp_path, capsys, *base, "--area-conf", '{"patch_features": "sift"}')
    assert "patch_features" in msg and "aliked" in msg
    assert "patch_featurez" in bad_run(tmp_path, capsys, *base, "--area-conf",
                                       '{"patch_featurez": "aliked"}')


def test_the_auto_table_gives_the_area_routes_gain_on_its_own_pairs():
    from a2pm.eval.results_page import _routed_gain
    auto = {"pairs": [{"id": "a", "err_pose": 1.0, "area_used": "dmesa"},
                      {"id": "b", "err_pose": 3.0, "area_used": "none"},
                      {"id": "c", "err_pose": 2.0, "area_used": "dmesa"}]}
    none = {"pairs": [{"id": "a", "err_pose": 5.0}, {"id": "b", "err_pose": 3.0},
                      {"id": "c", "err_pose": 20.0}]}
    from a2pm.geometry import pose_auc
    routed, plain, gain = _routed_gain(auto, none)
    # only a and c count (b was kept plain): auto's errors 1 and 2 degrees, plain's 5 and 20
    assert routed == pytest.approx(100 * pose_auc([1.0, 2.0], (10,))[0]) == pytest.approx(90.0)
    assert plain == pytest.approx(100 * pose_auc([5.0, 20.0], (10,))[0])
    assert plain == pytest.approx(37.5) and gain == pytest.approx(52.5)
    # no pair sent to the areas, or no plain run of them: nothing to say
    kept = {"pairs": [{"id": "b", "err_pose": 3.0, "area_used": "none"}]}
    assert _routed_gain(kept, none) == (None, None, None)
    assert _routed_gain(auto, None) == (None, None, None)
