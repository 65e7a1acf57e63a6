"""The SDK against a live server: inputs of every kind, typed results, errors, retries."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from a2pm_client import (AsyncClient, Client, ImageRef, InvalidInput, InvalidOption, MatchResult,
                         NotFound, TransportError, Unauthorized, UnsupportedMedia, png_bytes)
from client_helpers import CHEAP, launch

KEY = "k3y"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = launch(tmp_path_factory, workers=1, env={**CHEAP, "A2PM_API_KEY": KEY, "A2PM_QUEUE_SIZE": "0",
                                                "A2PM_RETRY_AFTER_S": "1"})
    yield s
    s.stop()


@pytest.fixture()
def client(server):
    with Client(server.url, api_key=KEY, retries=8, backoff_s=0.05) as c:
        yield c


def transfer_error(result: MatchResult, H) -> float:
    proj = cv2.perspectiveTransform(result.points0.reshape(-1, 1, 2), H).reshape(-1, 2)
    return float(np.median(np.linalg.norm(proj - result.points1, axis=1)))


def test_png_encoder_round_trips():
    rng = np.random.default_rng(1)
    for img in (rng.integers(0, 255, (7, 5), dtype=np.uint8),
                rng.integers(0, 255, (6, 9, 3), dtype=np.uint8)):
        back = cv2.imdecode(np.frombuffer(png_bytes(img), np.uint8), cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            back = cv2.cvtColor(back, cv2.COLOR_BGR2RGB)
        assert np.array_equal(back, img)


def test_match_from_arrays_bytes_and_paths(client, synthetic_pair, tmp_path):
    a, b, H = synthetic_pair
    r = client.match(a, b)
    assert isinstance(r, MatchResult) and len(r) > 50
    assert r.points0.dtype == np.float64 and r.points0.shape == (len(r), 2)
    assert transfer_error(r, H) < 1.0
    assert r.pose.model == "fundamental" and r.pose.F.shape == (3, 3) and r.pose.n_inliers > 0
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), a)
    ok, jpg = cv2.imencode(".png", b)
    r2 = client.match(path, jpg.tobytes(), max_matches=20)
    assert len(r2) == 20 and r2.image0.id == r.image0.id  # same pixels, same content id


def test_upload_and_match_by_reference(client, synthetic_pair):
    a, b, H = synthetic_pair
    ref = client.upload(b)
    assert isinstance(ref, ImageRef) and (ref.width, ref.height) == (320, 240)
    r = client.match(a, ref)
    assert r.image1.id == ref.id and transfer_error(r, H) < 1.0
    with pytest.raises(NotFound) as exc:
        client.match(a, ImageRef("0" * 64, 1, 1))
    assert exc.value.status == 404 and exc.value.field == "image1_id"


def test_errors_mirror_the_service(client, server, synthetic_pair):
    a, b, _ = synthetic_pair
    with pytest.raises(InvalidOption) as exc:
        client.match(a, b, matcher="superglue")
    assert exc.value.field == "options.matcher" and "sift" in exc.value.message
    with pytest.raises(InvalidOption):
        client.match(a, b, K0=np.eye(2), K1=np.eye(3))
    with pytest.raises(UnsupportedMedia):
        client.match(b"garbage", b)
    with pytest.raises(InvalidInput):
        client.match(b"", b)
    with Client(server.url) as anon, pytest.raises(Unauthorized):
        anon.match(a, b)
    with Client("http://127.0.0.1:9", retries=1, backoff_s=0.01) as nowhere:
        with pytest.raises(TransportError):
            nowhere.info()


def test_area_auto_and_its_settings_pass_through(client, synthetic_pair):
    a, b, H = synthetic_pair
    r = client.match(a, b, area="auto", auto_conf={"min_inliers": 20})
    assert r.settings["area"] == "auto" and r.area_used == "none"  # a strong match: no areas
    assert r.auto_reason["thresholds"]["min_inliers"] == 20 and r.auto_reason["weak"] == []
    assert r.auto_reason["figures"]["n_matches"] == len(r) and transfer_error(r, H) < 1.0
    assert client.match(a, b).area_used == "none" and client.match(a, b).auto_reason is None
    with pytest.raises(InvalidOption) as exc:
        client.match(a, b, area="auto", auto_conf={"min_inlier": 3})
    assert exc.value.field == "options.auto_conf.min_inlier"


def test_match_many_retries_past_503(client, synthetic_pair):
    """One worker, no queue: concurrent requests get 503 and the client retries them."""
    a, b, H = synthetic_pair
    pairs = [(a, b)] * 6 + [(b, a, {"max_matches": 10})]
    results = client.match_many(pairs, concurrency=4, progress=True)
    assert len(results) == 7 and all(isinstance(r, MatchResult) for r in results)
    assert len(results[-1]) == 10 and all(transfer_error(r, H) < 1.0 for r in results[:6])


def test_match_many_can_return_exceptions(client, synthetic_pair):
    a, b, _ = synthetic_pair
    out = client.match_many([(a, b), (b"junk", b)], concurrency=2, progress=False,
                            return_exceptions=True)
    assert isinstance(out[0], MatchResult) and isinstance(out[1], UnsupportedMedia)
    with pytest.raises(UnsupportedMedia):
        client.match_many([(a, b), (b"junk", b)], progress=False)


def test_async_client(server, synthetic_pair):
    a, b, H = synthetic_pair

    async def go():
        async with AsyncClient(server.url, api_key=KEY, retries=8, backoff_s=0.05) as c:
            assert await c.ready()
            ref = await c.upload(a)
            single = await c.match(ref, b)
            many = await c.match_many([(a, b)] * 4, concurrency=3, progress=False)
            return single, many
    single, many = asyncio.run(go())
    assert transfer_error(single, H) < 1.0 and len(many) == 4
    assert all(np.array_equal(m.points0, many[0].points0) for m in many)
