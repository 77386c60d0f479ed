"""The dispatcher protocol: a ``DispatchSnapshot`` (``lmmcodrive.snapshot``) in, a partial assignment out.

A dispatcher returns ``{request_id: vehicle_id}``; ``validate_assignment`` rejects unknown ids, busy vehicles and a
vehicle used twice, so an LMM dispatcher can reuse it on parsed model output.
"""

from __future__ import annotations

from typing import Protocol

from lmmcodrive.errors import LMMCoDriveError
from lmmcodrive.snapshot import DispatchSnapshot


class AssignmentError(LMMCoDriveError):
    """A dispatcher returned an assignment that breaks the protocol."""


class Dispatcher(Protocol):
    """Anything with a ``name`` and ``assign(snapshot) -> {request_id: vehicle_id}``."""

    name: str

    def assign(self, snapshot: DispatchSnapshot) -> dict[int, int]: ...


def validate_assignment(snapshot: DispatchSnapshot, assignment: dict[int, int]) -> dict[int, int]:
    """Return ``assignment`` as plain ints, or raise ``AssignmentError`` saying what is wrong."""
    requests = {int(r) for r in snapshot.request_ids}
    vehicles = {int(v) for v in snapshot.vehicle_ids}
    used: set[int] = set()
    clean: dict[int, int] = {}
    for r, v in assignment.items():
        r, v = int(r), int(v)
        if r not in requests:
            raise AssignmentError(f"request {r} is not pending")
        if v not in vehicles:
            raise AssignmentError(f"vehicle {v} is not free")
        if v in used:
            raise AssignmentError(f"vehicle {v} is assigned twice")
        used.add(v)
        clean[r] = v
    return clean
