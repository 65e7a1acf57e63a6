"""Property-based requests against a real server: every answer is 200 or a documented 4xx.

The ``options`` JSON is drawn from the MatchOptions schema in ``openapi.json`` (each key
omitted, valid, or of a wrong type / out of range; unknown keys; garbage text), the images
from real ones, corrupted (:mod:`service.bench.faults`: cut short, flipped bytes, wrong magic,
huge declared sizes in PNG / JPEG / WebP / TIFF / GIF / BMP headers, multi-frame TIFF / GIF,
CMYK and 16-bit files, EXIF orientations 1-8, thin images).  Valid values of the costly
knobs are drawn cheap (area ``none``, small sizes, the fast matchers, a long timeout):
this test is about what the service does with any input, not about slow matching.
"""

from __future__ import annotations

import json

import cv2
import httpx
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from service.bench import faults
from service.openapi import OPENAPI_PATH
from service_helpers import CHEAP, http_fixture, server_fixture

DOCUMENTED = {200, 400, 404, 413, 415, 422}
EXAMPLES = 100  # choice: ~0.1 s each on 2 cores; derandomized, so every run sends the same

# valid values of the knobs that decide the cost, drawn from a cheap subset of the schema's
CHEAP_VALID = {"area": st.just("none"), "matcher": st.sampled_from(["sift", "sift", "xfeat"]),
               "size": st.integers(32, 480), "max_keypoints": st.integers(16, 1024),
               "timeout_s": st.floats(30, 3600), "max_areas": st.integers(1, 4)}


def _valid(schema: dict) -> st.SearchStrategy:
    """Values that satisfy a (small) JSON schema: the shapes MatchOptions uses."""
    if "anyOf" in schema:
        return st.one_of([_valid(s) for s in schema["anyOf"]])
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    kind = schema.get("type")
    if kind == "null":
        return st.none()
    if kind == "integer":
        return st.integers(schema.get("minimum"), schema.get("maximum"))
    if kind == "number":
        low = schema.get("minimum", schema.get("exclusiveMinimum"))
        return st.floats(low, schema.get("maximum"), allow_nan=False,
                         exclude_min="exclusiveMinimum" in schema)
    if kind == "array":
        return st.lists(_valid(schema["items"]), min_size=3, max_size=3)
    if kind == "string":
        return st.text(max_size=20)
    return st.nothing()


def _invalid() -> st.SearchStrategy:
    """Values of the wrong type or out of any range."""
    return st.one_of(st.text(max_size=30), st.integers(-10 ** 6, 10 ** 6), st.booleans(),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.lists(st.integers(), max_size=4), st.dictionaries(st.text(max_size=5),
                                                                          st.integers(), max_size=2))


def _intrinsics() -> st.SearchStrategy:
    f = st.floats(50, 2000)
    c = st.floats(0, 640)
    return st.tuples(f, f, c, c).map(lambda v: [[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1]])


def options_from_schema(schema: dict) -> st.SearchStrategy:
    """The options form field: JSON drawn from ``schema`` (MatchOptions), or any text."""
    props = schema["properties"]

    def value(name):
        if name in CHEAP_VALID:
            good = CHEAP_VALID[name]
        else:
            good = _intrinsics() if name in ("K0", "K1") else _valid(props[name])
        return st.one_of(good, good, _invalid())

    drawn = st.fixed_dictionaries({}, optional={name: value(name) for name in props})
    extra = st.dictionaries(st.text(min_size=1, max_size=8).filter(lambda k: k not in props),
                            _invalid(), max_size=1)
    as_json = st.tuples(drawn, st.one_of(st.just({}), st.just({}), extra)).map(
        lambda t: json.dumps({**t[0], **t[1]}))
    return st.one_of(as_json, as_json, as_json, st.text(max_size=60),
                     st.sampled_from(sorted(faults.bad_options().values())))


server = server_fixture(workers=1, env=CHEAP)
http = http_fixture()


def _base_images(data_dir) -> list:
    rgb = cv2.cvtColor(cv2.imread(str(data_dir / "rgbd" / "color" / "1.png")), cv2.COLOR_BGR2RGB)
    kitti = cv2.imread(str(data_dir / "kitti00" / "image_0" / "000000.png"))
    out = [cv2.resize(rgb, (320, 240), interpolation=cv2.INTER_AREA)]
    if kitti is not None:
        out.append(cv2.cvtColor(cv2.resize(kitti, (320, 97)), cv2.COLOR_BGR2RGB))
    return out


@st.composite
def image_file(draw, bases):
    """Encoded bytes of a real image, maybe corrupted or odd."""
    rgb = draw(st.sampled_from(bases))
    png = faults.reencoded(rgb, "png_rgb")
    how = draw(st.sampled_from(["plain", "reencoded", "truncated", "flipped", "magic", "declared",
                                "thin", "empty"]))
    if how == "reencoded":
        return faults.reencoded(rgb, draw(st.sampled_from(sorted(faults.REENCODINGS))))
    if how == "truncated":
        return faults.truncated(png, draw(st.floats(0, 1)))
    if how == "flipped":
        jpg = faults.reencoded(rgb, "jpeg_rgb")
        return faults.flipped(draw(st.sampled_from([png, jpg])),
                              draw(st.lists(st.integers(0, 10 ** 6), min_size=1, max_size=12)),
                              draw(st.integers(1, 255)))
    if how == "magic":
        return faults.wrong_magic(png, draw(st.sampled_from(
            [b"\xff\xd8\xff", b"\x89PNG\r\n\x1a\n", b"II*\x00", b"MM\x00*", b"RIFF", b"GIF89a",
             b"BM", b"P6\n"])))
    if how == "declared":
        side = st.one_of(st.integers(1, 2 ** 31 - 1), st.sampled_from([9_000, 70_000, 2 ** 24]))
        return faults.declare_size(rgb, draw(st.sampled_from(faults.DECLARED_FORMATS)),
                                   draw(side), draw(side))
    if how == "thin":
        return draw(st.sampled_from(sorted(faults.thin_images(rgb).values())))
    if how == "empty":
        return b""
    return png


def check(r: httpx.Response, seen: set) -> None:
    seen.add(r.status_code)
    assert r.status_code in DOCUMENTED, (r.status_code, r.text[:500])
    body = r.json()
    if r.status_code == 200:
        assert "error" not in body
    else:
        assert set(body["error"]) == {"code", "message", "field"} and body["error"]["message"]


@pytest.fixture(scope="module")
def strategies(data_dir):
    schema = json.loads(OPENAPI_PATH.read_text())["components"]["schemas"]["MatchOptions"]
    return image_file(_base_images(data_dir)), options_from_schema(schema)


def test_any_request_is_answered_200_or_a_documented_4xx(http, strategies):
    images, options = strategies
    seen: set[int] = set()

    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(route=st.sampled_from(["/v1/match", "/v1/match", "/v1/match", "/match", "/v1/images"]),
           image0=images, image1=st.one_of(images, st.none()), text=st.one_of(options, st.none()))
    def one(route, image0, image1, text):
        if route == "/v1/images":
            check(http.post(route, files={"image": ("x", image0)}), seen)
            return
        files = {"image0": ("a", image0)}
        if image1 is not None:
            files["image1"] = ("b", image1)
        check(http.post(route, files=files, data={} if text is None else {"options": text}), seen)

    one()
    assert {200, 415, 422} <= seen and len(seen) >= 4, seen  # the draw reaches most answers


def test_the_server_is_healthy_afterwards(http):
    assert http.get("/readyz").status_code == 200
    metrics = http.get("/metrics").text
    server_errors = [line for line in metrics.splitlines()  # /readyz was 503 while starting
                     if line.startswith("a2pm_requests_total") and 'status="5' in line
                     and 'route="/readyz"' not in line]
    assert not server_errors, server_errors
    assert "a2pm_worker_restarts_total 0.0" in metrics
