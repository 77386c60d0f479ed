"""Per-round frames of an episode, stored compactly (``frames.npz``) and turned back into ``WorldSnapshot``s.

Frame 0 is the scene at t = 0 after the first requests are released and before any assignment (the paper's
"initial BEV"); frame k is the scene after k MPC rounds.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from lmmcodrive.errors import ConfigError
from lmmcodrive.maps.network import RoadNetwork
from lmmcodrive.sim.world import World
from lmmcodrive.snapshot import WorldSnapshot

_FIELDS = ("time", "x", "status", "target_xy", "destination_xy", "lanes")


class FrameLog:
    """Collects snapshots of a world, one per call of ``add``; the frames numbered in ``distance_frames`` also
    keep the route distances from free vehicles to requests (in memory, for the prompts of the Fig. 4 pair)."""

    def __init__(self, distance_frames: tuple[int, ...] = ()) -> None:
        self.frames: list[WorldSnapshot] = []
        self.distance_frames = distance_frames

    def add(self, world: World) -> None:
        self.frames.append(world.snapshot(with_distances=len(self.frames) in self.distance_frames))

    def save(self, path: Path) -> None:
        """Write the frames as arrays; pending requests are padded to the most pending at any frame."""
        if not self.frames:
            return
        r = max(len(f.request_ids) for f in self.frames)
        pad = lambda a, fill, shape: np.concatenate([a, np.full((r - len(a), *shape), fill)])  # noqa: E731
        first = self.frames[0]
        np.savez_compressed(
            path,
            **{k: np.stack([np.asarray(getattr(f, k)) for f in self.frames]) for k in _FIELDS},
            vehicle_ids=first.vehicle_ids,
            request_ids=np.stack([pad(f.request_ids, -1, ()) for f in self.frames]),
            request_xy=np.stack([pad(f.request_xy, np.nan, (2,)) for f in self.frames]),
            request_wait=np.stack([pad(f.request_wait, np.nan, ()) for f in self.frames]),
            footprint=np.array([first.vehicle_length, first.vehicle_width, first.center_offset]),
        )


def load_frames(path: Path, network: RoadNetwork) -> list[WorldSnapshot]:
    """The snapshots saved by ``FrameLog.save``, on ``network``; ``ConfigError`` naming the file when it is
    damaged (truncated, or not such an archive)."""

    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        missing = [k for k in (*_FIELDS, "vehicle_ids", "request_ids", "footprint") if k not in data]
        if missing:
            raise ValueError(f"no {', '.join(missing)}")
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, AttributeError) as exc:
        raise ConfigError(f"{path}: damaged frames file, cannot be read ({exc})") from None
    length, width, offset = (float(v) for v in data["footprint"])
    frames = []
    for k in range(len(data["time"])):
        keep = data["request_ids"][k] >= 0
        frames.append(
            WorldSnapshot(
                network=network,
                time=float(data["time"][k]),
                vehicle_ids=data["vehicle_ids"],
                x=data["x"][k],
                status=data["status"][k],
                target_xy=data["target_xy"][k],
                destination_xy=data["destination_xy"][k],
                lanes=data["lanes"][k],
                request_ids=data["request_ids"][k][keep],
                request_xy=data["request_xy"][k][keep],
                request_wait=data["request_wait"][k][keep],
                vehicle_length=length,
                vehicle_width=width,
                center_offset=offset,
            )
        )
    return frames
