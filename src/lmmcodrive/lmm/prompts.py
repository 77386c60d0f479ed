"""Prompt templates: versioned text files in ``lmmcodrive/lmm/prompts`` (DESIGN §7).

Each file starts with ``version: <n>`` and a ``---`` line; the rest is a ``string.Template`` (``$name``
placeholders, all required). Every decision records its template's name and version, and both are part of the
record/replay key, so editing a template means raising its version.

The answer schemas (JSON Schema, strict: every property required, no others) are the forms the templates ask for.
"""

from __future__ import annotations

import functools
import string
from dataclasses import dataclass
from importlib import resources

from lmmcodrive.errors import ConfigError


@dataclass(frozen=True)
class Template:
    name: str
    version: int
    text: str

    @property
    def label(self) -> str:
        """``name/v<version>``, as logged and hashed."""
        return f"{self.name}/v{self.version}"

    def render(self, **values) -> str:
        try:
            return string.Template(self.text).substitute(**values)
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"prompt template {self.label}: missing or bad placeholder ({exc})") from None


@functools.cache
def load_template(name: str) -> Template:
    """The template ``<name>.txt`` of the package."""
    try:
        raw = resources.files("lmmcodrive.lmm").joinpath("prompts", f"{name}.txt").read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"no prompt template {name!r}") from None
    head, sep, body = raw.partition("\n---\n")
    if not sep or not head.startswith("version:"):
        raise ConfigError(f"prompt template {name!r}: must start with 'version: <n>' and a '---' line")
    return Template(name, int(head.split(":", 1)[1]), body.strip("\n"))


_ID = {"type": "string"}

SCHEDULE_SCHEMA = {
    "type": "object",
    "properties": {
        "reasoning": {"type": "string"},
        "assignments": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {"request": _ID, "vehicle": _ID},
                "required": ["request", "vehicle"],
                "additionalProperties": False,
            },
        },
    },
    "required": ["reasoning", "assignments"],
    "additionalProperties": False,
}

GROUP_SCHEMA = {
    "type": "object",
    "properties": {
        "reasoning": {"type": "string"},
        "groups": {"type": "array", "items": {"type": "array", "items": _ID}},
    },
    "required": ["reasoning", "groups"],
    "additionalProperties": False,
}

CHECK_SCHEMA = {
    "type": "object",
    "properties": {"vehicles": {"type": "integer"}},
    "required": ["vehicles"],
    "additionalProperties": False,
}
