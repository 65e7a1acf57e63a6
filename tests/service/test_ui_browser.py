"""The match viewer page (service/page.py, service/ui/) in a real headless Chromium driven by
Selenium, against a real ``a2pm serve`` behind an API key: what a person sees after typing the
key, choosing two real images and pressing Match, checked against the API's own answers to the
same requests.

Debian's ``chromium`` and ``chromium-driver`` (``.ci/run`` installs them). Selenium is given
both paths, and ``SE_MANAGER_PATH`` points at no file, so Selenium Manager (which would look
for or download a driver) cannot run: a call to it would fail the test. Without the packages
the browser tests fail under CI=true and are skipped elsewhere (the page's routes are
checked over HTTP either way).
"""

from __future__ import annotations

import base64
import os
import shutil
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from service_helpers import start_server

# Debian's paths (A2PM_CHROMIUM / A2PM_CHROMEDRIVER name others)
CHROMIUM = os.environ.get("A2PM_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("A2PM_CHROMEDRIVER", "/usr/bin/chromedriver")
KEY = "ui-test-key"
# choice: the fastest matcher with an area method that matters; size 320 (the areas and the
# counts are what is checked, not accuracy)
MATCHER, SIZE = "xfeat_lighterglue", 320
INLIER, OUTLIER = (40, 220, 40), (230, 30, 30)


def _browser_or_reason() -> str | None:
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not Path(p).is_file()]
    if missing:
        return (f"no {' and no '.join(missing)}: install Debian's chromium and chromium-driver "
                "(apt-get install -y --no-install-recommends chromium chromium-driver; .ci/run "
                "does)")
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (it is pinned in requirements.lock)"
    return None


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory, env={
        "A2PM_API_KEY": KEY, "A2PM_AREA": "none", "A2PM_MATCHER": MATCHER,
        "A2PM_WARMUP": "false"})
    yield s
    s.stop()


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=120, headers={"X-API-Key": KEY}) as c:
        yield c


@pytest.fixture(scope="module")
def browser(server, tmp_path_factory):
    why = _browser_or_reason()
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(why)
        pytest.skip(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    root = tmp_path_factory.mktemp("chromium")
    saved = {k: os.environ.get(k) for k in ("SE_MANAGER_PATH", "SE_OFFLINE", "SE_CACHE_PATH")}
    # Selenium Manager cannot run: its path is no file (it would raise), and offline anyway
    os.environ.update(SE_MANAGER_PATH=str(root / "no-selenium-manager"), SE_OFFLINE="true",
                      SE_CACHE_PATH=str(root / "selenium-cache"))
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL"})  # the network's answers
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1600", "--force-device-scale-factor=1", "--no-first-run",
                "--disable-background-networking", "--disable-component-update",
                f"--user-data-dir={root / 'profile'}"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    try:
        assert driver.capabilities["browserName"] in ("chrome", "chromium")
        yield driver
    finally:
        driver.quit()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    assert not (root / "selenium-cache").exists(), "Selenium Manager ran"


@pytest.fixture(scope="module")
def pair(data_dir) -> tuple[str, str]:
    color = data_dir / "rgbd" / "color"
    return str(color / "1.png"), str(color / "2.png")


# ----------------------------------------------------------------------------- helpers

def by_id(driver, name):
    from selenium.webdriver.common.by import By
    return driver.find_element(By.ID, name)


def wait(driver, condition, timeout: float = 120.0, what: str = ""):
    from selenium.webdriver.support.ui import WebDriverWait
    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(condition, what)


def open_page(driver, server, key: str | None = KEY):
    """The page with ``key`` in this tab's sessionStorage (None: none), its choices loaded."""
    driver.get(server.url + "/ui")
    if key is None:
        driver.execute_script("sessionStorage.clear()")
    else:
        driver.execute_script("sessionStorage.setItem('a2pm.apiKey', arguments[0])", key)
    driver.refresh()
    if key is not None:
        choices_loaded(driver)


def choices_loaded(driver, timeout: float = 30.0) -> None:
    """Wait until the page has read /v1/info and the schema and filled every choice (the
    matcher's list is filled before the area's, which waits for the schema)."""
    wait(driver, lambda d: d.execute_script("return document.body.dataset.info") == "ready",
         timeout, "the choices")


def choose(driver, area: str, size, files=None, ids=None):
    from selenium.webdriver.support.ui import Select
    for side in (0, 1):
        if files:
            by_id(driver, f"file{side}").send_keys(files[side])
        if ids:
            by_id(driver, f"id{side}").clear()
            by_id(driver, f"id{side}").send_keys(ids[side])
    Select(by_id(driver, "matcher")).select_by_value(MATCHER)
    Select(by_id(driver, "area")).select_by_value(area)
    by_id(driver, "size").clear()
    by_id(driver, "size").send_keys(str(size))


def run_match(driver, timeout: float = 120.0) -> dict:
    """Press Match, wait for the answer; the result's data attributes."""
    result = by_id(driver, "result")
    by_id(driver, "run").click()
    wait(driver, lambda d: result.get_attribute("data-state") in ("done", "error"), timeout,
         "the match")
    return {k: result.get_attribute(f"data-{k}") for k in
            ("state", "matches", "drawn", "inliers", "area-boxes", "screened", "scale", "dx")}


def page_ids(driver) -> list[str]:
    return driver.execute_script(
        "return [...document.querySelectorAll('#uploaded option')].map(o => o.value)")


def page_answer(driver, path: str = "/v1/match") -> dict:
    """The body of the page's last answer from ``path``, as the network delivered it (the
    browser's own record through the DevTools protocol, not the page's reading of it)."""
    import json
    request_id = None
    for entry in driver.get_log("performance"):
        msg = json.loads(entry["message"])["message"]
        if msg["method"] == "Network.responseReceived" and \
                msg["params"]["response"]["url"].endswith(path):
            request_id = msg["params"]["requestId"]
    assert request_id, f"the page sent no request to {path}"
    body = driver.execute_cdp_cmd("Network.getResponseBody", {"requestId": request_id})
    return json.loads(body["body"])


def api_match(http, ids, options: dict) -> httpx.Response:
    import json
    return http.post("/v1/match", data={"image0_id": ids[0], "image1_id": ids[1],
                                         "options": json.dumps(options)})


def canvas_pixels(driver) -> np.ndarray:
    url = driver.execute_script("return document.getElementById('canvas').toDataURL('image/png')")
    data = base64.b64decode(url.split(",", 1)[1])
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def coloured(patch: np.ndarray) -> bool:
    """Some pixel far from gray (the images are drawn gray: colour is what was drawn)."""
    p = patch.reshape(-1, 3).astype(int)
    return bool((p.max(axis=1) - p.min(axis=1) > 60).any())


# ----------------------------------------------------------------------------- tests

def test_page_is_served_without_key_and_outside_the_schema(server):
    for path in ("/", "/ui", "/ui/"):
        r = httpx.get(server.url + path, timeout=30)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "<canvas id=\"canvas\"" in r.text
    for name, kind in (("app.js", "text/javascript"), ("draw.js", "text/javascript"),
                       ("style.css", "text/css")):
        r = httpx.get(f"{server.url}/ui/{name}", timeout=30)
        assert r.status_code == 200 and r.headers["content-type"].startswith(kind)
    assert httpx.get(server.url + "/ui/%2e%2e%2fsettings.py", timeout=30).status_code == 404
    assert httpx.get(server.url + "/ui/page.py", timeout=30).status_code == 404
    # the API behind it still needs the key
    assert httpx.get(server.url + "/v1/info", timeout=30).status_code == 401
    paths = httpx.get(server.url + "/openapi.json", timeout=30).json()["paths"]
    assert not {"/", "/ui", "/ui/", "/ui/{name}"} & set(paths)


def test_api_key_typed_once_and_kept_for_the_tab(browser, server, http):
    refused = httpx.get(server.url + "/v1/info", timeout=30).json()["error"]["message"]
    open_page(browser, server, key=None)
    wait(browser, lambda d: by_id(d, "error-message").text, 30, "the 401")
    assert by_id(browser, "error-message").text == refused
    assert by_id(browser, "key-panel").is_displayed()
    by_id(browser, "api-key").send_keys("wrong")
    by_id(browser, "key-save").click()
    wait(browser, lambda d: d.execute_script("return sessionStorage.getItem('a2pm.apiKey')")
         == "wrong", 10)
    wait(browser, lambda d: by_id(d, "error-message").text == refused, 30, "the 401 again")
    by_id(browser, "api-key").send_keys(KEY)
    by_id(browser, "key-save").click()
    choices_loaded(browser)
    assert not by_id(browser, "error").is_displayed()
    info = http.get("/v1/info").json()
    offered = browser.execute_script(
        "return ['matcher', 'area'].map(id => [...document.getElementById(id).options]"
        ".map(o => o.value))")
    assert offered[0] == info["matchers"]
    assert set(info["area_methods"]) <= set(offered[1])
    assert by_id(browser, "size").get_attribute("value") == str(info["defaults"]["size"])
    browser.refresh()  # the same tab: the key is kept, not asked again
    choices_loaded(browser)
    assert not by_id(browser, "error").is_displayed()
    assert browser.execute_script("return sessionStorage.getItem('a2pm.apiKey')") == KEY


def test_drawn_matches_are_the_apis(browser, server, http, pair):
    open_page(browser, server)
    choose(browser, "none", SIZE, files=pair)
    seen = run_match(browser)
    assert seen["state"] == "done", by_id(browser, "error-message").text
    # the ids in the page's request order (the list of uploads is in the order they finished:
    # the page sends both at once, and under load image 1's may come back first)
    answer = page_answer(browser)
    ids = [answer["image0"]["id"], answer["image1"]["id"]]
    assert sorted(page_ids(browser)) == sorted(ids)
    api = api_match(http, ids, {"matcher": MATCHER, "area": "none", "size": SIZE}).json()
    n = api["matches"]["count"]
    assert n > 50
    assert int(seen["matches"]) == n and int(seen["drawn"]) == n
    assert int(seen["inliers"]) == api["pose"]["n_inliers"]
    assert by_id(browser, "counts").text.startswith(f"{n} matches \u00b7 {n} drawn")
    assert int(seen["area-boxes"]) == 0

    # the lines end where the API's matches are
    picture, s, dx = canvas_pixels(browser), float(seen["scale"]), float(seen["dx"])
    p0, p1 = np.asarray(api["matches"]["points0"]), np.asarray(api["matches"]["points1"])
    for i in np.linspace(0, n - 1, 15).astype(int):
        for (x, y), off in ((p0[i], 0.0), (p1[i], dx)):
            u, v = int((x + 0.5) * s + off), int((y + 0.5) * s)
            assert coloured(picture[max(0, v - 1):v + 2, max(0, u - 1):u + 2]), (i, u, v)

    # thinned to 0: no colour on the canvas; inliers only: as many lines as inliers
    browser.execute_script("const t = document.getElementById('thin'); t.value = 0;"
                           "t.dispatchEvent(new Event('input'))")
    assert by_id(browser, "result").get_attribute("data-drawn") == "0"
    assert not coloured(canvas_pixels(browser))
    browser.execute_script(f"const t = document.getElementById('thin'); t.value = {n};"
                           "t.dispatchEvent(new Event('input'))")
    by_id(browser, "show-outliers").click()
    assert by_id(browser, "result").get_attribute("data-drawn") == str(api["pose"]["n_inliers"])


def test_invalid_size_shows_the_apis_error(browser, server, http, pair):
    open_page(browser, server)
    ids = [http.post("/v1/images", files={"image": open(p, "rb")}).json()["id"] for p in pair]
    expected = api_match(http, ids, {"matcher": MATCHER, "area": "none", "size": 5000})
    assert expected.status_code == 422
    choose(browser, "none", 5000, ids=ids)  # picked by id, typed out of range
    seen = run_match(browser)
    assert seen["state"] == "error"
    assert by_id(browser, "error-message").text == expected.json()["error"]["message"]
    assert "options.size" in by_id(browser, "error-detail").text


def test_dmesa_area_pairs_drawn_and_screenshot(browser, server, http, pair, tmp_path):
    open_page(browser, server)
    choose(browser, "dmesa", SIZE, files=pair)
    seen = run_match(browser, timeout=240)
    assert seen["state"] == "done", by_id(browser, "error-message").text
    api = page_answer(browser)  # a second DMESA request would cost seconds: the page's own
    assert api["settings"]["area"] == "dmesa" and api["settings"]["size"] == SIZE
    assert api["areas"], "DMESA found no area pair on this pair"
    assert int(seen["area-boxes"]) == len(api["areas"])
    # the proposals the support screen dropped: in the answer, drawn dashed
    assert "screened_out" in api and int(seen["screened"]) == len(api["screened_out"])
    assert len(api["areas"]) + len(api["screened_out"]) <= api["n_area_pairs"]
    assert int(seen["matches"]) == api["matches"]["count"]
    legend = browser.execute_script(
        "return [...document.querySelectorAll('#legend-areas li')].map(li => li.textContent)")
    assert len(legend) == len(api["areas"])
    for text, area in zip(legend, api["areas"]):
        assert f"{area['status']}, {area['matches']} matches" in text
    # each box's top-left corner is drawn in its pair's colour (the first pair: Okabe-Ito blue)
    picture, s = canvas_pixels(browser), float(seen["scale"])
    x0, y0 = (np.asarray(api["areas"][0]["box0"][:2]) + 0.5) * s
    corner = picture[int(y0) - 2:int(y0) + 3, int(x0) - 2:int(x0) + 3].reshape(-1, 3).astype(int)
    assert (np.abs(corner - np.array([0, 114, 178])).max(axis=1) <= 40).any(), corner
    shot = tmp_path / "ui.png"
    assert browser.save_screenshot(str(shot))
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] >= 1000
    if os.environ.get("A2PM_UI_SCREENSHOT"):  # where to copy it (docs/ui.png was made so)
        shutil.copyfile(shot, os.environ["A2PM_UI_SCREENSHOT"])
