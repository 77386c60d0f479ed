"""The client against a real HTTP server: answers, answer-format negotiation, retries, timeouts, dead ports."""

from __future__ import annotations

import contextlib
import socket
import threading

import pytest

from lmmcodrive.errors import ConfigError, LMMError
from lmmcodrive.lmm.client import LMMClient, check_base_url, endpoint_host, redact_url
from tests.lmm.conftest import SECRET
from tests.lmm.server import Reply, error, llama_cpp_python, llama_server, vllm_old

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


def test_a_5xx_saying_what_was_asked_is_not_supported_fails_at_once_with_the_servers_reason(serve):
    """llama.cpp's server answers an image it has no projector for with HTTP 500: the same answer at every try."""
    server = serve(llama_server(lambda body, n: '{"a": 1}'))
    image = [{"type": "text", "text": "hello"}, {"type": "image_url", "image_url": {"url": "data:image/png;base64,"}}]
    waits = []
    with pytest.raises(LMMError, match=r"after 1 tries: InternalServerError \(HTTP 500\): .*image input is not supp"):
        _client(server, waits).complete([{"role": "user", "content": image}], SCHEMA)
    assert len(server.requests) == 1 and waits == []
    assert _client(server).complete(MESSAGES, SCHEMA).text == '{"a": 1}'  # the same server answers text
    with pytest.raises(LMMError) as failed:
        _client(server).complete([{"role": "user", "content": image}], SCHEMA)
    assert str(failed.value).count("image input is not supported") == 1  # the reason once, not again in the body
    server = serve(lambda body, n: error(501, "the endpoint is disabled") if n == 0 else '{"a": 1}')
    with pytest.raises(LMMError, match="HTTP 501"):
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
    with pytest.raises(LMMError, match=f"connection refused at 127.0.0.1:{port}"):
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


def test_llama_cpp_pythons_500_naming_response_format_steps_down_and_is_remembered_per_endpoint(serve):
    server = serve(llama_cpp_python(lambda body, n: '{"a": 1}'))
    client = _client(server)
    answer = client.complete(MESSAGES, SCHEMA)
    assert answer.text == '{"a": 1}' and answer.response_format == "json_object"
    assert [b.get("response_format", {}).get("type") for b in server.requests] == ["json_schema", "json_object"]
    assert (
        "HTTP 500" in client.refused["json_schema"]
        and "Input should be 'text' or 'json_object'" in (client.refused["json_schema"])
    )
    _client(server).complete(MESSAGES, SCHEMA)  # a new client of the same endpoint and model starts where it worked
    assert [b.get("response_format", {}).get("type") for b in server.requests][2:] == ["json_object"]


def test_vllms_400_error_object_without_an_error_key_steps_down(serve):
    server = serve(vllm_old(lambda body, n: '{"a": 1}'))
    client = _client(server)
    assert client.complete(MESSAGES, SCHEMA).response_format == "json_object"
    assert "response_format" in client.refused["json_schema"] and "HTTP 400" in client.refused["json_schema"]


def test_a_bare_400_that_is_not_about_the_format_fails_with_its_own_reason_and_keeps_the_format(serve):
    server = serve(lambda body, n: error(400, "This model's maximum context length is 8192 tokens"))
    client = _client(server)
    with pytest.raises(LMMError, match="maximum context length"):
        client.complete(MESSAGES, SCHEMA)
    assert len(server.requests) == 2  # the next format tried once, then given up
    assert client.format == "json_schema" and client.refused == {}


def test_a_500_that_does_not_name_the_format_is_retried_not_stepped_down(serve):
    server = serve(lambda body, n: error(500, "CUDA out of memory") if n == 0 else '{"a": 1}')
    client = _client(server)
    assert client.complete(MESSAGES, SCHEMA).response_format == "json_schema" and client.refused == {}


def test_a_server_that_speaks_no_http_is_told_from_a_refused_connection():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]

        def banner():  # every connection, as a real SSH server answers (the client may connect more than once)
            while True:
                try:
                    conn, _ = s.accept()
                except OSError:  # the socket closed at the end of the test
                    return
                with conn:  # as sshd does: the banner first, then it reads what comes (no reset mid-request)
                    conn.sendall(b"SSH-2.0-OpenSSH_9.6\r\n")
                    conn.settimeout(3)  # until the request has been read whole (then a clean close)
                    with contextlib.suppress(OSError):
                        while conn.recv(65536):
                            pass

        t = threading.Thread(target=banner, daemon=True)
        t.start()
        client = LMMClient(f"http://127.0.0.1:{port}/v1", "m", retries=0, sleep=lambda s: None)
        with pytest.raises(LMMError, match=f"the server at 127.0.0.1:{port} does not speak HTTP"):
            client.complete(MESSAGES, SCHEMA)


@pytest.mark.parametrize("url", ["not a url", "http://", "ftp://host/v1", "http://[::1", "http://host:0/v1"])
def test_a_base_url_that_is_not_an_http_url_is_one_line_naming_it(url):
    with pytest.raises(ConfigError, match="--lmm-base-url"):
        check_base_url(url, "--lmm-base-url")
