"""No 5xx from odd input, admission before the body, limits in /v1/info and the OpenAPI, /match.

One real ``a2pm serve`` (one worker, no queue: capacity 1) on a loopback port."""

from __future__ import annotations

import json
import socket
import time

import cv2
import httpx
import numpy as np
import pytest

from service.bench.faults import bad_options, thin_images
from service.openapi import OPENAPI_PATH
from service_helpers import CHEAP, http_fixture, png, server_fixture


server = server_fixture(workers=1, env={**CHEAP, "A2PM_QUEUE_SIZE": "0"})
http = http_fixture()


@pytest.fixture(scope="module")
def rgb(data_dir):
    return cv2.cvtColor(cv2.imread(str(data_dir / "rgbd" / "color" / "1.png")), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def files(synthetic_pair):
    a, b, _ = synthetic_pair
    return {"image0": ("a.png", png(a)), "image1": ("b.png", png(b))}


def error_of(r: httpx.Response, status: int, field_prefix: str | None = None) -> dict:
    assert r.status_code == status, r.text[:500]
    err = r.json()["error"]
    assert set(err) == {"code", "message", "field"} and err["message"]
    if field_prefix is not None:
        assert (err["field"] or "").startswith(field_prefix), err
    return err


@pytest.mark.parametrize("matcher", ["sift", "xfeat_star"])
def test_thin_and_tiny_images_are_matched_not_500(http, rgb, matcher):
    """The issue's 4000x8 PNG (a 500 before) and its kin: valid images, matched (maybe no matches)."""
    other = png(cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (320, 240)))
    options = json.dumps({"area": "none", "matcher": matcher})
    for name, blob in thin_images(rgb).items():
        for first in (True, False):
            pair = {"image0": ("t.png", blob), "image1": ("o.png", other)}
            if not first:
                pair = {"image0": pair["image1"], "image1": pair["image0"]}
            r = http.post("/v1/match", files=pair, data={"options": options})
            assert r.status_code == 200, (name, r.text[:300])
            body = r.json()
            w, h = (int(v) for v in name.split("x"))
            side = body["image0" if first else "image1"]
            assert (side["width"], side["height"]) == (w, h), name
            pts = np.array(body["matches"]["points0" if first else "points1"]).reshape(-1, 2)
            assert ((pts >= -0.5) & (pts <= [w - 0.5, h - 0.5])).all(), name


@pytest.mark.parametrize("name", sorted(bad_options()))
def test_bad_options_text_is_422_naming_options(http, files, name):
    """Nested 100,000 deep (a RecursionError before), 5,000-digit numbers, lone surrogates, ..."""
    err = error_of(http.post("/v1/match", files=files, data={"options": bad_options()[name]}),
                   422, "options")
    assert err["code"] == "invalid_option"


def test_options_limits_name_the_limit(http, files):
    err = error_of(http.post("/v1/match", files=files,
                             data={"options": json.dumps({"area": "none", "pad": "x" * 70_000})}),
                   422, "options")
    assert "65536 bytes" in err["message"]
    err = error_of(http.post("/v1/match", files=files, data={"options": "[" * 9 + "]" * 9}),
                   422, "options")
    assert "9 levels" in err["message"] and "limit of 8" in err["message"]
    # brackets inside strings do not count
    r = http.post("/v1/match", files=files, data={"options": json.dumps({"area": "[[[[[[[[[[[["})})
    assert error_of(r, 422, "options.area")
    for key, value, limit in (("size", 4096, 2048), ("max_keypoints", 32768, 8192)):
        err = error_of(http.post("/v1/match", files=files,
                                 data={"options": json.dumps({key: value})}), 422, f"options.{key}")
        assert str(limit) in err["message"]


def test_form_limits_are_400_with_the_reason(http, files):
    many = [("image0", files["image0"])] + [("extra", ("x.png", b"x"))] * 5
    err = error_of(http.post("/v1/match", files=many), 400)
    assert "files" in err["message"].lower(), err


def _raw_request(port: int, content_length: int, body: bytes = b"") -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(b"POST /v1/match HTTP/1.1\r\nHost: 127.0.0.1\r\n"
              b"Content-Type: multipart/form-data; boundary=zz\r\n"
              b"Content-Length: " + str(content_length).encode() + b"\r\n\r\n" + body)
    return s


def _read_head(s: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            break
        data += chunk
    return data


def test_overload_is_refused_before_the_body_is_sent(server, http, files):
    """Capacity 1: a request whose body is still on its way holds the only place; the next one is
    answered 503 + Retry-After from its headers alone (not one byte of its 5 MB body sent)."""
    holder = _raw_request(server.port, 5_000_000, b"--zz\r\n")
    try:
        time.sleep(0.5)  # the holder is admitted and waits for its body
        t0 = time.monotonic()
        refused = _raw_request(server.port, 5_000_000)
        head = _read_head(refused)
        elapsed = time.monotonic() - t0
        refused.close()
        assert head.startswith(b"HTTP/1.1 503"), head[:200]
        assert b"retry-after: " in head.lower() and elapsed < 2.0
        r = http.post("/v1/match", files=files)
        error_of(r, 503)
        assert r.json()["error"]["code"] == "overloaded" and r.headers["Retry-After"]
    finally:
        holder.close()
    end = time.monotonic() + 30  # the holder's place comes back when it goes away
    while time.monotonic() < end:
        r = http.post("/v1/match", files=files)
        if r.status_code != 503:
            break
        time.sleep(0.2)
    assert r.status_code == 200, r.text[:300]
    assert 'a2pm_inflight 0.0' in http.get("/metrics").text


def test_post_match_is_the_same_handler_as_v1_match(http, files):
    a = http.post("/v1/match", files=files, data={"options": json.dumps({"max_matches": 50})})
    b = http.post("/match", files=files, data={"options": json.dumps({"max_matches": 50})})
    assert a.status_code == b.status_code == 200
    ja, jb = a.json(), b.json()
    for key in ("timings", "jobs"):  # seconds differ
        ja.pop(key), jb.pop(key)
    assert ja == jb
    err = error_of(http.post("/match", files={"image0": files["image0"]}), 400, "image1")
    assert err["code"] == "invalid_input"
    doc = json.loads(OPENAPI_PATH.read_text())
    assert "post" in doc["paths"]["/match"] and "post" in doc["paths"]["/v1/match"]
    assert "alias" in doc["paths"]["/match"]["post"]["summary"]
    assert doc["paths"]["/match"]["post"]["responses"].keys() == \
        doc["paths"]["/v1/match"]["post"]["responses"].keys()


def test_every_limit_is_in_info_and_the_openapi_description(http):
    limits = http.get("/v1/info").json()["limits"]
    expected = {"max_body_bytes", "max_pixels", "max_options_bytes", "max_options_depth",
                "max_size", "max_keypoints", "max_form_files", "max_form_fields", "deadline_s",
                "queue_size", "workers", "capacity", "retry_after_s", "image_store_bytes"}
    assert expected <= set(limits)
    assert limits["capacity"] == limits["workers"] + limits["queue_size"] == 1
    text = json.loads(OPENAPI_PATH.read_text())["info"]["description"]
    for value in ("67108864 bytes", "40000000 pixels", "65536 bytes", "8 levels", "2048", "8192",
                  "4 files", "16 other fields", "queue of 16", "Retry-After 2 s", "120 s"):
        assert value in text, value


def test_healthy_after_all_of_it(server, http):
    assert http.get("/readyz").status_code == 200
    metrics = http.get("/metrics").text
    assert 'status="5' not in metrics.replace('status="503"', ""), \
        [line for line in metrics.splitlines() if 'status="5' in line]
    assert "a2pm_worker_restarts_total 0.0" in metrics
