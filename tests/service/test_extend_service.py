"""Maps that grow through the service (issue 38): ``POST /v1/maps/{id}/images`` on a real
embedded server with 2 workers and a real map of fountain-P11 (SIFT at 512 px, images 0000,
0002, 0004, 0006), extended with 0001 and 0003 and queried with 0005 against the truth; the
refusals, the version limit, two extensions at once, a worker killed mid-extension and a
full disk, each leaving the map as it was and the service serving."""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.localize import build, pack, verify
from a2pm.pipeline import Pipeline
from a2pm_client import AsyncClient, Client, Conflict
from service_helpers import CHEAP, http_fixture, png, start_engine, texture

CONF = {"sfm": {"matcher": "sift", "size": 512}}  # the cheapest map that localizes


@pytest.fixture(scope="module")
def archive(fountain, tmp_path_factory) -> Path:
    images = tmp_path_factory.mktemp("fountain-even")
    for i in (0, 2, 4, 6):
        (images / f"{i:04d}.jpg").symlink_to(fountain / "images" / f"{i:04d}.jpg")
    out = tmp_path_factory.mktemp("extend_src") / "fountain"
    build(images, out, cameras=fountain / "cameras.jsonl", conf=CONF,
          pipeline=Pipeline(device="cpu", cache=Cache(tmp_path_factory.mktemp("cache"))),
          progress=False)
    return pack(out, out.parent / "fountain.tar.gz")


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("served_extend") / "maps"


@pytest.fixture(scope="module")
def server(request, tmp_path_factory, maps_dir):
    env = {**CHEAP, "A2PM_MAPS_DIR": str(maps_dir), "A2PM_DEADLINE_S": "300",
           "A2PM_MAP_VERSIONS": "2", "A2PM_MAP_EXTEND_MAX_IMAGES": "4"}
    s = start_engine("embedded", request, tmp_path_factory, workers=2, env=env)
    yield s
    s.stop()


http = http_fixture(timeout=300)


def _upload(http, archive: Path, map_id: str) -> dict:
    with open(archive, "rb") as f:
        r = http.post("/v1/maps", files={"archive": (archive.name, f, "application/gzip")},
                      data={"id": map_id})
    assert r.status_code == 200, r.text
    return r.json()


def _extend(http, map_id: str, files: list[tuple[str, bytes]], **options):
    data = {"options": json.dumps(options)} if options else {}
    return http.post(f"/v1/maps/{map_id}/images", data=data,
                     files=[("images", (name, blob, "image/jpeg")) for name, blob in files])


def _image(fountain, name: str) -> tuple[str, bytes]:
    return name, (fountain / "images" / name).read_bytes()


def _K(truth, *names) -> dict:
    return {n: truth[n].K.tolist() for n in names}


def _wait_busy(http, timeout: float = 60) -> int:
    """The pid of a worker that is running a job."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for w in http.get("/v1/info").json()["workers"]:
            if w["busy"]:
                return w["pid"]
        time.sleep(0.05)
    raise AssertionError("no worker became busy")


def test_extension_is_a_new_version_that_localizes(http, archive, fountain, truth, maps_dir):
    """Two new images are registered (observations, new points, refined), the map's next
    version is served (history: source extend, images added), and a held-back query is
    localized on it where the grown part helps; the version on disk checks exactly."""
    v1 = _upload(http, archive, "grow")
    r = _extend(http, "grow", [_image(fountain, "0001.jpg"), _image(fountain, "0003.jpg")],
                K=_K(truth, "0001.jpg", "0003.jpg"))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["extended"] is True and body["version"] == 2 and body["refused"] == []
    assert [a["name"] for a in body["added"]] == ["0001.jpg", "0003.jpg"]
    for a in body["added"]:
        assert a["inliers"] >= 50 and a["observations"] > 0 and a["points_added"] > 0
        assert a["reprojection_error_px"]["after"] < 4.0
    assert body["points_added"] == sum(a["points_added"] for a in body["added"])
    assert body["images"] == 6 and body["checksum"] != v1["checksum"]
    got = http.get("/v1/maps/grow").json()
    assert got["version"] == 2 and [h["version"] for h in got["history"]] == [1, 2]
    assert got["history"][-1]["source"] == "extend"
    assert got["history"][-1]["images_added"] == ["0001.jpg", "0003.jpg"]
    verify(maps_dir / "grow", checksums=True, exact=True)
    q = http.post("/v1/localize", data={"map": "grow", "options": json.dumps(
        {"K": truth["0005.jpg"].K.tolist()})}, files={"image": _image(fountain, "0005.jpg")})
    assert q.status_code == 200 and q.json()["localized"], q.text
    assert q.json()["checksum"] == body["checksum"]
    assert {d["name"] for d in q.json()["db_images"]} & {"0001.jpg", "0003.jpg"}
    assert not [p.name for p in maps_dir.iterdir() if p.name.startswith(".tmp-")]


def test_refused_images_and_bad_requests_change_nothing(http, archive, fountain, data_dir):
    """A copy of a map image (named), a taken name and an image of another scene are refused
    with their reasons and nothing is written; a non-image is 415 before any work; an
    unknown map 404, a K for no file 422, too many images 400."""
    v1 = _upload(http, archive, "refusals")
    temple = data_dir / "sfm" / "temple-ring" / "images" / "templeSR0001.png"
    r = _extend(http, "refusals", [("copy.jpg", _image(fountain, "0002.jpg")[1]),
                                   ("0004.jpg", _image(fountain, "0005.jpg")[1]),
                                   ("temple.png", temple.read_bytes())])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["extended"] is False and body["added"] == [] and body["version"] == 1
    reasons = {x["name"]: x for x in body["refused"]}
    assert reasons["copy.jpg"]["reason"] == "duplicate"
    assert "0002.jpg" in reasons["copy.jpg"]["message"]
    assert reasons["0004.jpg"]["reason"] == "name_taken"
    assert reasons["temple.png"]["reason"] == "not_localized"
    assert "not localized" in reasons["temple.png"]["message"]
    after = http.get("/v1/maps/refusals").json()
    assert after["checksum"] == v1["checksum"] and len(after["history"]) == 1
    bad = _extend(http, "refusals", [_image(fountain, "0001.jpg"), ("junk.jpg", b"not an image")])
    assert bad.status_code == 415, bad.text
    assert bad.json()["error"]["field"] == "images[1]"
    assert _extend(http, "nowhere", [_image(fountain, "0001.jpg")]).status_code == 404
    wrong_k = _extend(http, "refusals", [_image(fountain, "0001.jpg")],
                      K={"other.jpg": np.eye(3).tolist()})
    assert wrong_k.status_code == 422 and wrong_k.json()["error"]["field"] == "options.K"
    unsafe = _extend(http, "refusals", [("../up.jpg", _image(fountain, "0001.jpg")[1])])
    assert unsafe.status_code == 400 and unsafe.json()["error"]["field"] == "images[0]"
    many = _extend(http, "refusals", [(f"{i}.png", png(texture(seed=i))) for i in range(5)])
    assert many.status_code == 400 and many.json()["error"]["field"] == "images"
    assert http.get("/v1/maps/refusals").json()["checksum"] == v1["checksum"]
    assert http.request("DELETE", "/v1/maps/refusals").status_code == 200
    gone = _extend(http, "refusals", [_image(fountain, "0001.jpg")])
    assert gone.status_code == 404 and gone.json()["error"]["field"] == "map"


def test_two_extensions_at_once_the_second_gets_409(http, archive, fountain, truth):
    """The second extension of a map while the first runs is refused at once (409, reason
    extending), never a lost update; the first lands."""
    _upload(http, archive, "twice")
    with ThreadPoolExecutor(1) as pool:
        first = pool.submit(_extend, http, "twice", [_image(fountain, "0001.jpg")],
                            K=_K(truth, "0001.jpg"))
        _wait_busy(http)
        second = _extend(http, "twice", [_image(fountain, "0003.jpg")], K=_K(truth, "0003.jpg"))
        assert second.status_code == 409, second.text
        assert second.json()["error"]["reason"] == "extending"
        assert first.result().status_code == 200
    got = http.get("/v1/maps/twice").json()
    assert got["version"] == 2 and got["history"][-1]["images_added"] == ["0001.jpg"]


def test_a_worker_killed_mid_extension_leaves_the_map_served(http, archive, fountain, truth,
                                                             maps_dir):
    """SIGKILL of the worker running an extension: 502, the map stays at its version (no
    half-written version visible), queries go on, and the next extension lands."""
    v1 = _upload(http, archive, "killed")
    with ThreadPoolExecutor(1) as pool:
        job = pool.submit(_extend, http, "killed", [_image(fountain, "0001.jpg"),
                                                    _image(fountain, "0003.jpg")],
                          K=_K(truth, "0001.jpg", "0003.jpg"))
        os.kill(_wait_busy(http), signal.SIGKILL)
        r = job.result()
    assert r.status_code == 502, r.text
    got = http.get("/v1/maps/killed").json()
    assert got["checksum"] == v1["checksum"] and got["version"] == 1
    verify(maps_dir / "killed", checksums=True, exact=True)
    q = http.post("/v1/localize", data={"map": "killed", "options": json.dumps(
        {"K": truth["0001.jpg"].K.tolist()})}, files={"image": _image(fountain, "0001.jpg")})
    assert q.status_code == 200 and q.json()["localized"], q.text
    again = _extend(http, "killed", [_image(fountain, "0001.jpg")], K=_K(truth, "0001.jpg"))
    assert again.status_code == 200 and again.json()["version"] == 2, again.text


def test_version_limit_and_rollback_of_an_extension(server, http, archive, fountain, truth):
    """map_versions is 2 here: a third version drops the first; rollback goes back to the
    extension before (the SDK, sync and async)."""
    import asyncio
    _upload(http, archive, "limit")
    with Client(server.url, timeout=300) as c:
        one = c.extend_map("limit", [fountain / "images" / "0001.jpg"], K=truth["0001.jpg"].K)
        assert one.extended and one.map.version == 2 and one.added_names == ["0001.jpg"]

    async def second():
        async with AsyncClient(server.url, timeout=300) as c:
            return await c.extend_map("limit", {"0003.jpg": fountain / "images" / "0003.jpg"},
                                      K={"0003.jpg": truth["0003.jpg"].K})
    two = asyncio.run(second())
    assert two.map.version == 3 and two.map.images == 6
    history = http.get("/v1/maps/limit").json()["history"]
    assert [h["version"] for h in history] == [2, 3]
    back = http.post("/v1/maps/limit/rollback").json()
    assert back["version"] == 2 and back["images"] == 5
    with Client(server.url, timeout=300) as c:
        dup = c.extend_map("limit", [fountain / "images" / "0001.jpg"])
        assert not dup.extended and dup.refused[0]["reason"] == "duplicate"


def test_sdk_extension_conflict_is_an_exception(server, http, archive, fountain, truth):
    _upload(http, archive, "sdk409")
    hold = threading.Event()

    def slow():
        r = _extend(http, "sdk409", [_image(fountain, "0001.jpg"), _image(fountain, "0003.jpg")])
        hold.set()
        return r
    with ThreadPoolExecutor(1) as pool:
        first = pool.submit(slow)
        _wait_busy(http)
        with Client(server.url, timeout=300, retries=0) as c, pytest.raises(Conflict):
            c.extend_map("sdk409", [fountain / "images" / "0005.jpg"])
        assert first.result().status_code == 200


def test_a_full_disk_answers_507_and_keeps_the_map(request, tmp_path_factory, archive,
                                                   fountain):
    """With less free disk than map_min_free_bytes the extension is refused (507, reason
    no_space) before any work, and the map (put in the maps dir by hand) is still served."""
    from a2pm.localize import unpack
    maps = tmp_path_factory.mktemp("full") / "maps"
    unpack(archive, maps / "full")
    free = shutil.disk_usage(maps).free
    env = {**CHEAP, "A2PM_MAPS_DIR": str(maps), "A2PM_MAP_MIN_FREE_BYTES": str(free * 2)}
    s = start_engine("embedded", request, tmp_path_factory, workers=1, env=env)
    try:
        with httpx.Client(base_url=s.url, timeout=300) as c:
            before = c.get("/v1/maps/full").json()
            r = _extend(c, "full", [_image(fountain, "0001.jpg")])
            assert r.status_code == 507, r.text
            assert r.json()["error"]["reason"] == "no_space"
            after = c.get("/v1/maps/full").json()
            assert after["checksum"] == before["checksum"] and after["version"] == 1
            assert not [p for p in maps.iterdir() if p.name.startswith(".tmp-")]
    finally:
        s.stop()
