"""The client against a real HTTP server: answers, answer-format negotiation, retries, timeouts, dead ports."""

from __future__ import annotations

import socket

import pytest

from lmmcodrive.errors import LMMError
from lmmcodrive.lmm.client import LMMClient, endpoint_host, redact_url
from tests.lmm.conftest import SECRET
from tests.lmm.server import Reply, error

MESSAGES = [{"role": "user", "content": "hello"}]
SCHEMA = {"type": "object", "properties": {"a": {"type": "integer"}}, "required": ["a"], "additionalProperties": False}


def _client(server, waits=None, **kw):
    kw.setdefault("retries", 3)
    return LMMClient(server.url, "scripted", sleep=(waits.append if waits is not None else lambda s: None), **kw)


def test_an_answer_comes_back_with_usage_and_the_schema_was_asked_for(serve):
    server = serve(lambda body, n: '{"a": 1}')
    answer = _client(server).complete(MESSAGES, SCHEMA)
    assert answer.text == '{"a": 1}' and answer.attempts == 1
    assert answer.prompt_tokens > 0 and answer.completion_tokens > 0
    body = server.requests[0]
    assert body["model"] == "scripted" and body["temperature"] == 0.0 and body["max_tokens"] == 1024
    assert body["response_format"]["type"] == "json_schema"
    assert body["response_format"]["json_schema"]["schema"] == SCHEMA
    assert server.headers[0]["authorization"] == f"Bearer {SECRET}"  # the key goes to the server, and only there


def test_a_server_that_refuses_json_schema_is_asked_with_json_object_then_plain_text(serve):
    def responder(body, n):
        kind = body.get("response_format", {}).get("type")
        if kind in ("json_schema", "json_object"):
            return error(400, f"response_format {kind} is not supported")
        return '{"a": 1}'

    server = serve(responder)
    client = _client(server)
    assert client.complete(MESSAGES, SCHEMA).text == '{"a": 1}'
    assert [b.get("response_format", {}).get("type") for b in server.requests] == ["json_schema", "json_object", None]
    client.complete(MESSAGES, SCHEMA)  # remembered: no more refused tries
    assert len(server.requests) == 4 and client.format == "text"


def test_429_is_retried_after_the_servers_retry_after(serve):
    server = serve(lambda body, n: error(429, "slow down", {"Retry-After": "2"}) if n < 2 else '{"a": 1}')
    waits = []
    answer = _client(server, waits).complete(MESSAGES, SCHEMA)
    assert answer.text == '{"a": 1}' and answer.attempts == 3
    assert waits == [2.0, 2.0]


def test_500_until_the_retries_run_out_is_one_error_with_exponential_jittered_waits(serve):
    server = serve(lambda body, n: error(500, "boom"))
    waits = []
    with pytest.raises(LMMError, match=r"failed after 4 tries: InternalServerError \(HTTP 500\)"):
        _client(server, waits, backoff=1.0).complete(MESSAGES, SCHEMA)
    assert len(server.requests) == 4 and len(waits) == 3
    for k, w in enumerate(waits):  # backoff * 2^k * [0.5, 1.5)
        assert 0.5 * 2**k <= w < 1.5 * 2**k


def test_errors_that_retrying_cannot_fix_fail_at_once(serve):
    server = serve(lambda body, n: error(401, "bad key"))
    with pytest.raises(LMMError, match="HTTP 401"):
        _client(server).complete(MESSAGES, SCHEMA)
    assert len(server.requests) == 1


def test_a_slow_answer_past_the_timeout_fails_as_a_timeout(serve):
    server = serve(lambda body, n: Reply(content='{"a": 1}', delay=1.5))
    with pytest.raises(LMMError, match="APITimeoutError"):
        _client(server, retries=0, timeout=0.3).complete(MESSAGES, SCHEMA)


def test_a_dead_port_fails_as_a_connection_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens once closed
    client = LMMClient(f"http://127.0.0.1:{port}/v1", "m", retries=1, sleep=lambda s: None)
    with pytest.raises(LMMError, match="APIConnectionError"):
        client.complete(MESSAGES, SCHEMA)


def test_an_empty_choice_list_is_an_answer_without_text(serve):
    server = serve(lambda body, n: Reply(choices=False))
    answer = _client(server).complete(MESSAGES, SCHEMA)
    assert answer.text is None


def test_a_server_echoing_the_key_does_not_put_it_in_the_error(serve):
    server = serve(lambda body, n: error(403, f"key {SECRET} is not allowed here"))
    with pytest.raises(LMMError) as err:
        _client(server).complete(MESSAGES, SCHEMA)
    assert SECRET not in str(err.value) and "<redacted>" in str(err.value)


def test_urls_lose_credentials_for_run_files():
    assert redact_url("https://user:pw@example.com:8443/v1?key=abc#x") == "https://example.com:8443/v1"
    assert endpoint_host("http://127.0.0.1:8000/v1") == "127.0.0.1:8000"
    assert endpoint_host(None) == "api.openai.com"
