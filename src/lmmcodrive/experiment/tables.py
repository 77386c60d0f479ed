"""The paper's Table I layout: method rows; per episode T_atc, T_stc, T_mtc. Markdown, CSV and LaTeX."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence

from lmmcodrive.experiment.episode import EpisodeResult
from lmmcodrive.experiment.stats import cell_text
from lmmcodrive.lmm.session import model_share

COLUMNS = ("T_atc", "T_stc", "T_mtc")
_LATEX = {"T_atc": r"$T_{atc}$", "T_stc": r"$T_{stc}$", "T_mtc": r"$T_{mtc}$"}
NAMES = {"fcfs": "FCFS", "df": "DF", "hungarian": "Hungarian", "lmm": "LMMCoDrive"}


def share_text(made: int, asked: int) -> str:
    """``made`` of ``asked`` as a whole percentage that is 0 or 100 only when it is exactly that."""
    pct = 100.0 * made / asked
    return f"{min(99, max(1, round(pct))) if 0 < made < asked else round(pct)} %"


def method_label(method: str, metrics: Sequence[dict]) -> str:
    """A method's name in a table, with the share of its decisions the model made over ``metrics`` (episodes'
    metrics, numbers or the strings of a CSV): ``LMMCoDrive (model 92 %)``, ``DF (LMM grouping 85 %)``. A row
    whose decisions fell back says so, so that a fallback's numbers never pass for the model's."""

    parts = []
    for kind, word in (("schedule", "model"), ("group", "LMM grouping")):
        made = asked = 0
        for m in metrics:
            a, b = model_share({k: _int(v) for k, v in m.items() if k.startswith("lmm_")}, kind)
            made, asked = made + a, asked + b
        if asked:
            parts.append(f"{word} {share_text(made, asked)}")
    name = NAMES.get(method, method)
    return f"{name} ({', '.join(parts)})" if parts else name


def _int(v) -> int:
    try:
        return int(float(v))
    except (TypeError, ValueError):
        return 0


def _grid(results: Sequence[EpisodeResult]) -> tuple[list[str], list[int], dict]:
    methods = list(dict.fromkeys(r.method for r in results))
    episodes = sorted({r.episode for r in results})
    cell = {(r.method, r.episode): r.metrics for r in results}
    labels = {m: method_label(m, [r.metrics for r in results if r.method == m]) for m in methods}
    return methods, episodes, cell, labels


def table1_markdown(results: Sequence[EpisodeResult]) -> str:
    """Markdown table: one row per method, three columns per episode (simulated seconds)."""
    methods, episodes, cell, labels = _grid(results)
    head = ["Method"] + [f"Ep{e} {c}" for e in episodes for c in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        vals = [cell_text(cell.get((m, e), {}).get(c, math.nan)) for e in episodes for c in COLUMNS]
        lines.append("| " + " | ".join([labels[m], *vals]) + " |")
    return "\n".join(lines)


def table1_csv(results: Sequence[EpisodeResult]) -> str:
    """Long-form CSV: method, episode and every metric of that episode."""
    if not results:
        return ""
    keys = list(results[0].metrics)
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(["method", "episode", *keys])
    for r in results:
        writer.writerow([r.method, r.episode, *[r.metrics[k] for k in keys]])
    return out.getvalue()


def table1_latex(results: Sequence[EpisodeResult]) -> str:
    """LaTeX (booktabs) in the layout of the paper's Table I."""
    methods, episodes, cell, labels = _grid(results)
    n = len(episodes)
    lines = [
        r"\begin{tabular}{c" + "ccc" * n + "}",
        r"\toprule",
        r"\multirow{2}{*}{Method} & "
        + " & ".join(rf"\multicolumn{{3}}{{c}}{{Episode {e}}}" for e in episodes)
        + r" \\",
        rf"\cmidrule{{2-{1 + 3 * n}}} & " + " & ".join(_LATEX[c] for _ in episodes for c in COLUMNS) + r" \\",
        r"\midrule",
    ]
    for m in methods:
        vals = [cell_text(cell.get((m, e), {}).get(c, math.nan)) for e in episodes for c in COLUMNS]
        lines.append(" & ".join([labels[m].replace("%", r"\%"), *vals]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"
