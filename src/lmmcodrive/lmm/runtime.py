"""What a run shares across its episodes for the model: the client, the record/replay cache, the spend guard.

``open_runtime`` checks, before any episode starts, that the model can be asked: an endpoint (``lmm.base_url``, or
``$OPENAI_BASE_URL``, or OpenAI's with ``$OPENAI_API_KEY``), unless the run replays from a cache, which needs no
endpoint and no key. Each episode that asks the model gets its own ``LMMSession`` (``session``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from lmmcodrive.config import LMMConfig, MemoryConfig
from lmmcodrive.errors import ConfigError
from lmmcodrive.lmm.cache import MODES, AnswerCache, default_cache_path
from lmmcodrive.lmm.client import LMMClient, check_base_url, endpoint_host, redact_url
from lmmcodrive.lmm.embed import make_embedder
from lmmcodrive.lmm.experience import Experience
from lmmcodrive.lmm.memory import MemoryStore, default_memory_path
from lmmcodrive.lmm.session import LMMSession, RunBudget


def validate_lmm(config: LMMConfig) -> None:
    """Reject ``lmm`` settings that cannot run, naming the dotted path."""
    checks = [
        (config.cache_mode in MODES, f"lmm.cache_mode: must be one of {', '.join(MODES)} (--lmm-cache-mode)"),
        (config.latency in ("wait", "simulated"), "lmm.latency: must be 'wait' or 'simulated'"),
        (config.group_every >= 1, "lmm.group_every: must be at least 1 (rounds between LMM grouping calls)"),
        (config.timeout > 0, "lmm.timeout: must be positive [s]"),
        (config.retries >= 0 and config.backoff >= 0, "lmm.retries and lmm.backoff: must be 0 or more"),
        (config.max_failures >= 1, "lmm.max_failures: must be at least 1"),
        (config.cooldown >= 0, "lmm.cooldown: must be 0 or more simulated seconds"),
        (config.max_calls >= 0 and config.max_tokens >= 0, "lmm.max_calls and lmm.max_tokens: must be 0 or more"),
        (64 <= config.image_size <= 4096, "lmm.image_size: must be 64..4096 px"),
        (config.prompt_budget >= 1000, "lmm.prompt_budget: at least 1000 tokens"),
        (config.detail in ("auto", "low", "high"), "lmm.detail: must be auto, low or high"),
        (config.frame_min > 0 and config.frame_margin >= 0, "lmm.frame_min must be positive, frame_margin >= 0"),
        (
            config.response_format in ("auto", "json_schema", "json_object", "text"),
            "lmm.response_format: must be auto, json_schema, json_object or text",
        ),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
    check_base_url(config.base_url or None, "lmm.base_url (--lmm-base-url)")


def resolve_base_url(config: LMMConfig) -> str | None:
    """The endpoint: ``lmm.base_url`` (flags and YAML land here), else ``$OPENAI_BASE_URL``, else None (OpenAI)."""
    return config.base_url or os.environ.get("OPENAI_BASE_URL") or None


@dataclass
class LMMRuntime:
    config: LMMConfig
    client: LMMClient | None
    cache: AnswerCache | None
    budget: RunBudget
    base_url: str | None
    experience: Experience | None = None

    def session(self, label: str, log_path: Path | None) -> LMMSession:
        return LMMSession(self.config, self.client, self.cache, self.budget, label, log_path, self.experience)

    def describe(self) -> dict:
        """For run.json: model, endpoint host (never the key, never URL credentials), cache and modes."""
        return {
            "model": self.config.model,
            "endpoint_host": None if self.client is None else endpoint_host(self.base_url),
            "base_url": None if self.client is None else redact_url(self.client.base_url),
            "cache": str(self.cache.path) if self.cache is not None else None,
            "cache_mode": self.config.cache_mode,
            "latency": self.config.latency,
            "group_every": self.config.group_every,
            "memory": None
            if self.experience is None
            else {
                "path": str(self.experience.store.path) if self.experience.store is not None else None,
                "retrieval": self.experience.config.retrieval,
                "embedder": self.experience.embedder_id,
                "top_k": self.experience.config.top_k,
                "reflect": self.experience.config.reflect,
            },
        }

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cache is not None:
            self.cache.close()
        if self.experience is not None and self.experience.store is not None:
            self.experience.store.close()


def open_runtime(
    config: LMMConfig, client: LMMClient | None = None, memory: MemoryConfig | None = None, run: str = ""
) -> LMMRuntime:
    """The run's client, cache and spend guard; ``ConfigError`` (one line) when the model cannot be asked."""
    validate_lmm(config)
    base_url = resolve_base_url(config)
    if config.cache_mode != "replay" and client is None:
        check_base_url(base_url, "lmm.base_url (--lmm-base-url)" if config.base_url else "$OPENAI_BASE_URL")
        if base_url is None and not os.environ.get("OPENAI_API_KEY"):
            raise ConfigError(
                "an LMM method or grouping needs an endpoint: --lmm-base-url URL (e.g. a local vLLM or Ollama "
                "server, .../v1) or OPENAI_API_KEY for OpenAI, or --lmm-cache-mode replay with a recorded cache"
            )
        c = config
        client = LMMClient(
            base_url,
            c.model,
            temperature=c.temperature,
            max_completion_tokens=c.max_completion_tokens,
            timeout=c.timeout,
            retries=c.retries,
            backoff=c.backoff,
            backoff_max=c.backoff_max,
            response_format=c.response_format,
        )
    if config.cache_mode == "replay":
        client = None
        path = Path(config.cache) if config.cache else default_cache_path()
        if not path.is_file():
            raise ConfigError(f"--lmm-cache-mode replay: no cache at {path} (record a run first)")
    cache = None
    if config.cache_mode != "off":
        cache = AnswerCache(config.cache or default_cache_path())
    experience = None
    if memory is not None and memory.retrieval != "off":
        replay = config.cache_mode == "replay"
        if memory.top_k < 0 or memory.outcome_window < 0 or memory.reflect_window < 0:
            raise ConfigError("memory.top_k, memory.outcome_window and memory.reflect_window: must be 0 or more")
        embedder = None if replay else make_embedder(memory.retrieval, memory.swin_model)
        store = None if replay else MemoryStore(memory.path or default_memory_path(), memory.capacity)
        experience = Experience(memory, store, embedder, cache, replay, run)
    budget = RunBudget(config.max_calls, config.max_tokens)
    return LMMRuntime(config, client, cache, budget, base_url, experience)
