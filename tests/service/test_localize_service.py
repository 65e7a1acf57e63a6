"""Localization through the service (issue 26 parts 5 and 6): one small real map of
fountain-P11 (the even images of 0000-0006, SIFT at 512 px: seconds to build) uploaded to
one real embedded server shared by every test here (the HTTP routes and the SDK, sync and
async), the odd images localized against the ground truth, every bad archive refused with
nothing half-registered, and the Ray engine serving the same maps dir."""

from __future__ import annotations

import asyncio
import gzip
import io
import json
import shutil
import tarfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from a2pm.cache import Cache
from a2pm.geometry import rotation_error_deg
from a2pm.localize import Map, build, pack
from a2pm.pipeline import Pipeline
from a2pm.sfm.reconstruction import umeyama
from a2pm_client import (AsyncClient, Client, InvalidArchive, InvalidOption, LocalizeResult,
                         MapInfo, NotFound, pack_map)
from service_helpers import CHEAP, http_fixture, png, start_engine

QUERIES = ("0001.jpg", "0003.jpg", "0005.jpg")
CONF = {"sfm": {"matcher": "sift", "size": 512}}  # choice: the cheapest map that localizes
MAX_MAP_BYTES = 6_000_000  # the map packs to ~2.2 MB; a 7 MB upload is over the limit
# SIFT at 512 px, 4 database images: ~100 3D points; the truth is fountain's, 14.8 m across
POSITION_BOUND_M, ROTATION_BOUND_DEG = 0.1, 1.0


@pytest.fixture(scope="session")
def built(fountain, tmp_path_factory) -> Path:
    images = tmp_path_factory.mktemp("fountain7")
    for i in range(7):
        (images / f"{i:04d}.jpg").symlink_to(fountain / "images" / f"{i:04d}.jpg")
    out = tmp_path_factory.mktemp("maps_src") / "fountain"
    build(images, out, cameras=fountain / "cameras.jsonl", conf=CONF, subset="even",
          pipeline=Pipeline(device="cpu", cache=Cache(tmp_path_factory.mktemp("cache"))),
          progress=False)
    return out


@pytest.fixture(scope="session")
def archive(built, tmp_path_factory) -> Path:
    return pack(built, tmp_path_factory.mktemp("archives") / "fountain.tar.gz")


@pytest.fixture(scope="session")
def variant(built, tmp_path_factory) -> Path:
    """Another version of the same map (its map.json differs, so its checksum does)."""
    out = tmp_path_factory.mktemp("variant") / "fountain"
    shutil.copytree(built, out)
    manifest = json.loads((out / "map.json").read_text())
    manifest["note"] = "version 2"
    (out / "map.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return pack(out, out.parent / "variant.tar.gz")


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("served") / "maps"


def _env(maps_dir) -> dict:
    return {**CHEAP, "A2PM_MAPS_DIR": str(maps_dir), "A2PM_MAX_MAP_BYTES": str(MAX_MAP_BYTES),
            "A2PM_DEADLINE_S": "300", "A2PM_QUEUE_SIZE": "4"}


@pytest.fixture(scope="module")
def server(request, tmp_path_factory, maps_dir):
    s = start_engine("embedded", request, tmp_path_factory, workers=1, env=_env(maps_dir))
    yield s
    s.stop()


http = http_fixture(timeout=300)


@pytest.fixture(scope="module")
def uploaded(http, archive) -> dict:
    r = _upload(http, archive, "fountain")
    assert r.status_code == 200, r.text
    return r.json()


def _upload(http, path: Path, map_id: str | None = None, **data):
    with open(path, "rb") as f:
        return http.post("/v1/maps", files={"archive": (path.name, f, "application/gzip")},
                         data={**({"id": map_id} if map_id else {}), **data})


def _localize(http, fountain, name, map_id="fountain", image=None, **options):
    data = {"map": map_id, "options": json.dumps(options)} if options else {"map": map_id}
    files = {"image": (name, image if image is not None else
                       (fountain / "images" / name).read_bytes())}
    return http.post("/v1/localize", files=files, data=data)


def pose_errors(built, R, t, cam, truth) -> tuple[float, float]:
    """Position (m) and rotation (deg) errors after aligning the map's cameras to the truth."""
    rec = Map.load(built).models[0]
    ims = [im for im in rec.images.values() if im.has_pose]
    s, Ra, ta = umeyama(np.array([im.projection_center() for im in ims]),
                        np.array([truth[im.name].center for im in ims]))
    R, t = np.asarray(R), np.asarray(t)
    c = s * Ra @ (-R.T @ t) + ta
    return float(np.linalg.norm(c - cam.center)), float(rotation_error_deg(R @ Ra.T, cam.R))


def leftovers(maps_dir: Path) -> list[str]:
    return sorted(p.name for p in maps_dir.iterdir() if p.name.startswith(".tmp-"))


# ----------------------------------------------------------------------------- maps

def test_upload_list_get(http, uploaded):
    assert uploaded["id"] == "fountain" and uploaded["images"] == 4
    assert uploaded["replaced"] is False and len(uploaded["checksum"]) == 64
    assert uploaded["matcher"] == "sift" and uploaded["size"] == 512
    assert uploaded["reconstructions"][0]["n_images"] == 4 and "path" not in uploaded
    listed = http.get("/v1/maps").json()["maps"]
    assert [m["id"] for m in listed] == ["fountain"]
    assert set(listed[0]) >= {"id", "images", "reconstructions", "matcher", "settings"}
    one = http.get("/v1/maps/fountain").json()
    assert one["checksum"] == uploaded["checksum"]
    limits = http.get("/v1/info").json()["limits"]
    assert limits["max_map_bytes"] == MAX_MAP_BYTES


def test_localize_held_back_images(http, uploaded, fountain, truth, built):
    pids, pos, rot = set(), [], []
    for name in QUERIES:
        r = _localize(http, fountain, name, K=truth[name].K.tolist())
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["localized"] is True and body["reason"] is None, body["reason"]
        assert body["inliers"] >= 40 and body["intrinsics_source"] == "request"
        assert body["map"] == "fountain" and body["checksum"] == uploaded["checksum"]
        assert {"decode", "queue", "load", "features", "retrieval", "matching", "pose",
                "total"} <= set(body["timings"])
        p, a = pose_errors(built, body["cam_from_world"]["R"], body["cam_from_world"]["t"],
                           truth[name], truth)
        pos.append(p)
        rot.append(a)
        pids.add(body["worker_pid"])
    assert np.median(pos) <= POSITION_BOUND_M, pos
    assert np.median(rot) <= ROTATION_BOUND_DEG, rot
    # the map is loaded once by the worker and shared by the requests after
    assert len(pids) == 1 and body["timings"]["load"] < 0.05, body["timings"]
    metrics = http.get("/metrics").text
    assert 'a2pm_localizations_total{result="localized"} 3.0' in metrics
    assert 'a2pm_localize_stage_seconds_count{stage="matching"}' in metrics
    assert "a2pm_maps 1.0" in metrics


def test_localize_by_image_id(http, uploaded, fountain, truth):
    ref = http.post("/v1/images", files={"image": ("q.jpg", (fountain / "images" /
                                                             "0003.jpg").read_bytes())})
    assert ref.status_code == 200, ref.text
    r = http.post("/v1/localize", data={"map": "fountain", "image_id": ref.json()["id"],
                                        "options": json.dumps({"K": truth["0003.jpg"].K.tolist(),
                                                               "k": 3, "rotations": [0, 180]})})
    assert r.status_code == 200 and r.json()["localized"], r.text
    assert r.json()["settings"]["k"] == 3 and len(r.json()["retrieved"]) == 3
    assert r.json()["settings"]["rotations"] == [0, 180]  # default: the map's own, [0]


def test_unrelated_query_answers_not_localized(http, uploaded, data_dir, fountain):
    temple = sorted((data_dir / "sfm" / "temple-ring" / "images").iterdir())[0]
    for name, image in ((temple.name, temple.read_bytes()),
                        ("flat.png", png(np.full((240, 320), 128, np.uint8))),
                        ("tiny.png", png(np.zeros((4, 4), np.uint8)))):
        r = _localize(http, fountain, name, image=image)
        assert r.status_code == 200, (name, r.text)
        body = r.json()
        assert body["localized"] is False and body["cam_from_world"] is None
        assert body["reason"] and body["intrinsics_source"] == "inferred"
    assert 'a2pm_localizations_total{result="not_localized"}' in http.get("/metrics").text


def test_bad_localize_input(http, uploaded, fountain):
    r = _localize(http, fountain, "0001.jpg", map_id="nowhere")
    assert r.status_code == 404 and r.json()["error"] == {
        "code": "not_found", "field": "map", "message": r.json()["error"]["message"]}
    assert _localize(http, fountain, "0001.jpg", map_id="../etc").status_code == 404
    for options, field in (({"k": 0}, "options.k"), ({"nope": 1}, "options.nope"),
                           ({"K": [[1, 0], [0, 1]]}, "options.K"),
                           ({"matcher": "superglue"}, "options.matcher"),
                           ({"size": 99999}, "options.size"),
                           ({"rotations": [0, 45]}, "options.rotations"),
                           ({"rotations": [180]}, "options.rotations")):
        r = _localize(http, fountain, "0001.jpg", **options)
        assert r.status_code == 422 and r.json()["error"]["field"] == field, (options, r.text)
    r = http.post("/v1/localize", data={"map": "fountain"})
    assert r.status_code == 400 and r.json()["error"]["field"] == "image"
    r = http.post("/v1/localize", files={"image": ("q.jpg", b"x")})
    assert r.status_code == 422 and r.json()["error"]["field"] == "map"
    r = http.post("/v1/localize", data={"map": "fountain", "image_id": "0" * 64})
    assert r.status_code == 404 and r.json()["error"]["field"] == "image_id"


# ----------------------------------------------------------------------------- bad archives

def _members(built: Path, top: str = "fountain", change: str | None = None):
    out = []
    for p in sorted(built.rglob("*")):
        if p.is_file():
            rel = p.relative_to(built).as_posix()
            data = p.read_bytes()
            if rel == change:
                data = data[:-1] + bytes([data[-1] ^ 1])
            out.append((f"{top}/{rel}", data))
    return out


def _tar(path: Path, members) -> Path:
    with tarfile.open(path, "w:gz") as tar:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tar.addfile(ti, io.BytesIO(data))
    return path


def test_bad_archives_refused_old_map_kept(http, uploaded, built, archive, maps_dir,
                                           tmp_path):
    good = archive.read_bytes()
    corrupt = bytearray(good)
    corrupt[len(corrupt) // 2: len(corrupt) // 2 + 64] = bytes(64)
    cases = {
        "corrupt": (tmp_path / "c.tar.gz", bytes(corrupt), ("corrupt", "truncated", "checksum")),
        "truncated": (tmp_path / "t.tar.gz", good[: len(good) * 2 // 3], ("truncated",)),
        "not_gzip": (tmp_path / "n.tar.gz", b"hello, not an archive", ("corrupt",)),
    }
    for path, data, _ in cases.values():
        path.write_bytes(data)
    cases["checksum"] = (_tar(tmp_path / "k.tar.gz", _members(built, change="keypoints.h5")),
                         None, ("checksum",))
    cases["escape"] = (_tar(tmp_path / "e.tar.gz", _members(built) +
                            [("fountain/../../evil.txt", b"x")]), None, ("unsafe_path",))
    for case, (path, _, reasons) in cases.items():
        r = _upload(http, path, "fountain")  # a failed replace of the map
        err = r.json()["error"]
        assert r.status_code == 400 and err["code"] == "invalid_archive", (case, r.text)
        assert err["reason"] in reasons and err["field"] == "archive", (case, err)
    # oversized: refused from the declared length, before any of it is read
    big = tmp_path / "big.tar.gz"
    big.write_bytes(good + bytes(MAX_MAP_BYTES))
    r = _upload(http, big, "fountain")
    assert r.status_code == 413 and r.json()["error"]["code"] == "payload_too_large"
    assert "max_map_bytes" in r.json()["error"]["message"]
    # an archive without an id and without a folder of a valid id
    r = _upload(http, cases["not_gzip"][0])
    assert r.status_code == 400 and r.json()["error"]["reason"] == "corrupt"
    # nothing half-registered, the old map kept as it was
    assert [m["id"] for m in http.get("/v1/maps").json()["maps"]] == ["fountain"]
    assert http.get("/v1/maps/fountain").json()["checksum"] == uploaded["checksum"]
    assert leftovers(maps_dir) == [] and not (maps_dir.parent / "evil.txt").exists()
    # bad ids
    r = _upload(http, archive, "../x")
    assert r.status_code == 422 and r.json()["error"]["field"] == "id"
    r = _upload(http, archive, "fountain", replace="false")
    assert r.status_code == 409 and r.json()["error"]["reason"] == "exists"
    assert http.request("DELETE", "/v1/maps/..").status_code == 404
    assert http.request("DELETE", "/v1/maps/nowhere").status_code == 404


def test_replace_and_delete(http, uploaded, archive, variant, fountain, truth):
    first = _upload(http, archive, "second").json()
    assert first["replaced"] is False and first["checksum"] == uploaded["checksum"]
    K = truth["0001.jpg"].K.tolist()
    assert _localize(http, fountain, "0001.jpg", map_id="second", K=K).json()["localized"]
    r = _upload(http, variant, "second")
    assert r.status_code == 200 and r.json()["replaced"] is True
    assert r.json()["checksum"] != first["checksum"]
    body = _localize(http, fountain, "0001.jpg", map_id="second", K=K).json()
    assert body["localized"] and body["checksum"] == r.json()["checksum"]
    assert body["timings"]["load"] > 0  # the new version loaded, not the old one kept
    r = http.request("DELETE", "/v1/maps/second")
    assert r.status_code == 200 and r.json()["id"] == "second"
    assert http.get("/v1/maps/second").status_code == 404
    assert _localize(http, fountain, "0001.jpg", map_id="second").status_code == 404
    assert [m["id"] for m in http.get("/v1/maps").json()["maps"]] == ["fountain"]


def test_versions_history_and_rollback(server, http, uploaded, archive, variant, fountain,
                                       truth):
    """Each upload of an id is a version kept beside the old; rollback serves the one before
    (queries then run on it), numbers only grow, at most map_versions are kept, and two
    uploads at once both land (the map's lock: no lost update)."""
    from concurrent.futures import ThreadPoolExecutor
    v1 = _upload(http, archive, "versioned").json()
    v2 = _upload(http, variant, "versioned").json()
    assert (v1["version"], v2["version"]) == (1, 2) and v2["replaced"] is True
    one = http.get("/v1/maps/versioned").json()
    assert one["version"] == 2 and one["checksum"] == v2["checksum"]
    assert [h["version"] for h in one["history"]] == [1, 2]
    assert [h["checksum"] for h in one["history"]] == [v1["checksum"], v2["checksum"]]
    assert all(h["source"] == "upload" and h["images"] == 4 for h in one["history"])
    K = truth["0001.jpg"].K.tolist()
    assert _localize(http, fountain, "0001.jpg", map_id="versioned",
                     K=K).json()["checksum"] == v2["checksum"]
    back = http.post("/v1/maps/versioned/rollback")
    assert back.status_code == 200, back.text
    assert back.json()["version"] == 1 and back.json()["checksum"] == v1["checksum"]
    assert [h["version"] for h in back.json()["history"]] == [1]
    body = _localize(http, fountain, "0001.jpg", map_id="versioned", K=K).json()
    assert body["localized"] and body["checksum"] == v1["checksum"]
    again = http.post("/v1/maps/versioned/rollback")
    assert again.status_code == 409 and again.json()["error"]["code"] == "conflict"
    assert "no earlier version" in again.json()["error"]["message"]
    assert http.post("/v1/maps/nowhere/rollback").status_code == 404
    # two uploads at once: both are versions (3 and 4, in some order), none lost; then the
    # limit (map_versions, 3 by default) drops the oldest
    with ThreadPoolExecutor(2) as pool:
        done = list(pool.map(lambda a: _upload(http, a, "versioned"), [archive, variant]))
    assert sorted(r.json()["version"] for r in done) == [3, 4]
    history = http.get("/v1/maps/versioned").json()["history"]
    assert [h["version"] for h in history] == [1, 3, 4]
    _upload(http, archive, "versioned")
    history = http.get("/v1/maps/versioned").json()["history"]
    assert [h["version"] for h in history] == [3, 4, 5]
    assert http.get("/v1/info").json()["limits"]["map_versions"] == 3
    with Client(server.url) as c:  # the SDK's face of it
        info = c.rollback_map("versioned")
        assert info.version == 4 and [h["version"] for h in info.history] == [3, 4]
        assert c.get_map("versioned").version == 4
    assert http.request("DELETE", "/v1/maps/versioned").status_code == 200
    assert http.get("/v1/maps/versioned").status_code == 404


# ----------------------------------------------------------------------------- the SDK

def test_sdk_pack_is_a2pm_pack(built, archive, tmp_path):
    ours = pack_map(built, tmp_path / "sdk.tar.gz")
    assert gzip.decompress(ours.read_bytes()) == gzip.decompress(archive.read_bytes())


def test_sdk_sync(server, uploaded, built, fountain, truth, tmp_path):
    with Client(server.url, timeout=300) as c:
        info = c.upload_map(built, id="sdk")  # a folder: packed on the fly
        assert isinstance(info, MapInfo) and info.id == "sdk" and info.images == 4
        assert info.checksum == uploaded["checksum"] and info.matcher == "sift"
        assert {m.id for m in c.maps()} == {"fountain", "sdk"}
        r = c.localize(fountain / "images" / "0005.jpg", map="sdk", K=truth["0005.jpg"].K, k=4)
        assert isinstance(r, LocalizeResult) and r.localized and r.reason is None
        assert r.R.shape == (3, 3) and r.t.shape == (3,) and r.qvec.shape == (4,)
        assert r.inliers >= 40 and r.settings["k"] == 4
        p, a = pose_errors(built, r.R, r.t, truth["0005.jpg"], truth)
        assert p < POSITION_BOUND_M and a < ROTATION_BOUND_DEG, (p, a)
        assert np.allclose(r.center, -r.R.T @ r.t)
        with pytest.raises(NotFound) as e:
            c.localize(fountain / "images" / "0005.jpg", map="nowhere")
        assert e.value.field == "map"
        with pytest.raises(InvalidOption) as e:
            c.localize(fountain / "images" / "0005.jpg", map="sdk", k=0)
        assert e.value.field == "options.k"
        bad = tmp_path / "bad.tar.gz"
        bad.write_bytes(b"\x1f\x8b not really")
        with pytest.raises(InvalidArchive) as e:
            c.upload_map(bad, id="sdk")
        assert e.value.reason in ("corrupt", "truncated") and e.value.status == 400
        assert c.delete_map("sdk").id == "sdk"
        with pytest.raises(NotFound):
            c.delete_map("sdk")


def test_sdk_async(server, uploaded, archive, fountain, truth):
    async def go():
        async with AsyncClient(server.url, timeout=300) as c:
            info = await c.upload_map(archive, id="async")  # an archive, sent as it is
            maps = await c.maps()
            r = await c.localize((fountain / "images" / "0003.jpg").read_bytes(), map="async",
                                 K=truth["0003.jpg"].K)
            gone = await c.delete_map("async")
            with pytest.raises(NotFound):
                await c.get_map("async")
            return info, maps, r, gone
    info, maps, r, gone = asyncio.run(go())
    assert info.id == "async" and "async" in {m.id for m in maps} and gone.id == "async"
    assert r.localized and r.inliers >= 40 and r.map == "async"


# ----------------------------------------------------------------------------- Ray

def test_ray_engine_serves_the_same_maps_dir(request, tmp_path_factory, maps_dir, uploaded,
                                             fountain, truth, archive, variant):
    """The Ray replicas read the maps dir the embedded service wrote (shared storage), see
    each new version (a rollback, an extension run on a replica)."""
    app = start_engine("ray", request, tmp_path_factory, workers=1, env=_env(maps_dir))
    try:
        with httpx.Client(base_url=app.url, timeout=300) as http:
            assert [m["id"] for m in http.get("/v1/maps").json()["maps"]] == ["fountain"]
            r = _localize(http, fountain, "0003.jpg", K=truth["0003.jpg"].K.tolist())
            assert r.status_code == 200 and r.json()["localized"], r.text
            assert r.json()["checksum"] == uploaded["checksum"]
            assert _localize(http, fountain, "0003.jpg", map_id="nowhere").status_code == 404
            r = _upload(http, archive, "ray-map")
            assert r.status_code == 200, r.text
            # a version swap seen by the replicas: the rolled-back version answers
            assert _upload(http, variant, "ray-map").json()["version"] == 2
            back = http.post("/v1/maps/ray-map/rollback").json()
            assert back["version"] == 1 and back["checksum"] == r.json()["checksum"]
            q = _localize(http, fountain, "0003.jpg", map_id="ray-map",
                          K=truth["0003.jpg"].K.tolist())
            assert q.status_code == 200 and q.json()["checksum"] == r.json()["checksum"]
            # an extension runs on a matcher replica; the replicas then serve the new version
            grown = http.post("/v1/maps/ray-map/images", files=[("images", (
                "0001.jpg", (fountain / "images" / "0001.jpg").read_bytes()))], data={
                "options": json.dumps({"K": {"0001.jpg": truth["0001.jpg"].K.tolist()}})})
            assert grown.status_code == 200 and grown.json()["extended"], grown.text
            assert grown.json()["version"] == 3 and grown.json()["images"] == 5
            q = _localize(http, fountain, "0003.jpg", map_id="ray-map",
                          K=truth["0003.jpg"].K.tolist())
            assert q.status_code == 200 and q.json()["checksum"] == grown.json()["checksum"]
            assert http.request("DELETE", "/v1/maps/ray-map").status_code == 200
            assert 'a2pm_localizations_total{result="localized"} 3.0' in \
                http.get("/metrics").text
    finally:
        app.stop()


def test_a_map_put_by_hand_becomes_a_version_and_rollback_returns_to_it(built, variant,
                                                                        tmp_path):
    """A map folder placed in the maps dir by hand (a2pm map unpack) is kept as version 1 when
    an upload replaces it (moved into the store, the entry made a link), so rollback serves
    it again; a restart keeps every version the history lists."""
    from service.maps import MapRegistry
    root = tmp_path / "maps"
    root.mkdir()
    shutil.copytree(built, root / "byhand")
    registry = MapRegistry(root, MAX_MAP_BYTES, grace_s=0.1)
    registry.start()
    first = registry.get("byhand", history=True)
    assert first["version"] == 1 and first["history"] == []
    summary, replaced = registry.add(variant, "byhand")
    assert replaced and summary["version"] == 2
    assert (root / "byhand").is_symlink()
    history = registry.get("byhand", history=True)["history"]
    assert [(h["version"], h["source"]) for h in history] == [(1, "folder"), (2, "upload")]
    again = MapRegistry(root, MAX_MAP_BYTES, grace_s=0.1)
    again.start()  # a restart removes no kept version
    back = again.rollback("byhand")
    assert back["version"] == 1 and back["checksum"] == first["checksum"]
    assert Map.load(again.get("byhand")["path"]).manifest["images"] == \
        Map.load(built).manifest["images"]
