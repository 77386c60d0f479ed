"""Fixtures of the LMM tests: a scripted server per test, and an environment with a recognisable fake key and no
real endpoint or cache directory of the user's."""

from __future__ import annotations

import pytest

from tests.lmm.server import ScriptedServer

#: The API key every LMM test runs with; no file, log line or message may ever contain it.
SECRET = "sk-test-3f1b9c0e-NEVER-WRITE-ME"


@pytest.fixture(autouse=True)
def lmm_env(monkeypatch, tmp_path):
    monkeypatch.setenv("OPENAI_API_KEY", SECRET)
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg-cache"))


@pytest.fixture
def serve():
    """``serve(responder)`` starts a ``ScriptedServer``; all are closed after the test."""
    servers = []

    def start(responder, max_seconds: float = 300.0) -> ScriptedServer:
        servers.append(ScriptedServer(responder, max_seconds))
        return servers[-1]

    yield start
    for s in servers:
        s.close()
