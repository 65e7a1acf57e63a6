"""openapi.json is the app's own document, and a fuzzer driven by it finds no 5xx."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from service_helpers import CHEAP, start_server
from service.openapi import OPENAPI_PATH, openapi_text


def test_checked_in_openapi_is_fresh():
    assert OPENAPI_PATH.is_file(), "openapi.json is missing: run python -m service.openapi"
    assert OPENAPI_PATH.read_text() == openapi_text(), \
        "openapi.json is stale: run .venv/bin/python -m service.openapi"


def test_openapi_documents_routes_and_conventions():
    doc = json.loads(OPENAPI_PATH.read_text())
    assert {"/v1/match", "/v1/images", "/v1/info", "/livez", "/readyz", "/metrics"} <= set(doc["paths"])
    points = doc["components"]["schemas"]["MatchesOut"]["properties"]["points0"]["description"]
    assert "x right, y down" in points and "(0, 0)" in points
    responses = doc["paths"]["/v1/match"]["post"]["responses"]
    assert {"400", "401", "404", "413", "415", "422", "503", "504"} <= set(responses)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = start_server(tmp_path_factory, workers=1, env={**CHEAP, "A2PM_API_KEY": "k"})
    yield s
    s.stop()


def test_live_schema_matches_the_file(server):
    live = httpx.get(server.url + "/openapi.json", timeout=30).json()
    assert live == json.loads(OPENAPI_PATH.read_text())


def test_schemathesis_finds_no_server_error(server, tmp_path):
    st = Path(sys.executable).with_name("schemathesis")
    cmd = [str(st), "run", str(OPENAPI_PATH), "--url", server.url, "-H", "X-API-Key: k",
           "--checks", "not_a_server_error", "--max-examples", "8", "--seed", "1",
           "--no-shrink", "--generation-database", "none", "--request-timeout", "60",
           "--no-color", "--report-dir", str(tmp_path)]
    # in tmp_path: schemathesis and hypothesis keep their databases in the working directory
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
