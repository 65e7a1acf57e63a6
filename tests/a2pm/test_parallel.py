"""The two images of a pair prepared at once (a2pm.parallel): both jobs run together on
half the torch threads each, errors come back, the caller's threads are restored, and a
cached match prepares both images concurrently to the same segmentations, and a matcher
with per-image features extracts the two sides of its pairs at once."""

import json
import threading

import numpy as np
import pytest
import torch

from a2pm.cache import Cache
from a2pm.image_io import read_image
from a2pm.parallel import both
from a2pm.pipeline import Pipeline


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_both_runs_the_two_jobs_at_once_on_half_the_threads(two_threads):
    meet = threading.Barrier(2, timeout=20)  # broken unless both jobs are running together

    def job(tag):
        meet.wait()
        return tag, torch.get_num_threads(), threading.current_thread().name

    (t0, n0, name0), (t1, n1, name1) = both(lambda: job("a"), lambda: job("b"))
    assert (t0, t1) == ("a", "b") and n0 == n1 == 1 and name0 != name1
    assert torch.get_num_threads() == 2  # the caller's count is back


def test_both_is_sequential_when_switched_off_or_on_one_thread(two_threads, monkeypatch):
    monkeypatch.setenv("A2PM_PARALLEL_IMAGES", "0")
    order = []
    both(lambda: order.append(("a", threading.current_thread().name)),
         lambda: order.append(("b", threading.current_thread().name)))
    me = threading.current_thread().name
    assert order == [("a", me), ("b", me)]
    monkeypatch.delenv("A2PM_PARALLEL_IMAGES")
    torch.set_num_threads(1)
    assert both(torch.get_num_threads, torch.get_num_threads) == (1, 1)


def test_an_error_of_either_job_reaches_the_caller_after_both_ended(two_threads):
    ended = []

    def slow_ok():
        threading.Event().wait(0.3)
        ended.append("ok")
        return 1

    def fail():
        raise ValueError("image 1 is broken")

    with pytest.raises(ValueError, match="image 1 is broken"):
        both(slow_ok, fail)
    with pytest.raises(ValueError, match="image 1 is broken"):
        both(fail, slow_ok)
    assert ended == ["ok", "ok"] and torch.get_num_threads() == 2


def test_a_cached_match_prepares_both_images_at_once_to_the_same_areas(tmp_path, data_dir,
                                                                       two_threads):
    root = data_dir / "rgbd"
    row = json.loads((root / "pairs.jsonl").read_text().splitlines()[0])
    a, b = read_image(root / row["image0"]), read_image(root / row["image1"])
    pipe = Pipeline({"area": "dmesa", "matcher": "sift"}, cache=Cache(tmp_path / "cache"))
    first = pipe.match(a, b)
    assert first.cache_hits == {"segmentation0": False, "segmentation1": False,
                                "features0": False, "features1": False}
    again = pipe.match(a, b)
    assert again.cache_hits == {"segmentation0": True, "segmentation1": True,
                                "features0": True, "features1": True}
    assert np.array_equal(again.matches.points0, first.matches.points0)
    # what the two threads computed (1 torch thread each) is what one thread computes alone
    seg = pipe._part("segmenter", "mobilesam", None)
    for image in (a, b):
        cached, hit = pipe.segment(image)
        alone = seg.segment(image)
        assert hit and np.array_equal(cached.boxes, alone.boxes)
        assert np.allclose(cached.scores, alone.scores, atol=1e-4)


def test_a_per_image_matcher_extracts_the_two_sides_of_its_pairs_at_once(data_dir, two_threads,
                                                                        monkeypatch):
    from a2pm.point_matchers import get_matcher

    root = data_dir / "rgbd"
    row = json.loads((root / "pairs.jsonl").read_text().splitlines()[0])
    a, b = read_image(root / row["image0"]), read_image(root / row["image1"])
    pairs = [(a[:320, :400], b[:320, :400]), (a[100:, 200:], b[120:, 180:])]
    pm = get_matcher("xfeat_lighterglue", {"max_keypoints": 512})
    seen, meet = [], threading.Barrier(2, timeout=60)  # broken unless both sides run together
    extract = pm.extract

    def recorded(image):
        if not seen:
            meet.wait()
        seen.append((threading.current_thread().name, torch.get_num_threads(), image.shape))
        return extract(image)

    monkeypatch.setattr(pm, "extract", recorded)
    together = pm.match_batch(pairs)
    assert len(seen) == 4 and {n for n, _, _ in seen} == {"MainThread", "a2pm-image1"}
    assert {t for _, t, _ in seen} == {1}
    firsts = sorted(s for n, _, s in seen if n == "MainThread")
    assert firsts == sorted(p[0].shape for p in pairs)  # the caller's thread: the first images
    single = pm.match(*pairs[1])
    monkeypatch.setenv("A2PM_PARALLEL_IMAGES", "0")
    seen.append("sequential")  # the barrier is not waited on again
    alone = pm.match_batch(pairs)
    # the same matches as one side after the other on both threads; confidences within
    # float rounding (a descriptor's sums add up in another order on one thread)
    for x, y in zip(together, alone):
        assert len(x) > 20 and np.array_equal(x.points0, y.points0)
        assert np.array_equal(x.points1, y.points1)
        assert np.allclose(x.confidence, y.confidence, atol=1e-3)
    assert np.array_equal(single.points1, together[1].points1)
    # the matches lie in each image's own frame: inside the crops they were given
    for (c0, c1), m in zip(pairs, together):
        assert (m.points0 < [c0.shape[1], c0.shape[0]]).all()
        assert (m.points1 < [c1.shape[1], c1.shape[0]]).all()


def test_dmesa_area_pairs_and_the_whole_image_match_run_at_once(tmp_path, data_dir, two_threads,
                                                                monkeypatch):
    from a2pm.fusion import AreaFusion

    root = data_dir / "rgbd"
    row = json.loads((root / "pairs.jsonl").read_text().splitlines()[0])
    a, b = read_image(root / row["image0"]), read_image(root / row["image1"])
    pipe = Pipeline({"area": "dmesa", "matcher": "sift"}, cache=Cache(tmp_path / "cache"))
    pipe.match(a, b)  # both images prepared: what follows is the match from the cache
    am = pipe.area_matcher("dmesa")
    meet = threading.Barrier(2, timeout=60)  # broken unless both run together
    seen = []

    def waiting(name, fn):
        def run(*args, **kwargs):
            if meet is not None:
                meet.wait()
            seen.append((name, threading.current_thread().name, torch.get_num_threads()))
            return fn(*args, **kwargs)
        return run

    monkeypatch.setattr(am, "match_areas", waiting("areas", am.match_areas))
    monkeypatch.setattr(AreaFusion, "match_whole", waiting("whole", AreaFusion.match_whole))
    together = pipe.match(a, b)
    assert sorted(seen) == [("areas", "MainThread", 1), ("whole", "a2pm-image1", 1)]
    assert {"area_matching", "global_matching"} <= set(together.timings)
    # one after the other (switched off): the same area pairs, crops and matches
    monkeypatch.setenv("A2PM_PARALLEL_IMAGES", "0")
    meet = None
    alone = pipe.match(a, b)
    assert together.n_area_pairs == alone.n_area_pairs > 0
    assert [x.box0 for x in together.areas] == [x.box0 for x in alone.areas]
    assert np.array_equal(together.matches.points0, alone.matches.points0)
    assert np.array_equal(together.matches.points1, alone.matches.points1)
