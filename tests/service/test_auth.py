"""Keys with scopes (service/auth.py) on a real server: 401 without a key, 403 with the
wrong scope, through for the right one, on every route the OpenAPI document lists; the
keys file reloaded without a restart; bad keys files refuse to start."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from a2pm.errors import ConfigError
from service.auth import KeyRing, hash_key, parse_keys
from service_helpers import CHEAP, png, start_server

MATCH_KEY, ADMIN_KEY = "match-key-1", "admin-key-1"


@pytest.fixture(scope="module")
def keys_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("keys") / "keys.txt"
    path.write_text(f"# the service's keys\nmatch {hash_key(MATCH_KEY)}\n\n"
                    f"admin {hash_key(ADMIN_KEY)}\n")
    return path


@pytest.fixture(scope="module")
def server(tmp_path_factory, keys_file):
    s = start_server(tmp_path_factory, workers=1,
                     env={**CHEAP, "A2PM_API_KEYS_FILE": str(keys_file)})
    yield s
    s.stop()


def _call(url: str, method: str, path: str, key: str | None) -> httpx.Response:
    headers = {"X-API-Key": key} if key else {}
    return httpx.request(method, url + path.replace("{map_id}", "nowhere"), headers=headers,
                         timeout=60)


def test_every_route_has_a_scope_and_it_holds(server):
    doc = httpx.get(server.url + "/openapi.json", timeout=30).json()
    routes = [(path, method.upper(), op["x-a2pm-scope"])
              for path, ops in doc["paths"].items() for method, op in ops.items()
              if "x-a2pm-scope" in op]
    scoped = {path for path, _, _ in routes}
    assert {p for p in doc["paths"] if p.startswith("/v1/")} <= scoped  # none left open
    assert ("/v1/maps", "POST", "admin") in routes and ("/v1/localize", "POST", "match") in routes
    for path, method, scope in routes:
        assert _call(server.url, method, path, None).status_code == 401, path
        assert _call(server.url, method, path, "wrong").status_code == 401, path
        as_match = _call(server.url, method, path, MATCH_KEY)
        as_admin = _call(server.url, method, path, ADMIN_KEY)
        if scope == "admin":
            assert as_match.status_code == 403, (path, as_match.text)
            assert as_match.json()["error"]["code"] == "forbidden"
            assert "needs admin" in as_match.json()["error"]["message"]
        else:
            assert as_match.status_code not in (401, 403), (path, as_match.text)
        assert as_admin.status_code not in (401, 403), (path, as_admin.text)  # admin has all
    for path in ("/livez", "/readyz", "/metrics"):  # the probes stay open
        assert httpx.get(server.url + path, timeout=30).status_code == 200, path
    info = httpx.get(server.url + "/v1/info", headers={"X-API-Key": MATCH_KEY}, timeout=30)
    assert info.json()["auth"] is True


def test_a_match_with_a_match_key_and_a_key_added_while_serving(server, keys_file,
                                                                 synthetic_pair):
    a, b, _ = synthetic_pair
    files = {"image0": ("a.png", png(a)), "image1": ("b.png", png(b))}
    r = httpx.post(server.url + "/v1/match", files=files, headers={"X-API-Key": MATCH_KEY},
                   timeout=120)
    assert r.status_code == 200, r.text
    # a2pm keys new appends a hashed line; the service takes it at the next request
    new = subprocess.run([sys.executable, "-m", "a2pm.cli", "keys", "new", "--scope", "match",
                          "--file", str(keys_file)], capture_output=True, text=True, timeout=60)
    assert new.returncode == 0, new.stderr
    key = new.stdout.strip()
    assert key and key not in keys_file.read_text()  # the file holds its hash only
    r = httpx.get(server.url + "/v1/info", headers={"X-API-Key": key}, timeout=30)
    assert r.status_code == 200
    log = server.log_path.read_text() if getattr(server, "log_path", None) else ""
    assert key not in log and MATCH_KEY not in log  # keys are never logged
    # a broken rewrite is refused, the keys before stay
    keys_file.write_text(keys_file.read_text() + "superuser abc\n")
    r = httpx.get(server.url + "/v1/info", headers={"X-API-Key": key}, timeout=30)
    assert r.status_code == 200


def test_bad_keys_files_are_named_with_their_line(tmp_path):
    with pytest.raises(ConfigError, match=r"k\.txt line 2: unknown scope 'root'"):
        parse_keys(f"match {hash_key('a')}\nroot {hash_key('b')}\n", "k.txt")
    with pytest.raises(ConfigError, match=r"line 1: expected 'SCOPE SHA256'"):
        parse_keys("match\n", "k.txt")
    with pytest.raises(ConfigError, match="64 hex digits"):
        parse_keys("admin my-plain-key\n", "k.txt")
    with pytest.raises(ConfigError, match="cannot read"):
        KeyRing(keys_file=tmp_path / "missing.txt")
    with pytest.raises(ConfigError, match="empty"):
        KeyRing(key="")
    with pytest.raises(ConfigError, match="whitespace"):
        KeyRing(key="abc\n")
    ring = KeyRing(key="k")
    assert ring.scopes_of("k") == {"admin", "match"} and ring.scopes_of("x") is None
    assert ring.scopes_of(None) is None and not KeyRing().enabled
    # the service refuses to start on a malformed file, naming it and the line
    bad = tmp_path / "keys.txt"
    bad.write_text(f"match {hash_key('a')}\nadmin\n")
    run = subprocess.run([sys.executable, "-m", "a2pm.cli", "serve", "--port", "1"],
                         env={**__import__("os").environ, "A2PM_API_KEYS_FILE": str(bad)},
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and f"{bad} line 2" in run.stderr, run.stderr
