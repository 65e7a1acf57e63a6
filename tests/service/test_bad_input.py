"""Every bad input gets the one error shape, the right status and names its field: the
service's contract, run against both engines (the embedded pool and Ray Serve)."""

from __future__ import annotations

import json

import cv2
import httpx
import numpy as np
import pytest

from service_helpers import CHEAP, engines_fixture, png

KEY = "s3cret"

server = engines_fixture(workers=1, env={
    **CHEAP, "A2PM_API_KEY": KEY, "A2PM_MAX_BODY_BYTES": str(2 * 2 ** 20),
    "A2PM_MAX_PIXELS": str(1_000_000)})


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, headers={"X-API-Key": KEY}, timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def files(synthetic_pair):
    a, b, _ = synthetic_pair
    return {"image0": ("a.png", png(a)), "image1": ("b.png", png(b))}


def error_of(r: httpx.Response, status: int, field=None) -> dict:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) >= {"error"} and set(body["error"]) == {"code", "message", "field"}
    assert body["error"]["message"]
    if field is not None:
        assert body["error"]["field"] == field, body
    return body["error"]


def test_good_request_answers_matches(http, files):
    r = http.post("/v1/match", files=files)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["matches"]["count"] > 50 and body["pose"]["model"] == "fundamental"
    assert body["settings"]["area"] == "none" and body["settings"]["matcher"] == "sift"
    assert body["area_used"] == "none" and body["auto_reason"] is None


def test_area_auto_says_what_ran_and_why(http, files):
    r = http.post("/v1/match", files=files, data={"options": json.dumps({"area": "auto"})})
    assert r.status_code == 200, r.text
    body = r.json()
    # a textured pair under a homography: a strong whole-image match, no areas
    assert body["settings"]["area"] == "auto" and body["area_used"] == "none"
    reason = body["auto_reason"]
    assert reason["weak"] == [] and reason["area_used"] == "none"
    assert reason["figures"]["n_inliers"] >= reason["thresholds"]["min_inliers"]
    assert reason["figures"]["n_matches"] == body["matches"]["count"]
    assert body["areas"] == [] and "segmentation" not in body["timings"]
    # the rule's settings pass through and show in the answer
    opts = {"area": "auto", "auto_conf": {"min_coverage": 0.0, "min_inliers": 20}}
    body = http.post("/v1/match", files=files, data={"options": json.dumps(opts)}).json()
    assert body["auto_reason"]["thresholds"]["min_inliers"] == 20
    assert body["settings"]["auto_conf"] == {"min_coverage": 0.0, "min_inliers": 20}


def test_api_key_is_needed_but_probes_stay_open(server, files):
    with httpx.Client(base_url=server.url, timeout=30) as anon:
        assert error_of(anon.post("/v1/match", files=files), 401, "X-API-Key")["code"] == "unauthorized"
        error_of(anon.post("/v1/match", files=files, headers={"X-API-Key": "wrong"}), 401)
        error_of(anon.get("/v1/info"), 401)
        assert anon.get("/livez").status_code == 200
        assert anon.get("/readyz").status_code == 200
        assert anon.get("/metrics").status_code == 200


@pytest.mark.parametrize("field", ["image0", "image1"])
def test_empty_file_is_400_naming_the_field(http, files, field):
    err = error_of(http.post("/v1/match", files={**files, field: ("x.png", b"")}), 400, field)
    assert "empty" in err["message"]


@pytest.mark.parametrize("blob", [b"not an image at all", b"\x89PNG\r\n\x1a\n" + b"\0" * 64])
def test_undecodable_bytes_are_415_naming_the_field(http, files, blob):
    err = error_of(http.post("/v1/match", files={**files, "image1": ("x.bin", blob)}), 415, "image1")
    assert "JPEG" in err["message"] and err["code"] == "unsupported_media"


def test_missing_image_is_400(http, files):
    error_of(http.post("/v1/match", files={"image0": files["image0"]}), 400, "image1")


def test_body_over_the_limit_is_413(http, files):
    big = np.random.default_rng(0).integers(0, 255, (1100, 1100, 3), dtype=np.uint8)
    blob = png(big)
    assert len(blob) > 2 * 2 ** 20
    err = error_of(http.post("/v1/match", files={**files, "image1": ("big.png", blob)}), 413)
    assert err["code"] == "payload_too_large"


def test_chunked_body_over_the_limit_is_413(http, files):
    """No Content-Length: the body is counted as it streams and cut off past the limit."""
    boundary = b"a2pmboundary"

    def body():
        yield b"--" + boundary + b'\r\nContent-Disposition: form-data; name="image0"; filename="a.png"\r\n\r\n'
        for _ in range(30):
            yield b"\0" * 100_000
        yield b"\r\n--" + boundary + b"--\r\n"
    r = http.post("/v1/match", content=body(),
                  headers={"Content-Type": "multipart/form-data; boundary=a2pmboundary"})
    assert "content-length" not in r.request.headers
    error_of(r, 413)


def test_too_many_pixels_is_413_before_decoding(http, files):
    # 3000 x 3000 of one colour: a tiny file (a decompression bomb in miniature)
    bomb = png(np.zeros((3000, 3000), np.uint8))
    assert len(bomb) < 100_000
    err = error_of(http.post("/v1/match", files={**files, "image0": ("bomb.png", bomb)}), 413, "image0")
    assert "pixels" in err["message"]


@pytest.mark.parametrize("options,field,needle", [
    ({"area": "magic"}, "options.area", "'dmesa', 'mesa', 'none' or 'auto'"),
    ({"area": "auto", "auto_conf": {"min_inlier": 3}}, "options.auto_conf.min_inlier",
     "allowed: area, f_threshold_px"),
    ({"area": "auto", "auto_conf": {"area": "none"}}, "options.auto_conf.area", "dmesa, mesa"),
    ({"area": "none", "auto_conf": {"min_inliers": 3}}, "options.auto_conf", "'auto' only"),
    ({"matcher": "superglue"}, "options.matcher", "'sift'"),
    ({"size": 0}, "options.size", "32"),
    ({"max_matches": -3}, "options.max_matches", "1"),
    ({"colour": "blue"}, "options.colour", "allowed: area, matcher"),
    ({"K0": [[1, 0], [0, 1]], "K1": np.eye(3).tolist()}, "options.K0", "3x3"),
    ({"K0": np.eye(3).tolist(), "K1": np.zeros((3, 3)).tolist()}, "options.K1", "singular"),
    ({"K0": np.eye(3).tolist()}, "options.K1", "both"),
    ({"area": "dmesa", "mesa_max_energy": 0.3}, "options.mesa_max_energy", "'mesa' only"),
    ({"area": "mesa", "mesa_max_energy": 1.5}, "options.mesa_max_energy", "1"),
    ({"estimator": "ransac"}, "options.estimator", "poselib"),
    ({"crop_keypoints": 1.5}, "options.crop_keypoints", "integer"),
    ({"crop_keypoints": 10}, "options.crop_keypoints", "64"),
    ({"crop_features": "reuse"}, "options.crop_features", "shared"),
    ({"estimator_threshold": 0}, "options.estimator_threshold", "0"),
])
def test_bad_options_are_422_naming_field_and_allowed(http, files, options, field, needle):
    err = error_of(http.post("/v1/match", files=files, data={"options": json.dumps(options)}), 422, field)
    assert err["code"] == "invalid_option" and needle in err["message"], err


@pytest.mark.parametrize("text", ["{not json", "[1, 2]"])
def test_malformed_options_json_is_422(http, files, text):
    error_of(http.post("/v1/match", files=files, data={"options": text}), 422, "options")


def test_unknown_image_id_is_404(http, files):
    err = error_of(http.post("/v1/match", files={"image0": files["image0"]},
                             data={"image1_id": "0" * 64}), 404, "image1_id")
    assert err["code"] == "not_found"


def test_upload_then_match_by_id(http, files, synthetic_pair):
    a, b, H = synthetic_pair
    up = http.post("/v1/images", files={"image": files["image1"]})
    assert up.status_code == 200, up.text
    meta = up.json()
    assert (meta["width"], meta["height"], meta["channels"]) == (320, 240, 1)
    again = http.post("/v1/images", files={"image": ("same.png", png(b))}).json()
    assert again["id"] == meta["id"]  # content-addressed: same pixels, same id
    r = http.post("/v1/match", files={"image0": files["image0"]}, data={"image1_id": meta["id"]})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image1"]["id"] == meta["id"]
    p0, p1 = np.array(body["matches"]["points0"]), np.array(body["matches"]["points1"])
    proj = cv2.perspectiveTransform(p0.reshape(-1, 1, 2), H).reshape(-1, 2)
    assert np.median(np.linalg.norm(proj - p1, axis=1)) < 1.0  # pixel-centre convention holds
    error_of(http.post("/v1/match", files=files, data={"image1_id": meta["id"]}), 400, "image1")


def test_colour_jpeg_and_exif_orientation(http, synthetic_pair):
    a, b, _ = synthetic_pair
    rgb = cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
    ok, jpg = cv2.imencode(".jpg", rgb, [cv2.IMWRITE_JPEG_QUALITY, 95])
    from PIL import Image
    import io
    im = Image.open(io.BytesIO(jpg.tobytes()))
    exif = im.getexif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    buf = io.BytesIO()
    im.save(buf, format="JPEG", exif=exif.tobytes(), quality=95)
    r = http.post("/v1/match", files={"image0": ("a.jpg", buf.getvalue()), "image1": ("b.png", png(b))})
    assert r.status_code == 200, r.text
    meta = r.json()["image0"]
    assert (meta["width"], meta["height"], meta["channels"]) == (240, 320, 3)


def test_upload_with_unknown_area_is_422(http, files):
    error_of(http.post("/v1/images", files={"image": files["image0"]}, data={"area": "magic"}),
             422, "area")


def test_unknown_route_has_the_error_shape(http):
    assert error_of(http.get("/v2/nothing"), 404)["code"] == "not_found"


def test_info_and_metrics(http, server):
    info = http.get("/v1/info").json()
    assert info["engine"] == server.engine
    assert "sift" in info["matchers"]
    assert info["area_methods"] == ["dmesa", "mesa", "none", "auto"]
    assert info["limits"]["max_pixels"] == 1_000_000 and info["auth"] is True
    assert all(w["pid"] for w in info["workers"])
    text = http.get("/metrics").text
    for name in ("a2pm_requests_total", "a2pm_request_seconds_bucket", "a2pm_stage_seconds_bucket",
                 "a2pm_queue_depth", "a2pm_cache_hit_ratio", "a2pm_workers_ready",
                 f'a2pm_engine_info{{engine="{server.engine}"}} 1.0'):
        assert name in text
    assert 'route="/v1/match",status="422"' in text
