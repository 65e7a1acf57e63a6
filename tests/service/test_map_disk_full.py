"""Disk full during a map upload (issue 39, 'Bad input and faults'): the answer is 507 with
error.reason ``no_space``, the map that had the id stays served (listed, read, localized
against) and nothing half-written stays in the maps dir.  Two ways to fill the disk:

- ``map_min_free_bytes`` set above what the disk has free (the service refuses before it
  would fill the disk: a2pm.localize.archive's free-disk check), on the ordinary disk;
- a small tmpfs mounted as the maps dir (root only: skipped where mounting is not
  permitted), the free-disk check off, made full between two uploads by remounting it
  smaller: no inode left (unpacking fails creating a file: the kernel's ENOSPC), no byte
  left past the upload's copy (the check, at 0 bytes, refuses the block that would not
  fit), and no room even for the upload's copy (the route's own check, or ENOSPC while it
  copies: 507 too).

The map is test_localize_service's (the fountain-P11 SIFT map, its fixtures imported)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import httpx
import pytest

from service_helpers import CHEAP, start_server
from test_localize_service import archive, built, variant  # noqa: F401 (fixtures)

QUERY = "0001.jpg"


def upload(http: httpx.Client, path: Path, map_id: str = "fountain") -> httpx.Response:
    with open(path, "rb") as f:
        return http.post("/v1/maps", files={"archive": (path.name, f, "application/gzip")},
                         data={"id": map_id})


def localized(http: httpx.Client, images: Path, cameras: dict) -> dict:
    r = http.post("/v1/localize", files={"image": (QUERY, (images / QUERY).read_bytes())},
                  data={"map": "fountain",
                        "options": json.dumps({"K": cameras[QUERY].K.tolist()})})
    assert r.status_code == 200, r.text
    return r.json()


def half_written(maps_dir: Path) -> list[str]:
    """What an upload may leave while it runs: temporary names in the maps dir and version
    folders in its store that no map or history names."""
    out = [p.name for p in maps_dir.iterdir() if p.name.startswith(".tmp-")]
    store = maps_dir / ".store"
    kept = {os.path.realpath(p) for p in maps_dir.iterdir() if p.is_symlink()}
    for h in store.glob("*.history.json"):
        kept |= {os.path.realpath(store / d) for d in _history_dirs(h)}
    out += [p.name for p in store.iterdir() if p.is_dir() and os.path.realpath(p) not in kept]
    return out


def _history_dirs(path: Path) -> list[str]:
    return [v["dir"] for v in json.loads(path.read_text()).get("versions", [])]


def assert_old_map_served(http, first: dict, maps_dir: Path, images: Path, cameras: dict):
    assert [m["id"] for m in http.get("/v1/maps").json()["maps"]] == ["fountain"]
    now = http.get("/v1/maps/fountain").json()
    assert now["checksum"] == first["checksum"] and now["version"] == 1
    body = localized(http, images, cameras)
    assert body["localized"] and body["checksum"] == first["checksum"]
    assert half_written(maps_dir) == []


def assert_no_space(r: httpx.Response, says: str) -> None:
    assert r.status_code == 507, r.text
    err = r.json()["error"]
    assert err["code"] == "invalid_archive" and err["reason"] == "no_space", err
    assert says in err["message"], err


def test_min_free_bytes_over_the_free_space_is_507_and_the_old_map_stays(
        tmp_path_factory, archive, variant, fountain, truth):  # noqa: F811
    maps_dir = tmp_path_factory.mktemp("maps-ordinary") / "maps"
    env = {**CHEAP, "A2PM_MAPS_DIR": str(maps_dir)}
    server = start_server(tmp_path_factory, env=env)
    try:
        with httpx.Client(base_url=server.url, timeout=300) as http:
            first = upload(http, archive)
            assert first.status_code == 200, first.text
            first = first.json()
    finally:
        server.stop()
    # the same maps dir, now asking for more room than the whole disk has
    more = shutil.disk_usage(maps_dir).total + 1
    server = start_server(tmp_path_factory, env={**env, "A2PM_MAP_MIN_FREE_BYTES": str(more)})
    try:
        with httpx.Client(base_url=server.url, timeout=300) as http:
            assert http.get("/v1/info").json()["limits"]["map_min_free_bytes"] == more
            assert_no_space(upload(http, variant), "bytes free")
            assert_old_map_served(http, first, maps_dir, fountain / "images", truth)
    finally:
        server.stop()


# ------------------------------------------------------------------ a real full disk

def _mount(*options: str, target: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["mount", "-t", "tmpfs", "-o", ",".join(options), "tmpfs", str(target)],
                          capture_output=True, text=True, timeout=30)


@pytest.fixture(scope="module")
def small_disk(tmp_path_factory):
    """A 64 MiB tmpfs of its own (unmounted afterwards), or a skip saying why not."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a tmpfs needs root and mount(8)")
    where = tmp_path_factory.mktemp("small-disk")
    done = _mount("size=64m", "nr_inodes=4096", "mode=0755", target=where)
    if done.returncode != 0:
        pytest.skip(f"mounting a tmpfs is not permitted here: {done.stderr.strip()}")
    yield where
    if subprocess.run(["umount", str(where)], capture_output=True, timeout=30).returncode:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=30)


def remount(where: Path, **options) -> None:
    done = subprocess.run(["mount", "-o", ",".join(["remount", *(f"{k}={v}" for k, v in
                                                                 options.items())]),
                           str(where)], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr


def in_use(where: Path) -> tuple[int, int]:
    """(bytes, inodes) used on the filesystem of ``where``."""
    st = os.statvfs(where)
    return (st.f_blocks - st.f_bfree) * st.f_frsize, st.f_files - st.f_ffree


@pytest.fixture(scope="module")
def on_small_disk(small_disk, tmp_path_factory, archive):
    """A server whose maps dir is on the small disk, the free-disk check off (what answers
    is the kernel's ENOSPC), the map uploaded: (http, its upload's answer, (bytes, inodes)
    in use then)."""
    maps_dir = small_disk / "maps"
    server = start_server(tmp_path_factory, env={**CHEAP, "A2PM_MAPS_DIR": str(maps_dir),
                                                 "A2PM_MAP_MIN_FREE_BYTES": "0"})
    try:
        with httpx.Client(base_url=server.url, timeout=300) as http:
            first = upload(http, archive)
            assert first.status_code == 200, first.text
            yield http, first.json(), in_use(small_disk)
    finally:
        server.stop()


def test_no_inode_left_is_507_no_space_and_the_old_map_stays(
        on_small_disk, small_disk, variant, fountain, truth):  # noqa: F811
    http, first, used = on_small_disk
    # the upload's copy, the staging folders and the map's folder still fit; the first of
    # the archive's files cannot be created
    remount(small_disk, nr_inodes=used[1] + 4)
    try:
        assert_no_space(upload(http, variant), "the disk of the maps is full")
        assert in_use(small_disk) == used  # every file it made is gone
        assert_old_map_served(http, first, small_disk / "maps", fountain / "images", truth)
    finally:
        remount(small_disk, nr_inodes=4096)


def test_no_byte_left_past_the_uploads_copy_is_507_no_space_and_the_old_map_stays(
        on_small_disk, small_disk, archive, variant, fountain, truth):  # noqa: F811
    http, first, used = on_small_disk
    remount(small_disk, size=used[0] + archive.stat().st_size + 64 * 1024)
    try:
        assert_no_space(upload(http, variant), "bytes free")  # before the disk is full
        assert in_use(small_disk) == used
        assert_old_map_served(http, first, small_disk / "maps", fountain / "images", truth)
    finally:
        remount(small_disk, size="64m")


def test_no_byte_left_for_the_uploads_copy_is_507_no_space_and_the_old_map_stays(
        on_small_disk, small_disk, variant, fountain, truth):  # noqa: F811
    http, first, used = on_small_disk
    remount(small_disk, size=used[0] + 4096)
    try:
        r = upload(http, variant)
        assert in_use(small_disk) == used
        assert_old_map_served(http, first, small_disk / "maps", fountain / "images", truth)
        assert_no_space(r, "full")
    finally:
        remount(small_disk, size="64m")


def test_room_again_the_same_upload_lands(on_small_disk, small_disk, variant):
    http, first, _ = on_small_disk
    r = upload(http, variant)
    assert r.status_code == 200 and r.json()["replaced"] is True, r.text
    now = http.get("/v1/maps/fountain").json()
    assert now["version"] == 2 and now["checksum"] != first["checksum"]
