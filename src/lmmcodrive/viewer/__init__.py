"""The episode viewer: ``lmmcodrive view RUN_DIR`` writes ``viewer.html``, an interactive page of every recorded cell
of a run that opens from the file in any browser, with no server and no remote resource.

What it is made of (all beside ``viewer.html`` in the run directory, loaded with ``<script>`` tags, which a browser
allows from ``file://`` where it refuses ``fetch``):

* ``viewer.html``: the page and its code (``page.html`` and ``viewer.js`` of this package, inlined), and the list of
  the cells it can show.
* ``viewer/map-<name>.js``: a map's lanes (road and junction polygons, markings, centrelines), written once per map.
* ``episodes/<cell>/view.js``: one cell's recording: per frame the cars' states, task states, targets and the
  pending requests; per MPC round the plans, groups of graph evolution, gate holds, back-offs and one-way
  couplings; per frame the knots; the collisions; the rounds' and requests' tables; the model's decisions.

Numbers travel as typed arrays (float32, int16, uint8, int32), gzipped and in base64, never as JSON of floats;
the page inflates them with the browser's ``DecompressionStream``, draws on a canvas with cached ``Path2D`` lanes
and, between recorded rounds, interpolates the cars at the simulation's step.
"""

from __future__ import annotations

import base64
import gzip
import json
import math
import re
from importlib import resources
from pathlib import Path

import numpy as np

from lmmcodrive.config import ExperimentConfig
from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.frames import PLAN_STRIDE
from lmmcodrive.experiment.rundir import RunFiles, read_cell_config
from lmmcodrive.experiment.stats import number
from lmmcodrive.files import read_jsonl, read_rows, write_text
from lmmcodrive.maps import load_map
from lmmcodrive.maps.network import RoadNetwork
from lmmcodrive.render.bev import COLOURS
from lmmcodrive.snapshot import STATUS_NAMES

#: the arrays a recorded cell's frames.npz must hold for the viewer (recorded since the viewer exists)
ROUND_ARRAYS = ("plan", "group", "flags", "follow", "follow_count", "knot", "collisions", "route_start", "route_xy")


def _b64(a: np.ndarray, dtype) -> dict:
    """A typed array for the page: its bytes (little-endian) gzipped and in base64, with dtype and shape (the
    page inflates them with the browser's own ``DecompressionStream``)."""
    a = np.ascontiguousarray(np.asarray(a).astype(np.dtype(dtype).newbyteorder("<")))
    packed = gzip.compress(a.tobytes(), compresslevel=6, mtime=0)
    return {"dtype": np.dtype(dtype).name, "shape": list(a.shape), "gz": base64.b64encode(packed).decode()}


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def map_data(network: RoadNetwork) -> dict:
    """The lanes of ``network`` as the page draws them: for each lane segment its outline (left boundary, then the
    right one reversed), whether it is in a junction, its centreline, and its two markings."""
    outline, centre, offsets, c_offsets, junction, marks = [], [], [0], [0], [], []
    for seg in network.segments:
        left, right = seg.boundaries()
        poly = np.concatenate([left, right[::-1]])
        outline.append(poly)
        offsets.append(offsets[-1] + len(poly))
        centre.append(seg.xy)
        c_offsets.append(c_offsets[-1] + len(seg.xy))
        junction.append(int(seg.is_junction))
        marks.append([[seg.left.type, seg.left.color], [seg.right.type, seg.right.color]])
    xmin, ymin, xmax, ymax = network.bounds
    return {
        "name": network.name,
        "bounds": [float(xmin), float(ymin), float(xmax), float(ymax)],
        "outline": _b64(np.concatenate(outline) if outline else np.zeros((0, 2)), np.float32),
        "outline_offsets": _b64(offsets, np.int32),
        "centre": _b64(np.concatenate(centre) if centre else np.zeros((0, 2)), np.float32),
        "centre_offsets": _b64(c_offsets, np.int32),
        "junction": _b64(junction, np.uint8),
        "marks": marks,
    }


def _decisions(path: Path, cell: str) -> list[dict]:
    """The model's decisions of a cell (``lmm.jsonl``), as the page lists them."""
    out = []
    for x in read_jsonl(path):
        reasoning = None
        try:
            answer = json.loads(x.get("response") or "")
            reasoning = answer.get("reasoning") if isinstance(answer, dict) else None
        except (json.JSONDecodeError, TypeError):
            pass
        out.append(
            {
                "time": number(x.get("time")) if math.isfinite(number(x.get("time"))) else 0.0,
                "kind": x.get("kind"),
                "model": x.get("model"),
                "decision": x.get("decision"),
                "fallback": x.get("fallback"),
                "errors": x.get("errors") or [],
                "reasoning": reasoning if isinstance(reasoning, str) else None,
                "response": (x.get("response") or "")[:4000],
                "retrieved": x.get("retrieved") or [],
                "images": [f"episodes/{cell}/{p}" for p in x.get("images") or []],
                "latency": x.get("latency"),
            }
        )
    return out


def cell_data(run_dir: Path, cell: str, config: ExperimentConfig) -> dict:
    """One recorded cell as the page takes it (see the module docstring); ``ConfigError`` when it was not recorded
    (``render.record: false``) or was recorded before the viewer existed. ``config``: the cell's
    (``read_cell_config``)."""
    files = RunFiles(run_dir).cell(cell)
    if not files.frames.is_file():
        raise ConfigError(f"{cell}: no frames.npz (the cell ran with render.record: false)")
    try:
        with np.load(files.frames) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ConfigError(f"{files.frames}: damaged frames file, cannot be read ({exc})") from None
    missing = [k for k in ("time", "x", "status", *ROUND_ARRAYS) if k not in d]
    if missing:
        raise ConfigError(f"{files.frames}: recorded before the viewer (no {', '.join(missing)}); run the cell again")
    rounds = read_rows(files.rounds, missing_ok=True)
    requests = read_rows(files.requests, missing_ok=True)
    keys = ("time", "planner_s", "max_group", "groups", "min_gap", "iterations", "failed_solves", "retries")
    series = {k: [number(r.get(k)) for r in rounds] for k in keys}
    req_cols = ("id", "time", "origin_x", "origin_y", "destination_x", "destination_y", "vehicle", "assign_time",
                "pickup_time", "dropoff_time")  # fmt: skip
    length, width, offset = (float(v) for v in d["footprint"])
    meta = {
        "cell": cell,
        "map": Path(config.map.name).stem,
        "method": config.schedule.methods[0],
        "planner": config.planner.name,
        "grouping": config.planner.grouping if config.planner.name != "independent" else "",
        "dt": float(config.vehicle.dt),
        "round_dt": float(config.vehicle.dt * config.planner.execute),
        "plan_dt": float(config.vehicle.dt * PLAN_STRIDE),
        "vehicle_ids": [int(v) for v in d["vehicle_ids"]],
        "footprint": [length, width, offset],
        "status_names": list(STATUS_NAMES),
        "colours": {k: "#{:02x}{:02x}{:02x}".format(*v) for k, v in COLOURS.items()},  # the BEV's
        "rounds": series,
        "requests": [{k: number(r.get(k)) for k in req_cols} for r in requests],
        "decisions": _decisions(files.lmm_log, cell),
        "solve_status_names": [str(x) for x in d.get("status_names", [])],
    }
    arrays = {
        "time": _b64(d["time"], np.float32),
        "x": _b64(d["x"], np.float32),
        "status": _b64(d["status"], np.uint8),
        "target_xy": _b64(d["target_xy"], np.float32),
        "destination_xy": _b64(d["destination_xy"], np.float32),
        "request_ids": _b64(d["request_ids"], np.int32),
        "request_xy": _b64(d["request_xy"], np.float32),
        "request_wait": _b64(d["request_wait"], np.float32),
        "plan": _b64(d["plan"], np.float32),
        "group": _b64(d["group"], np.int16),
        "flags": _b64(d["flags"], np.uint8),
        "follow": _b64(d["follow"], np.int32),
        "follow_count": _b64(d["follow_count"], np.int32),
        "knot": _b64(d["knot"], np.int32),
        "collisions": _b64(d["collisions"], np.float32),
        "route_start": _b64(d["route_start"], np.int32),
        "route_xy": _b64(d["route_xy"], np.float32),
        "solve_iter": _b64(d.get("solve_iter", np.full(d["group"].shape, -1)), np.int16),
        "solve_status": _b64(d.get("solve_status", np.full(d["group"].shape, -1)), np.int16),
    }
    return {"meta": meta, "arrays": arrays}


def _asset(name: str) -> str:
    return resources.files("lmmcodrive.viewer").joinpath(name).read_text(encoding="utf-8")


def recorded_cells(run_dir: Path) -> list[str]:
    """The cells of a run that have frames, in the order of ``cells.csv`` (else by name)."""
    files = RunFiles(run_dir)
    order = [r["cell"] for r in read_rows(files.cells_csv, missing_ok=True)] or sorted(
        p.name for p in files.episodes.glob("*")
    )
    return [c for c in order if files.cell(c).frames.is_file()]


def viewable(run_dir: Path, cell: str) -> bool:
    """Whether a recorded cell holds what the viewer shows (cells recorded before the viewer existed do not)."""
    try:
        with np.load(RunFiles(run_dir).cell(cell).frames) as z:
            return all(k in z.files for k in ROUND_ARRAYS)
    except (OSError, ValueError, EOFError):
        return False


def write_viewer(run_dir: str | Path, cell: str | None = None) -> Path:
    """Write ``viewer.html`` for the run (every recorded cell, or only ``cell``) and the data files it loads; the
    page's path."""
    run_dir = Path(run_dir)
    files = RunFiles(run_dir)
    if not files.config.is_file():
        raise ConfigError(f"{run_dir}: not a run directory (no config.yaml)")
    cells = recorded_cells(run_dir)
    if cell is not None:
        if cell not in cells:
            known = ", ".join(cells[:8]) or "none"
            raise ConfigError(f"--episode {cell}: no recorded cell of that name in {run_dir} (recorded: {known})")
        cells = [cell]  # one that cannot be shown says why (cell_data)
    elif cells:
        cells = [c for c in cells if viewable(run_dir, c)]
        if not cells:
            raise ConfigError(f"{run_dir}: its episodes were recorded before the viewer existed; run them again")
    if not cells:
        raise ConfigError(f"{run_dir}: no recorded cell to show (render.record was off, or nothing finished)")
    maps: dict[str, str] = {}
    listed = []
    for name in cells:
        config = read_cell_config(run_dir, name)
        data = cell_data(run_dir, name, config)
        key = _safe(Path(config.map.name).stem)
        if key not in maps:
            network = load_map(config.map.name, step=config.map.step)
            rel = f"viewer/map-{key}.js"
            (run_dir / "viewer").mkdir(exist_ok=True)
            write_text(run_dir / rel, f"LMMV.registerMap({json.dumps(key)}, {json.dumps(map_data(network))});\n")
            maps[key] = rel
        data["meta"]["map_key"] = key
        write_text(files.cell(name).view, f"LMMV.registerCell({json.dumps(name)}, {json.dumps(data)});\n")
        m = data["meta"]
        listed.append({"cell": name, "map": key, "map_js": maps[key], "cell_js": f"episodes/{name}/view.js",
                       "label": f"{name} ({m['map']}, {len(m['vehicle_ids'])} CAVs)"})  # fmt: skip
    page = _asset("page.html").replace("/*VIEWER_JS*/", _asset("viewer.js"))
    page = page.replace("/*CELLS*/[]", json.dumps(listed).replace("</", "<\\/"))
    return write_text(files.viewer, page)
