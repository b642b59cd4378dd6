"""Study reports: provenance, Markdown tables, CSV results and readable figures.

A study collects its rows (lists of dicts or pandas DataFrames) and matplotlib figures and
calls :func:`write_report`, which writes ``<dir>/REPORT.md`` with a provenance block
(rcmkit and solver versions, date, CPU, git commit, command, parameters), the sections of
text, every table as Markdown **and** as ``<dir>/<name>.csv``, and links to the figures.
Reports are generated only by code; every file is written atomically.

Figures: :func:`new_figure` makes an Agg figure without pyplot's global state (safe in
worker processes), :func:`style_axes` sets labels with units, grid and legend, and
:func:`save_figure` writes a PNG. One style for every study (:data:`STYLE`).
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from toolkit.core.exceptions import ReportError
from toolkit.core.provenance import provenance
from toolkit.core.runfile import atomic_write_bytes

#: matplotlib rcParams shared by every study figure (plus the colour cycle :data:`COLORS`).
STYLE: dict[str, Any] = {
    "figure.dpi": 100,
    "savefig.dpi": 150,
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 9,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linestyle": "-",
    "lines.linewidth": 1.4,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.frameon": False,
}
#: Okabe-Ito colour-blind safe palette.
COLORS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")


# ---------------------------------------------------------------------------- tables
def _records(rows: Any) -> list[dict]:
    """Rows as a list of dicts (from a DataFrame, a list of dicts or a dict of columns)."""
    try:
        import pandas as pd

        if isinstance(rows, pd.DataFrame):
            recs = rows.to_dict(orient="records")
            # pandas stores a missing string as NaN: show it as missing, not as a number.
            text_cols = [c for c in rows.columns if not pd.api.types.is_numeric_dtype(rows[c])]
            for r in recs:
                for c in text_cols:
                    if isinstance(r[c], float) and math.isnan(r[c]):
                        r[c] = None
            return recs
    except ImportError:  # pragma: no cover - pandas is a dependency of the studies
        pass
    if isinstance(rows, Mapping):
        cols = list(rows)
        n = len(rows[cols[0]]) if cols else 0
        return [{c: rows[c][i] for c in cols} for i in range(n)]
    rows = list(rows)
    if not all(isinstance(r, Mapping) for r in rows):
        raise ReportError("a table must be a DataFrame, a list of dicts or a dict of columns")
    return [dict(r) for r in rows]


def _columns(recs: list[dict], columns: Sequence[str] | None) -> list[str]:
    if columns is not None:
        return list(columns)
    cols: list[str] = []
    for r in recs:
        for k in r:
            if k not in cols:
                cols.append(k)
    return cols


def format_value(v: Any, floatfmt: str = ".4g") -> str:
    """One table cell: floats with ``floatfmt``, None as an en dash, lists compactly."""
    if v is None:
        return "–"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        x = float(v)
        if math.isnan(x):
            return "NaN"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return format(x, floatfmt)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple, dict)):
        s = json.dumps(v, default=str)
        return s if len(s) <= 60 else s[:57] + "..."
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown_table(rows: Any, columns: Sequence[str] | None = None, floatfmt: str = ".4g",
                   max_rows: int | None = None) -> str:
    """A GitHub-flavoured Markdown table.

    Args:
        rows: a pandas DataFrame, a list of dicts or a dict of columns.
        columns: column order (default: order of first appearance).
        floatfmt: format of float cells.
        max_rows: show at most this many rows, then a line saying how many were left out.
    """
    from tabulate import tabulate

    recs = _records(rows)
    cols = _columns(recs, columns)
    shown = recs if max_rows is None else recs[:max_rows]
    body = [[format_value(r.get(c), floatfmt) for c in cols] for r in shown]
    text = tabulate(body, headers=cols, tablefmt="github", disable_numparse=True)
    if max_rows is not None and len(recs) > max_rows:
        text += f"\n\n({len(recs) - max_rows} more rows in the CSV file)"
    return text


def write_csv(rows: Any, path: str | Path, columns: Sequence[str] | None = None) -> Path:
    """Write a table as CSV (atomic; lists and dicts as JSON strings). Returns the path."""
    import pandas as pd

    recs = _records(rows)
    cols = _columns(recs, columns)

    def cell(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            v = v.tolist()
        if isinstance(v, (list, tuple, dict)):
            return json.dumps(v, default=str)
        return v

    df = pd.DataFrame([{c: cell(r.get(c)) for c in cols} for r in recs], columns=cols)
    buf = io.StringIO()
    df.to_csv(buf, index=False)  # floats as shortest round-trip repr
    data = buf.getvalue().encode()
    atomic_write_bytes(path, lambda f: f.write(data))
    _share(path)
    return Path(path)


# ---------------------------------------------------------------------------- figures
def _style() -> dict[str, Any]:
    from cycler import cycler

    s = dict(STYLE)
    s["axes.prop_cycle"] = cycler(color=list(COLORS))
    return s


def new_figure(nrows: int = 1, ncols: int = 1, width: float = 6.4, height: float = 4.0,
               **subplot_kw: Any) -> tuple[Any, Any]:
    """An Agg figure and its axes in the report style, without pyplot (thread/process safe).

    Returns:
        ``(fig, axes)``; axes is one Axes when ``nrows == ncols == 1``, else an array.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with matplotlib.rc_context(_style()):  # type: ignore[arg-type]
        fig = Figure(figsize=(width, height), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(nrows, ncols, squeeze=True, subplot_kw=subplot_kw or None)
    return fig, axes


def style_axes(ax: Any, xlabel: str, ylabel: str, title: str | None = None,
               legend: bool | str = "auto", logy: bool = False) -> Any:
    """Label an Axes (put units in the labels, e.g. ``"time t [s]"``), grid, legend.

    Args:
        ax: the axes.
        xlabel: x axis label with its unit in brackets.
        ylabel: y axis label with its unit in brackets.
        title: optional title.
        legend: True, False, or ``"auto"`` (a legend when some artist has a label).
        logy: logarithmic y axis.
    """
    with _rc():
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if title:
            ax.set_title(title)
        if logy:
            ax.set_yscale("log")
        ax.grid(True, alpha=STYLE["grid.alpha"])
        handles, labels = ax.get_legend_handles_labels()
        if legend is True or (legend == "auto" and any(not lab.startswith("_") for lab in labels)):
            ax.legend(frameon=False)
    return ax


def grouped_bars(ax: Any, labels: Sequence[str], groups: Sequence[str],
                 value: Callable[[str, str], float]) -> None:
    """Grouped bar chart on ``ax``: one cluster per label, one bar (and colour) per group.

    ``value(label, group)`` gives a bar's height (NaN: no bar). The legend names the groups.
    """
    w = 0.8 / max(len(groups), 1)
    x = np.arange(len(labels))
    for i, g in enumerate(groups):
        ax.bar(x + i * w, [value(lab, g) for lab in labels], width=w, color=COLORS[i % len(COLORS)],
               label=g)
    ax.set_xticks(x + w * (len(groups) - 1) / 2)
    ax.set_xticklabels(labels, rotation=30, ha="right")


def _rc() -> Any:
    import matplotlib

    return matplotlib.rc_context(_style())  # type: ignore[arg-type]


def save_figure(fig: Any, path: str | Path, dpi: int | None = None) -> Path:
    """Write a figure as PNG (atomic, Agg) and release it. Returns the path.

    Raises:
        ReportError: the figure has no axes or the path is not a .png file.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ReportError(f"figures are PNG files; got '{path.name}'")
    if not fig.axes:
        raise ReportError(f"figure for {path.name} has no axes")
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    with _rc():
        atomic_write_bytes(path, lambda f: fig.savefig(f, format="png",
                                                       dpi=dpi or STYLE["savefig.dpi"]))
    _share(path)
    try:
        import matplotlib.pyplot as plt

        plt.close(fig)
    except Exception:  # noqa: BLE001 - a pyplot-free figure needs no closing
        pass
    return path


# ---------------------------------------------------------------------------- report
def _share(path: str | Path) -> None:
    try:  # atomic_write_bytes uses mkstemp (0600); reports are committed and shared
        os.chmod(path, 0o644)
    except OSError:
        pass


def _provenance_block(prov: Mapping[str, Any]) -> str:
    lines = ["## Provenance", ""]
    mach = prov.get("machine", {}) or {}
    ver = prov.get("versions", {}) or {}
    lines.append(f"- generated: {prov.get('date', '?')}")
    if prov.get("command"):
        lines.append(f"- command: `{prov['command']}`")
    lines.append(f"- rcmkit {ver.get('rcmkit', '?')}, git commit "
                 f"`{prov.get('git_commit') or 'unknown'}`")
    lines.append(f"- machine: {mach.get('cpu') or '?'}, {mach.get('cores', '?')} cores, "
                 f"{mach.get('platform', '?')}")
    others = ", ".join(f"{k} {v}" for k, v in ver.items() if k != "rcmkit")
    if others:
        lines.append(f"- versions: {others}")
    for k, v in prov.items():
        if k in ("date", "command", "versions", "machine", "git_commit"):
            continue
        lines.append(f"- {k}: {format_value(v) if not isinstance(v, str) else v}")
    return "\n".join(lines)


def _params_table(params: Mapping[str, Any]) -> str:
    recs = [{"parameter": k, "value": (json.dumps(v, default=str)
                                       if isinstance(v, (list, tuple, dict)) else v)}
            for k, v in params.items()]
    return markdown_table(recs, ["parameter", "value"])


def figure_link(path: str | Path, caption: str, report_dir: str | Path) -> str:
    """Markdown image link to ``path`` relative to the report folder."""
    rel = os.path.relpath(Path(path), Path(report_dir))
    return f"![{caption}]({Path(rel).as_posix()})\n\n*{caption}*"


def write_report(
    report_dir: str | Path,
    title: str,
    sections: Sequence[tuple[str, str]] | Mapping[str, str] = (),
    tables: Mapping[str, Any] | None = None,
    figures: Mapping[str, str | Path] | Sequence[tuple[str | Path, str]] | None = None,
    params: Mapping[str, Any] | None = None,
    prov: Mapping[str, Any] | None = None,
    max_table_rows: int = 40,
    table_columns: Mapping[str, Sequence[str]] | None = None,
) -> Path:
    """Write ``REPORT.md`` (and one CSV per table) into ``report_dir``.

    Args:
        report_dir: output folder (created).
        title: the report's title.
        sections: ``(heading, markdown)`` pairs (or a dict), in order.
        tables: name -> rows (DataFrame or list of dicts); each becomes ``<name>.csv`` and a
            Markdown table (first ``max_table_rows`` rows) under a heading ``name``.
        figures: caption -> PNG path, or ``(path, caption)`` pairs; paths must exist.
        params: the study's parameters (shown as a table in the provenance block).
        prov: provenance dict; default :func:`provenance` now.
        max_table_rows: rows shown per Markdown table (the CSV has all).
        table_columns: optional column order per table name.

    Returns:
        The path of ``REPORT.md``.

    Raises:
        ReportError: a figure file is missing, a table name is not a safe file name.
    """
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    prov = dict(prov) if prov is not None else provenance()
    secs = list(sections.items()) if isinstance(sections, Mapping) else list(sections)
    figs: list[tuple[Path, str]] = []
    if figures:
        items: Iterable = (figures.items() if isinstance(figures, Mapping) else
                           ((cap, p) for p, cap in figures))
        for cap, p in items:
            fp = Path(p)
            if not fp.is_absolute():
                fp = out / fp
            if not fp.is_file():
                raise ReportError(f"figure '{cap}': file {fp} does not exist")
            figs.append((fp, str(cap)))

    parts = [f"# {title}", "",
             "<!-- generated by rcmkit (toolkit.experiments.report); do not edit by hand -->", ""]
    for heading, text in secs:
        parts += [f"## {heading}", "", str(text).strip(), ""]
    if tables:
        parts += ["## Results", ""]
        for name, rows in tables.items():
            if not name or "/" in name or name.startswith("."):
                raise ReportError(f"table name '{name}' is not a safe file name")
            cols = (table_columns or {}).get(name)
            csv = write_csv(rows, out / f"{name}.csv", cols)
            parts += [f"### {name}", "", f"Full table: [{csv.name}]({csv.name})", "",
                      markdown_table(rows, cols, max_rows=max_table_rows), ""]
    if figs:
        parts += ["## Figures", ""]
        for fp, cap in figs:
            parts += [figure_link(fp, cap, out), ""]
    parts += [_provenance_block(prov), ""]
    if params:
        parts += ["### Parameters", "", _params_table(params), ""]
    text = "\n".join(parts).rstrip() + "\n"
    path = out / "REPORT.md"
    atomic_write_bytes(path, lambda f: f.write(text.encode("utf-8")))
    _share(path)
    return path
