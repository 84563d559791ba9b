"""Result tables of ``scripts/bench.py``: statistics, CSV, markdown, PNG plots, machine info.

Every experiment returns one or more :class:`Table` objects (named columns, rows of plain
values) and optionally :class:`Plot` objects. :func:`save` writes ``<name>.csv`` and
``<name>.md`` (and ``<name>.png`` when matplotlib, the optional ``bench`` extra, is
installed) into the results folder.
"""

from __future__ import annotations

import csv
import os
import platform
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True, slots=True)
class Spread:
    """Median with quartiles and extremes of repeated measurements."""

    median: float
    p25: float
    p75: float
    lo: float
    hi: float
    n: int

    @staticmethod
    def of(values: Sequence[float]) -> Spread:
        vals = sorted(float(v) for v in values)
        if not vals:
            nan = float("nan")
            return Spread(nan, nan, nan, nan, nan, 0)
        if len(vals) == 1:
            v = vals[0]
            return Spread(v, v, v, v, v, 1)
        q = statistics.quantiles(vals, n=4, method="inclusive")
        return Spread(statistics.median(vals), q[0], q[2], vals[0], vals[-1], len(vals))


@dataclass(slots=True)
class Table:
    name: str  # file stem in the results folder
    title: str
    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def add(self, *values: Any) -> None:
        if len(values) != len(self.columns):
            raise ValueError(f"{self.name}: {len(values)} values for {len(self.columns)} columns")
        self.rows.append(list(values))


@dataclass(slots=True)
class Series:
    label: str
    x: list[float]
    y: list[float]
    lo: list[float] | None = None  # error bar bounds (absolute values)
    hi: list[float] | None = None


@dataclass(slots=True)
class Plot:
    name: str
    title: str
    xlabel: str
    ylabel: str
    series: list[Series]
    logx: bool = True
    xticks: list[tuple[float, str]] = field(default_factory=list)


def fmt(value: Any) -> str:
    if isinstance(value, float):
        if value != value:  # nan
            return "-"
        if abs(value) >= 100:
            return f"{value:,.0f}"
        if abs(value) >= 10:
            return f"{value:.1f}"
        return f"{value:.3g}" if abs(value) < 0.01 else f"{value:.2f}"
    return str(value)


def markdown(table: Table) -> str:
    lines = [
        "| " + " | ".join(table.columns) + " |",
        "|" + "|".join("---" for _ in table.columns) + "|",
    ]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in table.rows]
    text = "\n".join(lines) + "\n"
    if table.notes:
        text += "\n" + "\n".join(f"- {n}" for n in table.notes) + "\n"
    return text


def save_table(table: Table, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    csv_path = folder / f"{table.name}.csv"
    with csv_path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(table.columns)
        for row in table.rows:
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])
    md_path = folder / f"{table.name}.md"
    md_path.write_text(f"### {table.title}\n\n" + markdown(table))
    return [csv_path, md_path]


def have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def save_plot(plot: Plot, folder: Path) -> Path | None:
    """Draw a line plot with error bars; None when matplotlib is not installed."""
    if not have_matplotlib():
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=110)
    for s in plot.series:
        yerr = None
        if s.lo is not None and s.hi is not None:
            yerr = [
                [max(0.0, y - lo) for y, lo in zip(s.y, s.lo, strict=True)],
                [max(0.0, hi - y) for y, hi in zip(s.y, s.hi, strict=True)],
            ]
        ax.errorbar(s.x, s.y, yerr=yerr, marker="o", ms=4, capsize=3, label=s.label)
    if plot.logx:
        ax.set_xscale("log")
    if plot.xticks:
        ax.set_xticks([t for t, _ in plot.xticks])
        ax.set_xticklabels([label for _, label in plot.xticks])
        ax.minorticks_off()
    ax.set_xlabel(plot.xlabel)
    ax.set_ylabel(plot.ylabel)
    ax.set_title(plot.title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = folder / f"{plot.name}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def _version(module: str) -> str:
    try:
        from importlib.metadata import version

        return version(module)
    except Exception:
        return "?"


def machine_info() -> dict[str, Any]:
    import h5py

    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / (1 << 30)
    except (ValueError, OSError):
        mem_gib = float("nan")
    return {
        "cpu": model or platform.processor(),
        "cores": os.cpu_count(),
        "memory_gib": round(mem_gib, 1),
        "kernel": platform.release(),
        "python": sys.version.split()[0],
        "h5py": h5py.version.version,
        "libhdf5": h5py.version.hdf5_version,
        "numpy": _version("numpy"),
        "mcap": _version("mcap"),
        "rosbags": _version("rosbags"),
        "eclipse-zenoh": _version("eclipse-zenoh"),
        "grpcio": _version("grpcio"),
    }


def machine_line(info: dict[str, Any]) -> str:
    return (
        f"{info['cpu']}, {info['cores']} cores, {info['memory_gib']} GiB RAM, Linux "
        f"{info['kernel']}; Python {info['python']}, h5py {info['h5py']} (libhdf5 "
        f"{info['libhdf5']}), numpy {info['numpy']}, mcap {info['mcap']}, rosbags "
        f"{info['rosbags']}, eclipse-zenoh {info['eclipse-zenoh']}, grpcio {info['grpcio']}"
    )
