"""Reading a model's answer: the first complete JSON object in the text, and ids as the image shows them.

Nothing in an answer is ever evaluated. The extractor accepts a bare JSON object, one inside a Markdown code fence,
or one with prose around it; it scans at most ``MAX_ANSWER`` characters and returns the first ``{...}`` that
``json`` decodes to an object. Ids are accepted as the image labels them (``V3``, ``R12``, case and spaces aside)
or as integers (``3``, ``"3"``).
"""

from __future__ import annotations

import json
import re

#: Longest answer read [characters]; a longer one is cut (and usually fails to parse).
MAX_ANSWER = 64_000

_ID = re.compile(r"^\s*([A-Za-z]{0,8})\s*[-_#]?\s*(\d{1,9})\s*$")


class AnswerError(ValueError):
    """An answer that cannot be used; ``reason`` is the fallback reason it counts under."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def extract_json(text: str | None) -> dict:
    """The first complete JSON object in ``text``; ``AnswerError`` (reason ``no_json``) if there is none."""
    if not text or not text.strip():
        raise AnswerError("no_content", "the answer is empty")
    text = text[:MAX_ANSWER]
    decoder = json.JSONDecoder()
    start = text.find("{")
    while start != -1:
        try:
            value, _ = decoder.raw_decode(text, start)
        except json.JSONDecodeError:
            value = None
        if isinstance(value, dict):
            return value
        start = text.find("{", start + 1)
    raise AnswerError("no_json", "the answer contains no complete JSON object")


def parse_id(value, prefix: str) -> int:
    """An id written ``<prefix><n>`` (any case, optional space, dash or #) or as an integer; ``AnswerError``
    (reason ``invalid``) otherwise."""
    if isinstance(value, bool):
        raise AnswerError("invalid", f"{value!r} is not a {prefix} id")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str):
        m = _ID.match(value)
        if m and m.group(1).upper() in ("", prefix.upper()):
            return int(m.group(2))
    raise AnswerError("invalid", f"{value!r} is not a {prefix} id (expected e.g. {prefix}3)")
