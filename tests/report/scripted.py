"""An experiment run through the CLI against the LMM tests' scripted server, for the page tests."""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from lmmcodrive.cli import main
from tests.lmm.conftest import SECRET
from tests.lmm.server import ScriptedServer, reading_model


def run_with_scripted_model(tmp: Path, experiment: dict, jobs: int) -> Path:
    """Run ``experiment`` (its ``base.lmm.base_url`` set to a scripted server that answers by reading the prompts)
    into ``tmp/run`` with ``--jobs jobs``, in the LMM tests' environment (a fake key, no user cache); the run
    directory."""
    server = ScriptedServer(reading_model, 300.0)
    old = {k: os.environ.get(k) for k in ("OPENAI_API_KEY", "XDG_CACHE_HOME", "OPENAI_BASE_URL")}
    os.environ.update(OPENAI_API_KEY=SECRET, XDG_CACHE_HOME=str(tmp / "xdg"))
    os.environ.pop("OPENAI_BASE_URL", None)
    try:
        base = experiment["base"]
        experiment = {**experiment, "base": {**base, "lmm": {**base.get("lmm", {}), "base_url": server.url}}}
        path = tmp / "exp.yaml"
        path.write_text(yaml.safe_dump(experiment))
        out = tmp / "run"
        assert main(["experiment", str(path), "--out", str(out), "--jobs", str(jobs)]) == 0
        return out
    finally:
        server.close()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
