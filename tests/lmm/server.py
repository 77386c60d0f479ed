"""A scripted OpenAI-compatible chat-completions server on 127.0.0.1 (standard library only) for the LMM tests.

``ScriptedServer(responder)`` answers ``POST /v1/chat/completions`` with whatever ``responder(body, n)`` returns
(``n``: 0-based index of the request) and ``GET /v1/models`` with one model. It runs in a daemon thread, stops on
``close()`` (or leaving its ``with`` block) and stops by itself after ``max_seconds``. Every request body and its
headers are kept in ``requests``.

Token usage is reported the way a server would, estimated: a token per 4 characters of text, and for each image
OpenAI's documented tile rule (scaled to fit 2048 px, shortest side to 768 px, 85 + 170 tokens per 512 px tile).

``reading_model`` is a stand-in that actually reads the prompt (the question after any few-shot examples): it
assigns each pending request to the nearest free vehicle by the distance table in the text, groups vehicles whose
positions in the text are within 25 m, and answers a reflection with a fixed lesson.
"""

from __future__ import annotations

import base64
import json
import math
import re
import struct
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Reply:
    """What the server sends: ``content`` (the answer text) in a normal completion, or a raw ``body`` (dict)
    with ``status``; ``delay`` seconds before answering; extra ``headers``; ``choices: False`` sends none."""

    content: str | None = None
    status: int = 200
    body: dict | None = None
    delay: float = 0.0
    headers: dict = field(default_factory=dict)
    choices: bool = True


def _image_tokens(url: str) -> int:
    try:
        png = base64.b64decode(url.split(",", 1)[1])
        w, h = struct.unpack(">II", png[16:24])
    except (IndexError, ValueError, struct.error):
        return 85
    scale = min(1.0, 2048 / max(w, h))
    w, h = w * scale, h * scale
    scale = min(1.0, 768 / min(w, h))
    w, h = w * scale, h * scale
    return 85 + 170 * math.ceil(w / 512) * math.ceil(h / 512)


def estimate_prompt_tokens(body: dict) -> int:
    chars, images = 0, 0
    for m in body.get("messages", []):
        content = m.get("content")
        if isinstance(content, str):
            chars += len(content)
        elif isinstance(content, list):
            for part in content:
                if part.get("type") == "text":
                    chars += len(part.get("text", ""))
                elif part.get("type") == "image_url":
                    images += _image_tokens(part["image_url"]["url"])
    return math.ceil(chars / 4) + images


def completion(body: dict, content: str | None, choices: bool = True) -> dict:
    out = {
        "id": "chatcmpl-test",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": body.get("model", "scripted"),
        "choices": [],
        "usage": {
            "prompt_tokens": estimate_prompt_tokens(body),
            "completion_tokens": math.ceil(len(content or "") / 4),
            "total_tokens": 0,
        },
    }
    if choices:
        out["choices"] = [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": content}}]
    out["usage"]["total_tokens"] = out["usage"]["prompt_tokens"] + out["usage"]["completion_tokens"]
    return out


class ScriptedServer:
    def __init__(self, responder, max_seconds: float = 300.0) -> None:
        self.responder = responder
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def _send(self, status: int, payload: dict, headers: dict | None = None) -> None:
                data = json.dumps(payload).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    for k, v in (headers or {}).items():
                        self.send_header(k, str(v))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout test)

            def do_GET(self):
                self._send(200, {"object": "list", "data": [{"id": "scripted", "object": "model"}]})

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                with server._lock:
                    n = len(server.requests)
                    server.requests.append(body)
                    server.headers.append({k.lower(): v for k, v in self.headers.items()})
                reply = server.responder(body, n)
                if isinstance(reply, str) or reply is None:
                    reply = Reply(content=reply)
                if reply.delay:
                    time.sleep(reply.delay)
                payload = reply.body if reply.body is not None else completion(body, reply.content, reply.choices)
                self._send(reply.status, payload, reply.headers)

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self._thread.start()
        self._timer = threading.Timer(max_seconds, self.close)
        self._timer.daemon = True
        self._timer.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def close(self) -> None:
        self._timer.cancel()
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> ScriptedServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def error(status: int, message: str, headers: dict | None = None, delay: float = 0.0) -> Reply:
    return Reply(
        status=status, body={"error": {"message": message, "type": "test"}}, headers=headers or {}, delay=delay
    )


# -- a model that reads the prompt ------------------------------------------------------------------------------


def user_text(body: dict) -> str:
    """The text of the last user message (its text part when it carries an image)."""
    for m in reversed(body.get("messages", [])):
        if m.get("role") != "user":
            continue
        content = m["content"]
        if isinstance(content, str):
            return content
        return " ".join(p.get("text", "") for p in content if p.get("type") == "text")
    return ""


def question_text(body: dict) -> str:
    """The text of the last user message that asks for a decision (after any few-shot examples; a repair turn
    refers back to it)."""
    for m in reversed(body.get("messages", [])):
        if m.get("role") != "user":
            continue
        content = m["content"]
        text = content if isinstance(content, str) else " ".join(p.get("text", "") for p in content if "text" in p)
        if '"assignments"' in text or '"groups"' in text or '"lesson"' in text:
            return text
    return ""


_NEAREST = re.compile(r"^(R\d+): (.*)$")


def read_distances(text: str) -> tuple[list[str], dict[str, list[float]]]:
    """The request columns and vehicle rows of the prompt's distance table (in the large-fleet form, a line per
    request with its nearest free vehicles; the pairs it does not list are unknown, ``inf``)."""
    lines = text.splitlines()
    for k, line in enumerate(lines):
        if line.startswith("Driving distance") and "nearest free vehicles" in line:
            known: dict[tuple[str, str], float] = {}
            cols = []
            for row in lines[k + 1 :]:
                m = _NEAREST.match(row)
                if not m:
                    break
                cols.append(m[1])
                for part in m[2].split(", "):
                    v, _, d = part.partition(" ")
                    if v.startswith("V") and d:
                        known[(v, m[1])] = float(d)
            vehicles = sorted({v for v, _ in known}, key=lambda v: int(v[1:]))
            return cols, {v: [known.get((v, r), float("inf")) for r in cols] for v in vehicles}
        if line.startswith("Driving distance"):
            cols = lines[k + 1].split()
            rows = {}
            for row in lines[k + 2 :]:
                parts = row.split()
                if not parts or not parts[0].startswith("V"):
                    break
                rows[parts[0]] = [float("inf") if p == "n/a" else float(p) for p in parts[1:]]
            return cols, rows
    return [], {}


def nearest_assignment(text: str) -> dict:
    cols, rows = read_distances(text)
    used_v, used_r, out = set(), set(), []
    pairs = sorted((d, v, cols[j]) for v, ds in rows.items() for j, d in enumerate(ds) if math.isfinite(d))
    for _, v, r in pairs:
        if v not in used_v and r not in used_r:
            used_v.add(v)
            used_r.add(r)
            out.append({"request": r, "vehicle": v})
    return {"reasoning": "nearest free vehicle first", "assignments": out}


_POS = re.compile(r"^(V\d+)(?:: \w+, at | \w+ )\((-?[\d.]+), (-?[\d.]+)\)", re.M)


def close_groups(text: str, reach: float = 25.0) -> dict:
    pos = {v: (float(x), float(y)) for v, x, y in _POS.findall(text)}
    ids = list(pos)
    parent = {v: v for v in ids}

    def root(v):
        while parent[v] != v:
            v = parent[v]
        return v

    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            if math.dist(pos[a], pos[b]) < reach:
                parent[root(b)] = root(a)
    groups: dict[str, list[str]] = {}
    for v in ids:
        groups.setdefault(root(v), []).append(v)
    return {"reasoning": "close vehicles together", "groups": [g for g in groups.values() if len(g) > 1]}


def reading_model(body: dict, n: int) -> str:
    """Answers scheduling, grouping and reflection prompts of lmmcodrive by reading their text."""
    text = question_text(body)
    if '"assignments"' in text:
        return json.dumps(nearest_assignment(text))
    if '"lesson"' in text:
        return json.dumps({"lesson": "keep crossing vehicles in one group earlier"})
    return json.dumps(close_groups(text))


# -- how real servers refuse an answer format ---------------------------------------------------------------------


def _format_type(body: dict) -> str | None:
    return (body.get("response_format") or {}).get("type")


def llama_cpp_python(responder):
    """llama-cpp-python 0.3.x's server (``python -m llama_cpp.server``): its request model takes
    ``response_format.type`` 'text' or 'json_object' only, and its error handler turns the validation error into
    HTTP 500 with an OpenAI-style ``error`` object."""

    def serve(body: dict, n: int):
        if _format_type(body) not in (None, "text", "json_object"):
            message = (
                "1 validation error for CreateChatCompletionRequest\nresponse_format.type\n  Input should be 'text' "
                f"or 'json_object' [type=literal_error, input_value='{_format_type(body)}', input_type=str]"
            )
            return Reply(
                status=500,
                body={"error": {"message": message, "type": "internal_server_error", "param": None, "code": None}},
            )
        return responder(body, n)

    return serve


def llama_server(responder):
    """llama.cpp's own server (``llama-server``, ``tools/server``) with a model loaded without its ``--mmproj``
    projector (a text-only model, or a vision model started without it): a message with an image part is answered
    with HTTP 500 and its error object, because the server raises a runtime error for it ("image input is not
    supported"), whatever the answer format; a JSON schema or ``json_object`` it takes (as a grammar)."""

    def serve(body: dict, n: int):
        for m in body.get("messages", []):
            content = m.get("content")
            if isinstance(content, list) and any(part.get("type") == "image_url" for part in content):
                message = (
                    "image input is not supported - hint: if this is unexpected, you may need to provide the mmproj"
                )
                return Reply(status=500, body={"error": {"code": 500, "message": message, "type": "server_error"}})
        return responder(body, n)

    return serve


def vllm_old(responder):
    """An older vLLM OpenAI server: 400 with its own error object (``"object": "error"`` at the top, no ``error``
    key) for a response_format type it does not know."""

    def serve(body: dict, n: int):
        if _format_type(body) == "json_schema":
            detail = (
                "[{'type': 'literal_error', 'loc': ('body', 'response_format', 'type'), 'msg': \"Input should be "
                "'text' or 'json_object'\", 'input': 'json_schema'}]"
            )
            return Reply(
                status=400,
                body={"object": "error", "message": detail, "type": "BadRequestError", "param": None, "code": 400},
            )
        return responder(body, n)

    return serve


def prose(responder, wrap: bool):
    """A server that ignores response_format and answers in prose: with ``wrap`` the JSON of ``responder`` inside a
    chatty answer with a fenced block (what small instruction models do), else prose alone."""

    def serve(body: dict, n: int):
        if not wrap:
            return "I would send the closest vehicle to each passenger, so that nobody waits for long."
        inner = responder(body, n)
        text = inner.content if isinstance(inner, Reply) else inner
        return f"Sure! Here is my answer.\n\n```json\n{text}\n```\n\nLet me know if you need anything else."

    return serve
