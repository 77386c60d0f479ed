"""``report.html``: one page with everything a run measured, that opens offline from the run directory.

Tables and plots are inline (plots are PNG data URIs, also saved under ``plots/``); the Fig. 4 BEV pair, the
animation and the images the model was shown are files of the run directory that the page links, so the page
stays small. Sections: Table I for every setting (map, fleet size, planner, grouping), means with 95 % confidence
intervals and paired differences between methods, wait and completion time distributions, the graph-evolution
ablation (planner time per MPC round per grouping, model latency apart, collisions, grouping recall), per-round
timing over an episode, the Fig. 4 pair, the animation, and for LMM runs every decision with its image, prompt,
answer, retrieved examples, fallback, tokens and latency.
"""

from __future__ import annotations

import base64
import dataclasses
import functools
import html
import io
import json
import math
import multiprocessing
from collections import defaultdict
from pathlib import Path

from lmmcodrive.errors import ConfigError
from lmmcodrive.experiment.frames import load_frames
from lmmcodrive.experiment.rundir import RunFiles, read_cell_config, read_run_config
from lmmcodrive.experiment.runner import Aside, Feed, FollowUp, Helper
from lmmcodrive.experiment.stats import cell_text, number
from lmmcodrive.experiment.tables import NAMES, method_label
from lmmcodrive.files import read_json, read_jsonl, read_rows, read_yaml, write_text
from lmmcodrive.lmm.integrator import schedule_prompt
from lmmcodrive.maps import load_map
from lmmcodrive.render.animate import GifFrames, gif_palette, write_animation
from lmmcodrive.render.bev import BEVConfig, BEVRenderer
from lmmcodrive.viewer import recorded_cells, viewable, write_viewer

INLINE_BYTES = 40_000_000  # pictures are inlined into report.html up to this total; beyond it, linked
ANIMATION_FRAMES = 300  # at most this many frames in the report's animation (every k-th round)
ANIMATION_SIZE = 360


def _fmt(v, digits: int = 2) -> str:
    return html.escape(cell_text(v, digits))


def _e(text) -> str:
    return html.escape(str(text))


class _Page:
    def __init__(self, run_dir: Path, helper: Helper | None = None) -> None:
        self.run_dir = run_dir
        self.helper = helper
        self.pending: list[tuple] = []  # figures not yet in ``parts`` (``plot``, ``settle``)
        self.parts: list[str] = []
        self.plots = RunFiles(run_dir).plots
        self.inlined = 0
        self.linked: list[str] = []

    def image(self, path: Path, alt: str, attrs: str = "") -> str:
        """An ``<img>`` of the file ``path`` (in the run directory): inlined as a data URI while the page's pictures
        stay under ``INLINE_BYTES``, else linked by its path in the run directory (and counted in ``linked``)."""
        mime = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}.get(
            path.suffix.lower(), "application/octet-stream"
        )
        size = path.stat().st_size
        if self.inlined + size <= INLINE_BYTES:
            self.inlined += size
            src = f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")
        else:
            src = _e(path.relative_to(self.run_dir).as_posix())
            self.linked.append(src)
        return f'<img {attrs + " " if attrs else ""}src="{src}" alt="{_e(alt)}">'

    def h(self, level: int, text: str, anchor: str | None = None) -> None:
        a = f' id="{_e(anchor)}"' if anchor else ""
        self.parts.append(f"<h{level}{a}>{_e(text)}</h{level}>")

    def p(self, text: str) -> None:
        self.parts.append(f"<p>{text}</p>")

    def raw(self, text: str) -> None:
        self.parts.append(text)

    def plot(self, kind: str, data: dict, name: str, caption: str) -> None:
        """The figure ``kind`` of ``data`` (``draw_plot``) as plots/<name>.png, inlined here: drawn by the helper
        process when there is one (the page goes on meanwhile; ``settle`` puts the pictures in), else now."""
        self.plots.mkdir(exist_ok=True)
        path = self.plots / f"{name}.png"
        ticket = None
        if self.helper is not None:
            ticket = self.helper.submit(draw_plot, (str(path), kind, data))
        else:
            draw_plot(str(path), kind, data)
        self.pending.append((len(self.parts), path, ticket, name, caption))
        self.parts.append("")

    def settle(self) -> None:
        """Put the figures drawn so far into the page, in their places (waiting for the helper's)."""
        for index, path, ticket, name, caption in self.pending:
            if ticket is not None:
                self.helper.result(ticket)
            data = path.read_bytes()
            self.inlined += len(data)
            uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
            self.parts[index] = (
                f'<figure class="plot" data-plot="{_e(name)}"><img alt="{_e(caption)}" src="{uri}">'
                f"<figcaption>{_e(caption)}</figcaption></figure>"
            )
        self.pending = []

    def table(self, head: list[str], rows: list[list[str]], cls: str = "", attrs: list[list[str]] | None = None):
        out = [
            f'<table class="{cls}"><thead><tr>' + "".join(f"<th>{_e(h)}</th>" for h in head) + "</tr></thead><tbody>"
        ]
        for i, row in enumerate(rows):
            cells = []
            for j, v in enumerate(row):
                a = attrs[i][j] if attrs is not None else ""
                cells.append(f"<td{a}>{v}</td>")
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</tbody></table>")
        self.parts.append("".join(out))


_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1200px;padding:0 1em;
color:#222;line-height:1.4}
h1{margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.8em 0;font-size:.9em} th,td{border:1px solid #ccc;padding:.25em .5em;
text-align:right} th{background:#f3f3f3} td:first-child,th:first-child{text-align:left}
figure{margin:1em 0} figure img{max-width:100%} figcaption{font-size:.85em;color:#555}
.meta{color:#555;font-size:.9em} pre{background:#f7f7f7;padding:.5em;overflow-x:auto;font-size:.8em;
white-space:pre-wrap} details{margin:.4em 0} .decision{border:1px solid #ddd;padding:.5em;margin:.5em 0}
.decision img{max-width:320px;float:right;margin-left:1em} .fallback{color:#a40000} .pair img{max-width:48%}
nav a{margin-right:1em}
"""


def _setting_key(row: dict) -> tuple:
    return tuple(row.get(k, "") for k in _setting_cols(row))


def _setting_cols(row: dict) -> list[str]:
    return [k for k in row if k in ("map", "vehicles", "planner", "grouping") or "." in k]


def _setting_label(row: dict) -> str:
    parts = [f"{row['map']}", f"{row['vehicles']} CAVs", f"planner {row['planner']}"]
    if row.get("grouping"):
        parts.append(f"grouping {row['grouping']}")
    parts += [f"{k} {row[k]}" for k in row if "." in k]
    return ", ".join(parts)


def write_report(
    run_dir: str | Path,
    animation: bool = True,
    animator: Aside | Feed | None = None,
    fig4: Aside | None = None,
    helper: Helper | None = None,
) -> Path:
    """Write ``report.html`` (and ``plots/*.png``, ``animation.gif``) into a finished run directory; ``animator``:
    the animation, already rendering (``animate_aside``); ``fig4``: the Fig. 4 pair, being drawn; ``helper``: a
    process that draws the figures (``experiment.runner.Helper``, warmed by ``warm_plots``) while this one writes
    the rest."""
    run_dir = Path(run_dir)
    read_run_config(run_dir)  # not a run directory, or a damaged config.yaml, is named here before any work
    rows = read_rows(RunFiles(run_dir).cells_csv, missing_ok=True)
    if not rows:
        raise ConfigError(f"{run_dir}: no cells.csv (not a finished run; finish it with --resume {run_dir})")
    page = _Page(run_dir, helper)
    meta = read_json(RunFiles(run_dir).run, "run file") if RunFiles(run_dir).run.is_file() else {}
    experiment = {}
    if RunFiles(run_dir).experiment.is_file():
        experiment = read_yaml(RunFiles(run_dir).experiment, "experiment file") or {}
    if not isinstance(meta, dict) or not isinstance(experiment, dict):
        raise ConfigError(f"{run_dir}: damaged run.json or experiment.yaml (each holds a mapping)")
    title = f"lmmcodrive report: {experiment.get('name') or run_dir.name}"
    page.h(1, title)
    page.p(
        f'<span class="meta">run directory {_e(run_dir.name)}; command <code>{_e(meta.get("command", "?"))}</code>; '
        f"lmmcodrive {_e(meta.get('lmmcodrive_version', '?'))} at {_e(meta.get('git_revision') or 'unknown revision')}"
        f"; started {_e(meta.get('started_utc', '?'))} UTC; {len(rows)} cells</span>"
    )
    page.raw(
        '<nav><a href="#table1">Table I</a><a href="#stats">Statistics</a><a href="#distributions">Distributions</a>'
        '<a href="#ablation">Grouping ablation</a><a href="#timing">Timing</a><a href="#bev">BEV</a>'
        '<a href="#lmm">LMM decisions</a><a href="#viewer">Viewer</a></nav>'
    )
    if animation and animator is None:  # drawn on another core while the figures are drawn here
        animator = animate_aside(run_dir, [r["cell"] for r in rows])
    viewable_cells = [c for c in recorded_cells(run_dir) if viewable(run_dir, c)]
    viewer = Aside(write_viewer, (run_dir,), "the episode viewer") if viewable_cells else None  # beside the figures
    _table1(page, rows)
    _statistics(page, run_dir, rows)
    requests = {r["cell"]: read_rows(RunFiles(run_dir).cell(r["cell"]).requests, missing_ok=True) for r in rows}
    rounds = {r["cell"]: read_rows(RunFiles(run_dir).cell(r["cell"]).rounds, missing_ok=True) for r in rows}
    lmm_logs = {r["cell"]: read_jsonl(RunFiles(run_dir).cell(r["cell"]).lmm_log) for r in rows}
    _distributions(page, rows, requests)
    _ablation(page, rows, rounds, lmm_logs)
    _timing(page, rows, rounds)
    page.settle()
    _bev(page, run_dir, rows, animation, animator, fig4)
    _decisions(page, run_dir, rows, lmm_logs)
    _viewer(page, run_dir, viewer)
    if page.linked:  # past the inline budget: say that the page needs its folder
        page.parts.insert(
            2,
            f'<p class="meta">This page shows {len(page.linked)} pictures from its run directory (past '
            f"{INLINE_BYTES // 1_000_000} MB of inlined pictures): keep report.html in {_e(run_dir.name)} to see "
            "them.</p>",
        )
    body = "\n".join(page.parts)
    text = (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{_e(title)}</title>'
        f'<link rel="icon" href="data:,"><style>{_CSS}</style></head><body>\n{body}\n</body></html>\n'
    )
    return write_text(RunFiles(run_dir).report, text)


def _viewer(page: _Page, run_dir: Path, writing: Aside | None = None) -> None:
    """``viewer.html`` of the recorded cells (``lmmcodrive view``), and a link to it per cell; ``writing``: that
    page, being written in another process."""
    recorded = recorded_cells(run_dir)
    cells = [c for c in recorded if viewable(run_dir, c)]
    page.h(2, "Episode viewer", "viewer")
    if not recorded:
        page.p("No episode was recorded (render.record: false), so there is nothing to view.")
        return
    if not cells:
        page.p("The episodes were recorded before the viewer existed; run them again to view them.")
        return
    if writing is not None:
        writing.wait()
    else:
        write_viewer(run_dir)
    links = ", ".join(f'<a href="viewer.html#cell={_e(c)}">{_e(c)}</a>' for c in cells)
    page.p(
        "Each recorded episode in an interactive page (pan, zoom, timeline, plans, groups, gate holds, knots, "
        f"collisions, the model's decisions): {links}."
    )


def _by_setting(rows: list[dict]) -> dict[tuple, list[dict]]:
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[_setting_key(r)].append(r)
    return groups


def _table1(page: _Page, rows: list[dict]) -> None:
    page.h(2, "Table I: task completion time [s]", "table1")
    page.p(
        "T<sub>atc</sub>, T<sub>stc</sub>, T<sub>mtc</sub>: mean, standard deviation and maximum of drop-off minus "
        "request time over the delivered requests of an episode, in simulated seconds."
    )
    for members in _by_setting(rows).values():
        page.h(3, _setting_label(members[0]))
        episodes = sorted({int(r["episode"]) for r in members})
        methods = list(dict.fromkeys(r["method"] for r in members))
        cell = {(r["method"], int(r["episode"])): r for r in members}
        head = ["Method"] + [f"Ep{e} {c}" for e in episodes for c in ("T_atc", "T_stc", "T_mtc")]
        body, attrs = [], []
        for m in methods:
            line, att = [_e(method_label(m, [r for r in members if r["method"] == m]))], [""]
            for e in episodes:
                r = cell.get((m, e))
                for c in ("T_atc", "T_stc", "T_mtc"):
                    line.append(_fmt(r[c]) if r else "")
                    att.append(f' data-cell="{_e(r["cell"])}" data-metric="{c}"' if r else "")
            body.append(line)
            attrs.append(att)
        page.table(head, body, "table1", attrs)
        head = ["Method", "episode", "served", "requests", "collisions", "deadlocks", "wait mean [s]", "planner ms"]
        body, attrs = [], []
        for r in members:
            body.append(
                [_e(method_label(r["method"], [r])), r["episode"]]
                + [
                    _fmt(r[k], 0 if k != "wait_mean" and k != "planner_ms_median" else 2)
                    for k in ("served", "requests", "collisions", "deadlocks", "wait_mean", "planner_ms_median")
                ]
            )
            attrs.append(
                ["", ""]
                + [
                    f' data-cell="{_e(r["cell"])}" data-metric="{k}"'
                    for k in ("served", "requests", "collisions", "deadlocks", "wait_mean", "planner_ms_median")
                ]
            )
        page.raw("<details><summary>served, safety and timing per episode</summary>")
        page.table(head, body, "episodes", attrs)
        page.raw("</details>")


def _statistics(page: _Page, run_dir: Path, rows: list[dict]) -> None:
    page.h(2, "Means over episodes with 95 % confidence intervals", "stats")
    summary = read_rows(RunFiles(run_dir).summary, missing_ok=True)
    if summary:
        metrics = [m for m in ("T_atc", "wait_mean", "served", "collisions", "planner_ms_median") if m in summary[0]]
        head = ["setting", "method", "episodes", *metrics]
        body = []
        for r in summary:
            cells = [c for c in rows if _setting_key(c) == _setting_key(r) and c["method"] == r["method"]]
            line = [_e(_setting_label(r)), _e(method_label(r["method"], cells)), r["episodes"]]
            for m in metrics:
                lo, hi = number(r[f"{m}_ci_low"]), number(r[f"{m}_ci_high"])
                ci = "" if math.isnan(lo) else f" [{lo:.2f}, {hi:.2f}]"
                line.append(_fmt(r[m]) + ci)
            body.append(line)
        page.table(head, body, "summary")
        page.p("Student's t interval over the episodes (one seed each); n/a with fewer than two episodes.")
    paired = read_rows(RunFiles(run_dir).paired, missing_ok=True)
    if paired:
        page.h(3, "Paired differences on the same episodes (second minus first)")
        head = ["setting", "metric", "methods", "mean difference", "95 % CI", "n", "p (paired t)"]
        body = []
        for r in paired:
            lo, hi = number(r["ci_low"]), number(r["ci_high"])
            real = not math.isnan(lo) and (lo > 0 or hi < 0)
            ci = "n/a" if math.isnan(lo) else f"[{lo:.2f}, {hi:.2f}]" + (" *" if real else "")
            body.append(
                [
                    _e(_setting_label(r)),
                    _e(r["metric"]),
                    _e(f"{r['b']} - {r['a']}"),
                    _fmt(r["diff"]),
                    ci,
                    r["n"],
                    _fmt(r["p"], 3),
                ]
            )
        page.table(head, body, "paired")
        page.p("* the interval excludes zero: the difference is larger than the spread between episodes explains.")


def _distributions(page: _Page, rows: list[dict], requests: dict[str, list[dict]]) -> None:
    page.h(2, "Wait and completion time distributions", "distributions")
    for n, members in enumerate(_by_setting(rows).values()):
        methods = list(dict.fromkeys(r["method"] for r in members))
        waits, tcs = [], []
        for m in methods:
            reqs = [q for r in members if r["method"] == m for q in requests[r["cell"]]]
            waits.append(
                [number(q["pickup_time"]) - number(q["time"]) for q in reqs if not math.isnan(number(q["pickup_time"]))]
            )
            tcs.append(
                [
                    number(q["dropoff_time"]) - number(q["time"])
                    for q in reqs
                    if not math.isnan(number(q["dropoff_time"]))
                ]
            )
        panels = [(d, name) for d, name in ((waits, "wait [s]"), (tcs, "task completion time [s]")) if any(d)]
        if not panels:  # no empty axes: say it
            page.p(f"{_e(_setting_label(members[0]))}: no request was picked up, nothing to draw.")
            continue
        data = {"panels": panels, "labels": [NAMES.get(m, m) for m in methods], "title": _setting_label(members[0])}
        page.plot(
            "distributions",
            data,
            f"distributions-{n + 1}",
            f"Wait and completion times over all episodes: {_setting_label(members[0])}",
        )


def _ablation(page: _Page, rows: list[dict], rounds: dict, lmm_logs: dict) -> None:
    page.h(2, "Graph-evolution ablation", "ablation")
    page.p(
        "Planner computation time per MPC round under each grouping method (the paper's box plot); the model's "
        "latency for LMM groupings is shown apart, not in the planner's time. Recall: of the pairs of vehicles that "
        "came within the collision margin in a round's executed steps, the share that were planned in one group."
    )
    by: dict[tuple, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r.get("grouping"):
            by[(r["map"], r["vehicles"], r["planner"])][r["grouping"]].append(r)
    shown = 0
    for (map_, vehicles, planner), groupings in by.items():
        names = list(groupings)
        times, latency, collisions, recall = [], [], [], []
        for g in names:
            cells = groupings[g]
            times.append([number(x["planner_s"]) * 1000 for c in cells for x in rounds[c["cell"]]])
            latency.append(
                [
                    number(x.get("latency")) * 1000
                    for c in cells
                    for x in lmm_logs[c["cell"]]
                    if x.get("kind") == "group" and x.get("latency") is not None
                ]
            )
            collisions.append(sum(number(c["collisions"]) for c in cells))
            close = sum(number(x.get("close_pairs", 0)) for c in cells for x in rounds[c["cell"]])
            grouped = sum(number(x.get("close_pairs_grouped", 0)) for c in cells for x in rounds[c["cell"]])
            recall.append(grouped / close if close else math.nan)
        # a panel is drawn only where it has something to show (no empty axes for no collisions, no latency)
        panels = ["time"] + ["latency"] * any(latency) + ["collisions"] * (sum(collisions) > 0)
        panels += ["recall"] * any(not math.isnan(x) for x in recall)
        label = f"{map_}, {vehicles} CAVs, planner {planner}"
        data = {"panels": panels, "names": names, "times": times, "latency": latency, "collisions": collisions}
        data.update(recall=recall, title=label)
        unshown = [w for w, ok in (("no collisions", sum(collisions) == 0), ("no close pairs", "recall" not in panels))
                   if ok]  # fmt: skip
        note = f" ({' and '.join(unshown)} under any grouping: not drawn)" if unshown else ""
        page.plot("ablation", data, f"ablation-{shown + 1}", f"Grouping ablation: {label}{note}")
        body = []
        for g, t, c, rc in zip(names, times, collisions, recall, strict=True):
            med = sorted(t)[len(t) // 2] if t else math.nan
            body.append([_e(g), str(len(t)), _fmt(med), _fmt(c, 0), _fmt(rc, 3)])
        page.table(["grouping", "rounds", "median planner ms", "collisions", "recall"], body, "ablation")
        shown += 1
    if not shown:
        page.p("No cooperative cells in this run (planner independent).")


def _timing(page: _Page, rows: list[dict], rounds: dict) -> None:
    page.h(2, "Per-round timing over an episode", "timing")
    first = rows[0]["episode"]
    chosen = [r for r in rows if r["episode"] == first]
    lines = [
        (
            r["cell"],
            [number(x["time"]) for x in rounds[r["cell"]]],
            [number(x["planner_s"]) * 1000 for x in rounds[r["cell"]]],
        )
        for r in chosen[:12]
    ]
    page.plot(
        "timing", {"lines": lines}, "timing", f"Planner time per MPC round, episode {first} of each setting and method"
    )


def _distributions_figure(plt, panels, labels, title):
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for ax, (data, name) in zip(axes[0], panels, strict=True):
        ax.boxplot([d if d else [math.nan] for d in data], tick_labels=labels, showfliers=True)
        ax.set_ylabel(name)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return fig


def _ablation_figure(plt, panels, names, times, latency, collisions, recall, title):
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.8), squeeze=False)
    for ax, panel in zip(axes[0], panels, strict=True):
        if panel == "time":
            ax.boxplot([t if t else [math.nan] for t in times], tick_labels=names, showfliers=False)
            ax.set_ylabel("planner time per MPC round [ms]")
            ax.set_title("computation time")
        elif panel == "latency":
            ax.boxplot([v if v else [math.nan] for v in latency], tick_labels=names, showfliers=False)
            ax.set_ylabel("model latency per grouping call [ms]")
            ax.set_title("LMM latency (apart)")
        elif panel == "collisions":
            ax.bar(names, collisions, color="#c44")
            ax.set_ylabel("collisions (all episodes)")
            ax.set_title("collisions")
        else:
            ax.bar(names, [0 if math.isnan(x) else x for x in recall], color="#48a")
            ax.set_ylim(0, 1.05)
            ax.set_ylabel("recall of close pairs in one group")
            ax.set_title("grouping quality")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return fig


def _timing_figure(plt, lines):
    fig, ax = plt.subplots(figsize=(10, 3.6))
    for cell, t, ms in lines:
        ax.plot(t, ms, lw=0.8, label=cell)
    ax.set_xlabel("simulated time [s]")
    ax.set_ylabel("planner time per round [ms]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    return fig


_FIGURES = {"distributions": _distributions_figure, "ablation": _ablation_figure, "timing": _timing_figure}


def draw_plot(path: str, kind: str, data: dict) -> None:
    """Draw the report's figure ``kind`` (distributions, ablation, timing) of ``data`` into the PNG ``path``: here
    or in the helper process (``_Page.plot``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _FIGURES[kind](plt, **data)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)  # tight_layout fits it: a cropping pass costs a second draw
    plt.close(fig)
    Path(path).write_bytes(buf.getvalue())


def warm_plots(before=None, args: tuple = ()) -> None:
    """``before(*args)`` if given (the map picture), then load matplotlib and draw a throwaway figure, so that the
    report's first figure does not pay for them (about a second on a 2-core machine): the helper process's first
    call (``job.run_job``)."""
    if before is not None:
        before(*args)
    if multiprocessing.parent_process() is None:  # not in a helper process: nothing to warm for anyone
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = _timing_figure(plt, [("warm-up", [0.0, 1.0], [1.0, 2.0])])
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=110)
    plt.close(fig)


def animate_aside(run_dir: Path, cells: list[str]) -> Aside | None:
    """The report's animation (of the first of ``cells`` that was recorded) rendering in another process
    (``experiment.runner.Aside``) while the caller goes on; None when it exists already or nothing was recorded."""
    recorded = [c for c in cells if RunFiles(run_dir).cell(c).frames.is_file()]
    if not recorded or RunFiles(run_dir).animation.is_file():
        return None
    return Aside(write_animation_of, (str(run_dir), recorded[0]), "the report's animation")


def animate_as_recorded(run_dir: Path, cell: str, network, config) -> Feed | None:
    """The report's animation of ``cell`` (the first cell of a serial run, on the map ``network``, under its
    ``config``) made in another process while the cell runs, from the frames its episode sends
    (``experiment.runner.Feed``; ``finish`` it after the cell, then ``wait``), and the Fig. 4 pair too
    (``save_fig4``) unless it exists: drawn as soon as its second frame comes. None when the animation exists
    already."""
    if RunFiles(run_dir).animation.is_file():
        return None
    fig4 = not RunFiles(run_dir).bev_initial.is_file()
    fallback = functools.partial(_animate_first_cell, fig4=fig4)
    return Feed(_LiveAnimation, (network, config, str(run_dir), cell, fig4), fallback, "the report's animation")


def _animate_first_cell(run_dir: str, cell: str, fig4: bool) -> None:
    """``animate_as_recorded``'s product made here from the frames file (its process failed or was not forked)."""
    draw_first_cell(run_dir, cell, fig4 and not RunFiles(run_dir).bev_initial.is_file(), True)


class _LiveAnimation:
    """``animate_as_recorded``'s consumer: the same animation as ``write_animation_of`` makes of the frames file,
    each frame it shows (every ``animation_stride``-th, known before the episode starts) rendered, mapped onto the
    palette and encoded as it comes (``render.animate.GifFrames``), the others never rendered; and the Fig. 4
    pair, the same as ``save_fig4`` draws of the episode's frames (whose prompts' distance tables they carry)."""

    def __init__(self, network, config, run_dir: str, cell: str, fig4: bool) -> None:
        self.network, self.config = network, config
        self.run_dir, self.cell = Path(run_dir), cell
        self.fig4 = fig4  # the Fig. 4 pair is still to be drawn
        self.bev = BEVConfig(width=ANIMATION_SIZE, height=ANIMATION_SIZE, font_size=10)
        self.renderer = BEVRenderer()
        self.stride = animation_stride(config)
        self.count = 0  # frames come so far
        self.first = self.last = None
        self.gif: GifFrames | None = None

    def add(self, snapshot) -> None:
        k = self.count
        self.count += 1
        self.last = dataclasses.replace(snapshot, network=self.network)
        if k == 0:
            self.first = self.last
        if k % self.stride == 0:
            rgb = self.renderer.render(self.last, self.bev)[0]
            if self.gif is None:
                self.gif = GifFrames(gif_palette(rgb), self.config.render.fps)
            self.gif.add(k, self.gif.indices(rgb), k - self.stride if k else None)
        if self.fig4 and k == self.config.render.fig4_round:
            self._fig4(k)

    def finish(self, run_dir: str, cell: str) -> None:
        if self.gif is None:
            raise ConfigError(f"{cell}: no frames came to animate")
        if self.fig4:  # an episode of fewer rounds than render.fig4_round: its last frame
            self._fig4(self.count - 1)
        self.gif.save(RunFiles(run_dir).animation, range(0, self.count, self.stride))
        _animation_note(Path(run_dir), cell, self.stride)

    def _fig4(self, k: int) -> None:
        _write_fig4(self.run_dir, self.config, self.first, k, self.last)
        self.fig4 = False


def animation_stride(config) -> int:
    """Every how many rounds the report's animation of an episode under ``config`` shows one: so that an episode
    run to its time cap shows ``ANIMATION_FRAMES`` rounds at most (and the initial scene). Known before the
    episode runs, so that only the frames shown are rendered; an episode that ends early shows fewer frames."""
    rounds = math.ceil(config.episode.time_cap / (config.planner.execute * config.vehicle.dt) - 1e-9)
    return max(1, math.ceil(rounds / ANIMATION_FRAMES))


def _animation_note(run_dir: Path, cell: str, stride: int) -> None:
    RunFiles(run_dir).plots.mkdir(exist_ok=True)
    RunFiles(run_dir).animation_note.write_text(json.dumps({"cell": cell, "stride": stride}) + "\n")


def _bev(
    page: _Page, run_dir: Path, rows: list[dict], animation: bool, animator: Aside | Feed | None, fig4: Aside | None
) -> None:
    page.h(2, "Bird's-eye views", "bev")
    for aside in (animator, fig4):
        if aside is not None:
            aside.wait()
    recorded = [r for r in rows if RunFiles(run_dir).cell(r["cell"]).frames.is_file()]
    if recorded and not RunFiles(run_dir).bev_initial.is_file():
        save_fig4(run_dir, recorded[0]["cell"])
    pair = sorted(p.name for p in run_dir.glob("bev_*.png") if "-" not in p.stem)
    if pair:
        page.p(
            "The paper's Fig. 4 pair: the scheduling BEV of the first episode at the start and after "
            f"{_e(pair[-1].removeprefix('bev_round').removesuffix('.png'))} MPC rounds (as the LMM sees it)."
        )
        page.raw('<div class="pair">' + "".join(page.image(run_dir / n, n) for n in pair) + "</div>")
        texts = [run_dir / n.replace(".png", ".txt") for n in pair]
        for t in texts:
            if t.is_file():
                page.raw(
                    f"<details><summary>{_e(t.name)}</summary><pre>{_e(t.read_text(encoding='utf-8'))}</pre></details>"
                )
    gif = RunFiles(run_dir).animation
    if recorded and animation and not gif.is_file():
        _animate(run_dir, recorded[0]["cell"], gif)
    if gif.is_file():
        page.p(
            f"Animation of {_e(recorded[0]['cell'] if recorded else 'the first episode')} (one frame per "
            f"MPC round, every {_e(_stride_note(run_dir))})."
        )
        page.raw(page.image(gif, "animation of an episode", 'class="animation"'))
    if not pair and not gif.is_file():
        page.p("No recorded episodes (render.record: false).")


def _stride_note(run_dir: Path) -> str:
    note = RunFiles(run_dir).animation_note
    if note.is_file():
        k = (read_json(note, "frames note") or {}).get("stride", 1)
        return "round" if k == 1 else f"{k}th round"
    return "round"


def save_fig4(run_dir: Path, cell: str, frames=None, config=None) -> None:
    """The paper's Fig. 4 pair: the scheduling prompt (BEV and text, exactly as the LMM dispatcher sends them) of
    the initial scene and of the scene after ``render.fig4_round`` rounds of ``cell`` (its frames, or read back)."""

    config = config or read_cell_config(run_dir, cell)
    if frames is None:
        path = RunFiles(run_dir).cell(cell).frames
        if not path.is_file():
            return
        frames = load_frames(path, load_map(config.map.name, step=config.map.step))
    k = min(config.render.fig4_round, len(frames) - 1)
    _write_fig4(run_dir, config, frames[0], k, frames[k])


def _write_fig4(run_dir: Path, config, first, k: int, frame_k) -> None:
    """``save_fig4``'s files of the initial frame ``first`` and of frame ``k``, ``frame_k``."""
    renderer = BEVRenderer()
    for name, frame in (("bev_initial", first), (f"bev_round{k}", frame_k)):
        prompt = schedule_prompt(frame, config, renderer)
        for j, (png, _) in enumerate(prompt.images):  # a tiled prompt: bev_initial.png, bev_initial-2.png, ...
            (run_dir / (f"{name}.png" if j == 0 else f"{name}-{j + 1}.png")).write_bytes(png)
        text = f"[system]\n{prompt.system}\n\n[user, with the image, template {prompt.template.label}]\n{prompt.user}"
        (run_dir / f"{name}.txt").write_text(text + "\n", encoding="utf-8")


def first_cell_follow_up(run_dir: Path, cells, fig4: bool = True, animation: bool = True) -> FollowUp | None:
    """The pictures of the first cell as pool work (``experiment.runner.FollowUp``): the paper's Fig. 4 pair
    (``fig4``) and the report's animation (``animation``), which a process pool draws while its last cells run,
    instead of the job and the report after them. None when the cell is not recorded or both exist already."""
    if not cells or not cells[0].config.render.record:
        return None
    fig4 = fig4 and not RunFiles(run_dir).bev_initial.is_file()
    animation = animation and not RunFiles(run_dir).animation.is_file()
    if not fig4 and not animation:
        return None
    what = " and ".join(w for w, on in (("Fig. 4", fig4), ("the report's animation", animation)) if on)
    return FollowUp(cells[0].name, draw_first_cell, (str(run_dir), cells[0].name, fig4, animation), what)


def draw_first_cell(run_dir: str, cell: str, fig4: bool, animation: bool) -> None:
    """``first_cell_follow_up``'s work: Fig. 4 (``save_fig4``) and the animation (``write_animation_of``)."""
    if fig4:
        save_fig4(Path(run_dir), cell)
    if animation:
        write_animation_of(run_dir, cell)


def write_animation_of(run_dir: str, cell: str) -> None:
    """Write ``animation.gif`` of ``cell`` into a run directory (``render.animate`` writes it whole or not at
    all)."""
    _animate(Path(run_dir), cell, RunFiles(run_dir).animation)


def _animate(run_dir: Path, cell: str, out: Path) -> None:
    config = read_cell_config(run_dir, cell)
    frames = load_frames(RunFiles(run_dir).cell(cell).frames, load_map(config.map.name, step=config.map.step))
    stride = animation_stride(config)
    size = ANIMATION_SIZE
    write_animation(frames[::stride], out, BEVConfig(width=size, height=size, font_size=10), fps=config.render.fps)
    _animation_note(run_dir, cell, stride)


def _decisions(page: _Page, run_dir: Path, rows: list[dict], logs: dict[str, list[dict]]) -> None:
    page.h(2, "LMM decisions", "lmm")
    asked = [r for r in rows if logs[r["cell"]]]
    if not asked:
        page.p("No cell of this run asked a model.")
        return
    for r in asked:
        lines = logs[r["cell"]]
        fallbacks = sum(1 for x in lines if x.get("fallback"))
        tokens = sum((x.get("prompt_tokens") or 0) + (x.get("completion_tokens") or 0) for x in lines)
        page.raw(
            f"<details><summary>{_e(r['cell'])}: {len(lines)} calls, {fallbacks} fallbacks, {tokens} tokens</summary>"
        )
        for x in lines:
            imgs = "".join(
                page.image(RunFiles(run_dir).cell(r["cell"]).root / name, "image shown to the model", 'loading="lazy"')
                for name in x.get("images") or []
                if (RunFiles(run_dir).cell(r["cell"]).root / name).is_file()
            )
            fb = f'<span class="fallback">fallback: {_e(x["fallback"])}</span> ' if x.get("fallback") else ""
            lat = x.get("latency")
            head = (
                f"t = {_fmt(x.get('time'), 1)} s, {_e(x.get('kind'))}, {fb}"
                f"latency {_fmt(lat * 1000 if lat is not None else None, 0)} ms, tokens "
                f"{_e(x.get('prompt_tokens'))} + {_e(x.get('completion_tokens'))}"
                f"{', replayed' if x.get('replayed') else ''}; retrieved {_e(x.get('retrieved') or [])}"
            )
            parts = [f'<div class="decision">{imgs}<b>{head}</b>']
            if x.get("prompt"):
                parts.append(f"<details><summary>prompt</summary><pre>{_e(x['prompt'])}</pre></details>")
            parts.append(f"<pre>{_e(x.get('response') or '')}</pre>")
            if x.get("decision") is not None:
                parts.append(f"<div>decision: <code>{_e(json.dumps(x['decision']))}</code></div>")
            if x.get("errors"):
                parts.append(f'<div class="fallback">errors: {_e("; ".join(map(str, x["errors"])))}</div>')
            parts.append('<div style="clear:both"></div></div>')
            page.raw("".join(parts))
        page.raw("</details>")
