"""One client for OpenAI-compatible chat completions with images (DESIGN §7), on the ``openai`` SDK.

GPT-4o, and local vision models served by vLLM, Ollama or llama.cpp, speak the same protocol. The client sends a
list of messages whose image parts are PNG data URLs, asks for JSON, and returns the answer's text with its token
usage and latency. It does its own retrying (the SDK's is switched off so that every try is counted): timeouts,
connection errors, 408/409/429 and 5xx are tried again after ``backoff * 2^k`` seconds with jitter, or after the
server's ``Retry-After`` when it sends one, at most ``backoff_max``; other errors (401, 404, a bad request that is not
about the answer format) fail at once, and so do a 501/505 and a 5xx whose message says that what was asked is not
supported (llama.cpp's server answers an image sent to a model without its ``--mmproj`` projector with HTTP 500,
"image input is not supported": the same answer however often it is asked). A call that fails after its retries
raises ``LMMError``.

JSON output: ``response_format: auto`` asks for a JSON schema first; a server that refuses it is asked again with
``json_object``, then with no format at all. A refusal is an error whose text names the parameter
(``response_format``, ``json_schema``, ...), whatever its status: llama.cpp's Python server answers a JSON schema
with HTTP 500 and a validation error, vLLM with 400 and ``{"object": "error"}``, others with 422; a bare 400 or 422
is tried one level lower too. The level that worked is remembered per endpoint and model for the life of the
process (every client of a run starts there), and ``refused`` keeps each refused format with the server's reason.

The API key comes from ``$OPENAI_API_KEY`` (or the ``api_key`` argument), never from a config file; local servers
need none. No message, exception or log line of this module contains it.
"""

from __future__ import annotations

import email.utils
import logging
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit

from lmmcodrive.errors import ConfigError, LMMError

log = logging.getLogger(__name__)

#: The answer formats, strictest first.
FORMATS = ("json_schema", "json_object", "text")
#: Where the SDK sends requests without a base URL.
OPENAI_URL = "https://api.openai.com/v1"
#: Key sent to servers that need none (the SDK insists on one).
NO_KEY = "no-key"
#: Words in a refusal that say it is about the answer format.
_FORMAT_WORDS = ("response_format", "json_schema", "json_object", "guided_json", "structured output", "grammar")
#: Words in a 5xx that say the server cannot do what was asked (not that it failed this time).
_UNSUPPORTED_WORDS = ("not supported", "unsupported", "not implemented")
#: The answer format that worked, per (endpoint, model), for this process.
_NEGOTIATED: dict[tuple[str, str], str] = {}


def check_base_url(url: str | None, source: str = "lmm.base_url") -> None:
    """``ConfigError`` naming ``source`` unless ``url`` is an http(s) URL with a host (None: OpenAI's)."""
    if url is None:
        return
    try:
        parts = urlsplit(url)
        port_ok = parts.port is None or parts.port > 0
    except ValueError as exc:
        raise ConfigError(f"{source}: not a URL ({exc}): {redact_url_safe(url)!r}") from None
    if parts.scheme not in ("http", "https") or not parts.hostname or not port_ok:
        raise ConfigError(
            f"{source}: need an http:// or https:// URL with a host, like http://127.0.0.1:8000/v1; got "
            f"{redact_url_safe(url)!r}"
        )


def redact_url_safe(url: str) -> str:
    """``redact_url`` for any string: one that does not parse as a URL is cut at its first ``@``."""
    try:
        return redact_url(url) or url
    except ValueError:
        return url.rsplit("@", 1)[-1][:200]


def redact_url(url: str | None) -> str | None:
    """``url`` without user info, query and fragment (what may go into run files)."""
    if not url:
        return url
    parts = urlsplit(url)
    host = parts.hostname or ""
    if parts.port:
        host = f"{host}:{parts.port}"
    return urlunsplit((parts.scheme, host, parts.path, "", ""))


def endpoint_host(url: str | None) -> str:
    """The host (and port) of an endpoint, for run.json."""
    parts = urlsplit(url or OPENAI_URL)
    return f"{parts.hostname}:{parts.port}" if parts.port else str(parts.hostname)


@dataclass(frozen=True)
class Completion:
    """One answer: its text (None when the server sent no choice or no content), token usage as the server
    reported it (0 where it did not), latency of the successful try [s], the answer format used, tries made."""

    text: str | None
    prompt_tokens: int
    completion_tokens: int
    latency: float
    response_format: str
    attempts: int
    server_model: str | None = None

    @property
    def tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens


def _retry_after(exc) -> float | None:
    response = getattr(exc, "response", None)
    headers = getattr(response, "headers", None)
    if not headers:
        return None
    ms = headers.get("retry-after-ms")
    if ms:
        try:
            return float(ms) / 1000.0
        except ValueError:
            pass
    value = headers.get("retry-after")
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        return max(0.0, when.timestamp() - time.time())


class LMMClient:
    """Chat completions against one endpoint and model.

    Args:
        base_url: ``.../v1`` of an OpenAI-compatible server (None: OpenAI).
        model: model name.
        api_key: the key (None: ``$OPENAI_API_KEY``; none at all is fine for local servers).
        temperature, max_completion_tokens, timeout, retries, backoff, backoff_max, response_format: as in
            ``config.LMMConfig``.
        sleep, rng: injectable for tests (how back-off waits and jitters).
        fresh: negotiate the answer format from the strictest, whatever worked before (``lmm check``).
    """

    def __init__(
        self,
        base_url: str | None,
        model: str,
        api_key: str | None = None,
        temperature: float = 0.0,
        max_completion_tokens: int = 1024,
        timeout: float = 60.0,
        retries: int = 3,
        backoff: float = 1.0,
        backoff_max: float = 30.0,
        response_format: str = "auto",
        sleep: Callable[[float], None] = time.sleep,
        rng: random.Random | None = None,
        fresh: bool = False,
    ) -> None:
        import openai

        if response_format not in ("auto", *FORMATS):
            raise ConfigError(f"lmm.response_format: must be auto, {', '.join(FORMATS)}; got {response_format!r}")
        if timeout <= 0 or retries < 0 or backoff < 0:
            raise ConfigError("lmm.timeout must be positive, lmm.retries and lmm.backoff at least 0")
        self._openai = openai
        self.base_url = base_url or OPENAI_URL
        self.model = model
        key = api_key if api_key is not None else os.environ.get("OPENAI_API_KEY")
        self._secret = key or None
        self._client = openai.OpenAI(base_url=self.base_url, api_key=key or NO_KEY, timeout=timeout, max_retries=0)
        self.temperature = temperature
        self.max_completion_tokens = max_completion_tokens
        self.retries, self.backoff, self.backoff_max = retries, backoff, backoff_max
        self._negotiate = response_format == "auto"
        start = "json_schema" if fresh else _NEGOTIATED.get((self.base_url, model), "json_schema")
        self.format = start if self._negotiate else response_format
        self.refused: dict[str, str] = {}  # answer format -> the server's reason
        self._sleep = sleep
        self._rng = rng or random.Random()

    @property
    def parameters(self) -> dict:
        """What, besides the messages, decides the answer (part of the cache key)."""
        return {"temperature": self.temperature, "max_completion_tokens": self.max_completion_tokens}

    def scrub(self, text: str) -> str:
        """``text`` with the API key, should it appear, replaced."""
        if self._secret and self._secret in text:
            text = text.replace(self._secret, "<redacted>")
        return text

    def _describe(self, exc: Exception) -> str:
        status = getattr(exc, "status_code", None)
        if isinstance(exc, self._openai.APIConnectionError) and not isinstance(exc, self._openai.APITimeoutError):
            return self.scrub(_connection_problem(exc, endpoint_host(self.base_url)))
        message = " ".join(_error_text(exc).split())
        kind = type(exc).__name__
        text = f"{kind} (HTTP {status}): {message}" if status else f"{kind}: {message}"
        return self.scrub(text[:400])

    def _format_kwargs(self, schema: dict | None, schema_name: str) -> dict:
        if self.format == "json_schema" and schema is not None:
            return {
                "response_format": {
                    "type": "json_schema",
                    "json_schema": {"name": schema_name, "schema": schema, "strict": True},
                }
            }
        if self.format in ("json_schema", "json_object"):
            return {"response_format": {"type": "json_object"}}
        return {}

    def _retryable(self, exc: Exception) -> bool:
        o = self._openai
        if isinstance(exc, (o.APITimeoutError, o.APIConnectionError)):
            return True
        status = getattr(exc, "status_code", None)
        if status is None or status in (501, 505):
            return False
        if status >= 500:
            return not any(w in _error_text(exc).lower() for w in _UNSUPPORTED_WORDS)
        return status in (408, 409, 429)

    def _about_format(self, exc: Exception) -> bool | None:
        """True: a refusal naming the answer format; None: a bare 400/422 (maybe the format); False: other."""
        status = getattr(exc, "status_code", None)
        if status is None or self.format == "text" or not self._negotiate:
            return False
        if any(w in _error_text(exc).lower() for w in _FORMAT_WORDS):
            return True
        return None if status in (400, 422) else False

    def _step_down(self, exc: Exception) -> None:
        lower = FORMATS[FORMATS.index(self.format) + 1]
        reason = self._describe(exc)
        log.info("the server refused response_format %s (%s); trying %s", self.format, reason, lower)
        self.refused[self.format] = reason
        self.format = lower

    def complete(self, messages: list[dict], schema: dict | None = None, schema_name: str = "answer") -> Completion:
        """Send ``messages`` (OpenAI chat format, images as data URLs); the answer or ``LMMError``."""
        attempts = 0
        failures = 0
        tried_from = None  # the format before a step down on a bare 400/422 (back to it if the lower one fails)
        while True:
            attempts += 1
            t = time.perf_counter()
            try:
                response = self._client.chat.completions.create(
                    model=self.model,
                    messages=messages,
                    temperature=self.temperature,
                    max_tokens=self.max_completion_tokens,
                    **self._format_kwargs(schema, schema_name),
                )
            except self._openai.APIError as exc:
                about = self._about_format(exc)
                if about or (about is None and tried_from is None):
                    if about is None:
                        tried_from = self.format
                    self._step_down(exc)
                    continue
                if tried_from is not None and about is not False:  # the bare refusal was not about the format
                    level = FORMATS.index(tried_from)
                    self.refused = {k: v for k, v in self.refused.items() if FORMATS.index(k) < level}
                    self.format = tried_from
                if not self._retryable(exc) or failures >= self.retries:
                    raise LMMError(
                        f"LMM call to {endpoint_host(self.base_url)} failed after {attempts} "
                        f"tries: {self._describe(exc)}"
                    ) from None
                wait = _retry_after(exc)
                if wait is None:
                    wait = self.backoff * 2**failures * (0.5 + self._rng.random())
                wait = min(wait, self.backoff_max)
                failures += 1
                log.info(
                    "LMM call failed (%s); try %d of %d in %.2f s",
                    self._describe(exc),
                    failures + 1,
                    self.retries + 1,
                    wait,
                )
                self._sleep(wait)
                continue
            latency = time.perf_counter() - t
            if self._negotiate:
                _NEGOTIATED[(self.base_url, self.model)] = self.format
            usage = getattr(response, "usage", None)
            choices = getattr(response, "choices", None) or []
            text = None
            if choices:
                message = choices[0].message
                text = message.content if message is not None else None
            return Completion(
                text=text,
                prompt_tokens=int(getattr(usage, "prompt_tokens", 0) or 0),
                completion_tokens=int(getattr(usage, "completion_tokens", 0) or 0),
                latency=latency,
                response_format=self.format,
                attempts=attempts,
                server_model=getattr(response, "model", None),
            )

    def close(self) -> None:
        self._client.close()


def _error_text(exc: Exception) -> str:
    """An API error's message and body as text (vLLM's ``{"object": "error", "message": ...}`` has no ``error``)."""
    parts = [str(getattr(exc, "message", None) or exc)]
    body = getattr(exc, "body", None)
    said = body.get("message") if isinstance(body, dict) else None  # the error object, whose message the SDK quotes
    if body is not None and str(body) not in parts[0] and not (isinstance(said, str) and said and said in parts[0]):
        parts.append(str(body))
    return " ".join(parts)


def _connection_problem(exc: BaseException, host: str) -> str:
    """What went wrong under an ``APIConnectionError``, from the exceptions it was raised from."""
    chain, seen = [], set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        chain.append(e)
        e = e.__cause__ or e.__context__
    names = {type(x).__name__ for x in chain}
    root = str(chain[-1]).splitlines()[0] if str(chain[-1]) else type(chain[-1]).__name__
    if "ConnectionRefusedError" in names or "refused" in root.lower():
        return f"connection refused at {host} (nothing listens there)"
    if "gaierror" in names or "name or service not known" in root.lower() or "nodename" in root.lower():
        return f"cannot resolve the host of {host} ({root})"
    if "SSLError" in names or "SSL" in root:
        return f"TLS failed with {host} ({root}; an http:// server asked over https://?)"
    if "RemoteProtocolError" in names or "LocalProtocolError" in names:
        return f"the server at {host} does not speak HTTP ({root})"
    return f"cannot connect to {host} ({type(chain[-1]).__name__}: {root})"
