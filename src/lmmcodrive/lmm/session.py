"""An episode's conversation with the model: cache, retries spent, repair, fallback, circuit breaker, spend guard,
and one ``lmm.jsonl`` line per call (DESIGN §7).

``LMMSession.ask`` takes a ``Prompt`` and a decoder (answer text -> decision, or ``AnswerError``) and returns an
``Outcome``: the decision, or the reason the caller's fallback must decide instead. It never raises for a bad or
missing answer; the simulation never stops because of the model. The only error it raises is ``ReplayMiss`` (replay
mode met a question it has no answer for), which stops the run with one line naming the episode, time and kind.

Flow of one decision:
1. Blocked? The circuit breaker is open (``max_failures`` consecutive failed calls, for ``cooldown`` simulated
   seconds) -> fallback ``circuit_open``, said once per episode in the log.
2. The answer: from the cache when it has the key (``replayed``: no call, no cost), else from the client (in
   ``replay`` mode a miss is ``ReplayMiss``) unless the run's spend guard is spent (``max_calls``, ``max_tokens``:
   fallback ``budget``, said once per run). A call that fails after its retries -> fallback ``call_failed``.
3. The decoder: an unusable answer gets one repair turn quoting the error (``kind: repair``); if that fails too,
   fallback under the repair's reason (``no_content``, ``no_json``, ``invalid``). A decoder may refuse an answer
   outright (reason ``empty``: nothing assigned while vehicles and requests wait), which is not repaired.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmmcodrive.config import LMMConfig
from lmmcodrive.errors import LMMError, ReplayMiss
from lmmcodrive.lmm.cache import AnswerCache, cache_key
from lmmcodrive.lmm.client import Completion, LMMClient
from lmmcodrive.lmm.images import data_url, image_tokens
from lmmcodrive.lmm.parse import AnswerError
from lmmcodrive.lmm.prompts import Template, load_template

log = logging.getLogger(__name__)

#: Fallback reasons, as counted in the metrics (``lmm_fallback_<reason>``).
CALL_REASONS = ("call_failed", "circuit_open", "budget")  # the model was not asked, or did not answer
ANSWER_REASONS = ("no_content", "no_json", "invalid", "empty")  # it answered, and nothing it said could be used
REASONS = CALL_REASONS + ANSWER_REASONS


@dataclass
class Prompt:
    """One question: ``kind`` (schedule, group), its template, the system and user text, and the images (PNG
    bytes and the key of the data each was drawn from), with the answer schema."""

    kind: str
    template: Template
    system: str
    user: str
    schema: dict | None = None
    images: list[tuple[bytes, str]] = field(default_factory=list)
    detail: str = "auto"
    scene: Any = None  # the WorldSnapshot the question is about (for retrieval; not sent)
    frames: list = field(default_factory=list)  # the frame of each image
    examples: list = field(default_factory=list)  # few-shot examples from memory (lmm.experience.Example)

    def _user_content(self, keyed: bool):
        if not self.images:
            return self.user
        parts: list[dict] = [{"type": "text", "text": self.user}]
        for png, key in self.images:
            url = f"image:{key}" if keyed else data_url(png)
            parts.append({"type": "image_url", "image_url": {"url": url, "detail": self.detail}})
        return parts

    def estimated_tokens(self) -> int:
        """The prompt's size in tokens as OpenAI counts it: a token per 4 characters of text, and each image by its
        tiles (``images.image_tokens``), few-shot examples included."""
        chars = len(self.system) + len(self.user)
        tokens = sum(image_tokens(png, self.detail) for png, _ in self.images)
        for ex in self.examples:
            chars += len(ex.user_text()) + len(ex.record["response"])
            tokens += image_tokens(ex.image, self.detail) if ex.image is not None else 0
        return tokens + math.ceil(chars / 4)

    def messages(self, keyed: bool = False) -> list[dict]:
        """Chat messages (system, a user/assistant pair per few-shot example, the question); ``keyed``: images
        replaced by their data keys (for hashing; a memory image by the hash of its stored bytes)."""
        out = [{"role": "system", "content": self.system}]
        for ex in self.examples:
            text = ex.user_text()
            if ex.image is None:
                out.append({"role": "user", "content": text})
            else:
                url = "memory-image:" + hashlib.sha256(ex.image).hexdigest() if keyed else data_url(ex.image)
                image = {"type": "image_url", "image_url": {"url": url, "detail": self.detail}}
                out.append({"role": "user", "content": [{"type": "text", "text": text}, image]})
            out.append({"role": "assistant", "content": ex.record["response"]})
        out.append({"role": "user", "content": self._user_content(keyed)})
        return out


@dataclass
class RunBudget:
    """The spend guard of one run: network calls and tokens used against their caps (cache hits are free)."""

    max_calls: int
    max_tokens: int
    calls: int = 0
    tokens: int = 0
    warned: bool = False

    def spent(self) -> bool:
        return self.calls >= self.max_calls or self.tokens >= self.max_tokens


@dataclass
class Outcome:
    """A decision (None: the fallback decides, for ``fallback``), the model's time spent on it [s] (recorded
    latency, also when replayed), and the number of calls it took."""

    decision: Any
    fallback: str | None
    latency: float
    calls: int


@dataclass
class _Stats:
    calls: int = 0
    network_calls: int = 0
    replayed: int = 0
    tokens: int = 0
    latencies: list = field(default_factory=list)
    fallbacks: Counter = field(default_factory=Counter)
    counts: Counter = field(default_factory=Counter)
    asked: Counter = field(default_factory=Counter)  # questions per kind (schedule, group)
    by_model: Counter = field(default_factory=Counter)  # those the model decided
    first_error: str = ""


def empty_metrics() -> dict:
    """The LMM metrics of an episode that made no call (every episode has the same keys)."""
    out = {
        "lmm_calls": 0,
        "lmm_replayed": 0,
        "lmm_tokens": 0,
        "lmm_latency_mean": 0.0,
        "lmm_latency_p90": 0.0,
        "lmm_fallbacks": 0,
    }
    out.update({f"lmm_fallback_{r}": 0 for r in REASONS})
    out.update({"lmm_unknown_ids": 0, "lmm_dropped": 0, "lmm_skipped_busy": 0})
    out.update({f"lmm_{k}_{w}": 0 for k in DECIDED for w in ("asked", "by_model")})
    out["lmm_first_error"] = ""
    return out


#: The kinds of question that decide something (a reflection decides nothing the run uses).
DECIDED = ("schedule", "group")


def model_share(metrics: dict, kind: str | None = None) -> tuple[int, int]:
    """(decided by the model, asked) over ``kind`` (None: both kinds) in an episode's metrics."""
    kinds = DECIDED if kind is None else (kind,)
    return (
        sum(int(metrics.get(f"lmm_{k}_by_model", 0)) for k in kinds),
        sum(int(metrics.get(f"lmm_{k}_asked", 0)) for k in kinds),
    )


def model_failed(metrics: dict) -> str | None:
    """Why an episode that asked the model got none of its decisions from it (None: it got some, or asked
    none): its results are the fallback's, not the model's."""
    made, asked = model_share(metrics)
    if asked == 0 or made > 0:
        return None
    first = metrics.get("lmm_first_error") or "every decision fell back"
    answered = first.split(":", 1)[0] in ANSWER_REASONS
    return f"no {'usable answer' if answered else 'answer'} from the model: {first}"


class LMMSession:
    """One episode's use of the model.

    Args:
        config: the ``lmm`` section.
        client: the endpoint (None in replay mode: the network is never touched).
        cache: the record/replay cache (None with ``cache_mode: off``).
        budget: the run's spend guard, shared by its episodes.
        episode: episode label for messages and log lines (e.g. ``lmm-ep3``).
        log_path: the episode's ``lmm.jsonl`` (None: no file).
    """

    def __init__(
        self,
        config: LMMConfig,
        client: LMMClient | None,
        cache: AnswerCache | None,
        budget: RunBudget,
        episode: str = "",
        log_path: Path | None = None,
        experience=None,
    ) -> None:
        if config.cache_mode == "replay" and cache is None:
            raise LMMError("replay needs a cache")
        if config.cache_mode != "replay" and client is None:
            raise LMMError("an LMM session needs a client unless it replays")
        self.config, self.client, self.cache, self.budget = config, client, cache, budget
        self.episode = episode
        self.experience = experience  # the episode's memory (lmm.experience.Experience), or None; read by lmm.decision
        self.decisions: list[dict] = []  # the usable decisions so far: kind, time, decision, shown, memory_id
        self.stats = _Stats()
        self._failures = 0
        self._open_until = -np.inf
        self._said_open = False
        self._log = log_path.open("a", encoding="utf-8") if log_path is not None else None
        self.image_dir: Path | None = None  # set: each question's images are saved there, named in its log lines
        self._shown: dict = {}
        self._retrieved: list[int] = []  # the memory records shown as examples in the question being asked
        self._memory_id: int | None = None  # the record its decision became

    @property
    def model(self) -> str:
        return self.client.model if self.client is not None else self.config.model

    @property
    def parameters(self) -> dict:
        if self.client is not None:
            return self.client.parameters
        c = self.config
        return {"temperature": c.temperature, "max_completion_tokens": c.max_completion_tokens}

    def count(self, what: str, n: int = 1) -> None:
        """Count ``what`` (``unknown_ids``, ``dropped``, ``skipped_busy``) for the metrics."""
        self.stats.counts[what] += n

    # -- one decision -----------------------------------------------------------------------------------------

    def blocked(self, time: float) -> bool:
        """Whether the circuit breaker is open at ``time``: a question now falls back without calling."""
        return time < self._open_until

    def ask(
        self,
        prompt: Prompt,
        time: float,
        decode: Callable[[str | None], Any],
        describe: Callable[[Any], Any] = lambda d: d,
        remember: Callable[[str, Any], int | None] | None = None,
    ) -> Outcome:
        """The decision for ``prompt`` at simulated ``time`` [s], or the fallback reason; ``describe`` turns a
        decision into what the log line shows (JSON-able). ``remember(answer text, decision)``, called once with a
        usable decision before its log line is written, returns the memory record it became (named in the line);
        ``lmm.decision.decide`` passes it (the session itself knows nothing of memory)."""
        self._shown = {}
        if prompt.kind in DECIDED:
            self.stats.asked[prompt.kind] += 1
        self._retrieved, self._memory_id = [], None
        if self.blocked(time):
            return self._fall_back(prompt, time, "circuit_open", 0.0, 0)
        self._retrieved = [ex.record["id"] for ex in prompt.examples]
        self._shown = {"prompt": prompt.user, "images": self._save_images(prompt)}
        messages, keyed = prompt.messages(), prompt.messages(keyed=True)
        kind, template = prompt.kind, prompt.template
        latency, calls = 0.0, 0
        while True:
            try:
                answer, replayed, key = self._answer(kind, template, time, messages, keyed, prompt.schema)
            except _BudgetSpent:
                return self._fall_back(prompt, time, "budget", latency, calls)
            except LMMError as exc:
                if isinstance(exc, ReplayMiss):
                    raise
                calls += 1
                self._failed(time)
                message = self.client.scrub(str(exc)) if self.client is not None else str(exc)
                self._write(kind, time, template, None, None, [message], "call_failed", None, False)
                return self._fall_back(prompt, time, "call_failed", latency, calls, logged=True, error=message)
            calls += 1
            latency += answer.latency
            self._failures = 0
            self._count_answer(answer, replayed)
            try:
                decision = decode(answer.text)
            except AnswerError as err:
                final = kind == "repair" or err.reason == "empty"
                reason = err.reason if final else None
                self._write(kind, time, template, key, answer, [str(err)], reason, None, replayed)
                if final:
                    return self._fall_back(prompt, time, err.reason, latency, calls, logged=True, error=str(err))
                repair = load_template("repair")
                text = repair.render(error=str(err))
                turn = [{"role": "assistant", "content": answer.text or ""}, {"role": "user", "content": text}]
                messages, keyed = messages + turn, keyed + turn
                kind, template = "repair", repair
                continue
            if remember is not None:
                self._memory_id = remember(answer.text or "", _jsonable(decision))
            shown = _jsonable(describe(decision))
            self._write(kind, time, template, key, answer, [], None, shown, replayed)
            if prompt.kind in DECIDED:
                self.stats.by_model[prompt.kind] += 1
            self.decisions.append(
                {
                    "kind": prompt.kind,
                    "time": time,
                    "decision": decision,
                    "shown": json.dumps(shown),
                    "memory_id": self._memory_id,
                }
            )
            return Outcome(decision, None, latency, calls)

    def _save_images(self, prompt: Prompt) -> list[str]:
        """Write the question's images into ``image_dir`` (once per image key); their file names."""
        if self.image_dir is None or self._log is None:
            return []
        self.image_dir.mkdir(parents=True, exist_ok=True)
        names = []
        for png, key in prompt.images:
            name = hashlib.sha256(str(key).encode()).hexdigest()[:20] + ".png"
            path = self.image_dir / name
            if not path.exists():
                path.write_bytes(png)
            names.append(f"{self.image_dir.name}/{name}")
        return names

    def _check_budget(self) -> None:
        if not self.budget.spent():
            return
        if not self.budget.warned:
            self.budget.warned = True
            log.warning(
                "the run's LMM spend guard is reached (lmm.max_calls %d, lmm.max_tokens %d): the fallback decides "
                "every question not in the cache from now on",
                self.budget.max_calls,
                self.budget.max_tokens,
            )
        raise _BudgetSpent

    def _failed(self, time: float) -> None:
        self._failures += 1
        if self._failures >= self.config.max_failures:
            self._open_until = time + self.config.cooldown
            self._failures = 0
            if not self._said_open:
                self._said_open = True
                log.warning(
                    "%s: %d LMM calls failed in a row at t = %.1f s; not calling the model for %.0f simulated s "
                    "(the fallback decides)",
                    self.episode,
                    self.config.max_failures,
                    time,
                    self.config.cooldown,
                )

    def _answer(self, kind, template, time, messages, keyed, schema) -> tuple[Completion, bool, str]:
        key = cache_key(self.model, self.parameters, template.label, keyed)
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                return Completion(**hit), True, key
        if self.config.cache_mode == "replay":
            where = self.cache.path if self.cache is not None else "the cache"
            raise ReplayMiss(
                f"replay: no recorded answer for {self.episode} at t = {time:.1f} s ({kind} decision) in {where}; "
                "record it first (--lmm-cache-mode record)"
            )
        self._check_budget()
        self.budget.calls += 1
        answer = self.client.complete(messages, schema, f"{kind}_decision")
        self.budget.tokens += answer.tokens
        self.stats.network_calls += 1
        if self.cache is not None:
            self.cache.put(key, self.model, kind, answer.__dict__)
        return answer, False, key

    def _count_answer(self, answer: Completion, replayed: bool) -> None:
        s = self.stats
        s.calls += 1
        s.replayed += int(replayed)
        s.tokens += answer.tokens
        s.latencies.append(answer.latency)

    def _fall_back(self, prompt, time, reason, latency, calls, logged: bool = False, error: str = "") -> Outcome:
        self.stats.fallbacks[reason] += 1
        if not self.stats.first_error:
            self.stats.first_error = f"{reason}: {error}" if error else reason
        if not logged:
            self._write(prompt.kind, time, prompt.template, None, None, [], reason, None, False)
        return Outcome(None, reason, latency, calls)

    # -- records ----------------------------------------------------------------------------------------------

    def _write(self, kind, time, template, key, answer, errors, fallback, decision, replayed) -> None:
        if self._log is None:
            return
        text = answer.text if answer is not None else None
        if text is not None and self.client is not None:
            text = self.client.scrub(text)
        line = {
            "kind": kind,
            "episode": self.episode,
            "time": round(float(time), 3),
            "model": self.model,
            "parameters": self.parameters,
            "template": template.name,
            "template_version": template.version,
            "messages_hash": key,
            "response": text,
            "decision": decision,
            "errors": [self.client.scrub(e) if self.client else e for e in errors],
            "fallback": fallback,
            "latency": round(answer.latency, 6) if answer is not None else None,
            "prompt_tokens": answer.prompt_tokens if answer is not None else None,
            "completion_tokens": answer.completion_tokens if answer is not None else None,
            "response_format": answer.response_format if answer is not None else None,
            "replayed": bool(replayed),
            "retrieved": list(self._retrieved),
            "memory_id": self._memory_id,
            "images": self._shown.get("images", []),
            "prompt": self._shown.get("prompt"),
        }
        self._log.write(json.dumps(line, sort_keys=False) + "\n")
        self._log.flush()

    def metrics(self) -> dict:
        """``lmm_*`` metrics of the episode so far (the keys of ``empty_metrics``)."""
        s = self.stats
        out = empty_metrics()
        lat = np.asarray(s.latencies, float)
        out.update(
            lmm_calls=s.calls,
            lmm_replayed=s.replayed,
            lmm_tokens=s.tokens,
            lmm_latency_mean=float(lat.mean()) if len(lat) else 0.0,
            lmm_latency_p90=float(np.percentile(lat, 90)) if len(lat) else 0.0,
            lmm_fallbacks=sum(s.fallbacks.values()),
        )
        for r, n in s.fallbacks.items():
            out[f"lmm_fallback_{r}"] = n
        for what in ("unknown_ids", "dropped", "skipped_busy"):
            out[f"lmm_{what}"] = s.counts[what]
        for k in DECIDED:
            out[f"lmm_{k}_asked"], out[f"lmm_{k}_by_model"] = s.asked[k], s.by_model[k]
        out["lmm_first_error"] = s.first_error
        return out

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


class _BudgetSpent(Exception):
    pass


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
