"""Settings: embedded defaults, A2PM_* overrides, and bad values refused by `a2pm serve`."""

from __future__ import annotations

import subprocess
import sys

import pytest

from a2pm.pipeline import Pipeline
from service.settings import Settings, default_workers


def test_defaults_and_environment(monkeypatch):
    s = Settings()
    assert s.workers == default_workers() and s.area == "auto" and s.api_key is None
    assert (s.area, s.matcher, s.estimator) == tuple(
        Pipeline.default_conf[k] for k in ("area", "matcher", "estimator"))
    monkeypatch.setenv("A2PM_QUEUE_SIZE", "5")
    monkeypatch.setenv("A2PM_API_KEY", "abc")
    monkeypatch.setenv("A2PM_WORKERS", "1")
    s = Settings()
    assert (s.queue_size, s.api_key, s.workers) == (5, "abc", 1)
    assert s.torch_threads() == default_workers()
    assert Settings(workers=default_workers() * 2).torch_threads() == 1


@pytest.mark.parametrize("env,needle", [({"A2PM_WORKERS": "0"}, "A2PM_WORKERS"),
                                        ({"A2PM_MATCHER": "superglue"}, "allowed: sift")])
def test_serve_refuses_bad_settings_in_one_line(env, needle):
    import os
    run = subprocess.run([sys.executable, "-c", "import sys; from a2pm.cli import main; sys.exit(main())",
                          "serve", "--port", "1"], env={**os.environ, **env},
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and needle in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
