"""Every PNG cerlla writes: a run's curve from its CSV log (:func:`plot_log`, one call per kind
of run, the lines given as data) and the experiments' figures of mean curves with their 95%
intervals (:func:`plot_bands`).  Matplotlib draws off-screen (Agg)."""

from __future__ import annotations

import csv
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Line:
    """One line of a log's curve: the values of ``column`` against the log's ``env_steps``."""

    column: str
    label: str
    style: dict[str, Any] = field(default_factory=dict)
    """Matplotlib keywords (marker, linestyle, colour...)."""
    right: bool = False
    """Drawn against a second y axis on the right (counts beside rates)."""


@contextmanager
def figure(png_path: Path, xlabel: str, ylabel: str, size: tuple[float, float] = (6, 4),
           title: str | None = None, rate: bool = True) -> Iterator[Any]:
    """An axes to draw on, written to ``png_path`` (100 dpi) with labels, grid and legend when
    the block ends; ``rate``: the y axis is a success rate, from 0 to 1."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size)
    try:
        yield ax
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if rate:
            ax.set_ylim(0, 1.02)
        if title:
            ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
        fig.tight_layout()
        fig.savefig(png_path, dpi=100)
    finally:
        plt.close(fig)


def plot_log(log_path: Path, png_path: Path, lines: Sequence[Line], xlabel: str, ylabel: str = "success rate",
             right_label: str | None = None, reference: tuple[float, str] | None = None) -> None:
    """The ``lines`` of a run's CSV log against its ``env_steps`` as a PNG; nothing when the log
    is missing or empty.  A line whose column is empty in the log is left out (a held-out
    series of a run without held-out tasks); ``reference``: a dashed ``(value, label)`` level."""
    rows = list(csv.DictReader(log_path.open())) if log_path.exists() else []
    if not rows:
        return
    x = [int(r["env_steps"]) for r in rows]
    with figure(png_path, xlabel, ylabel) as ax:
        right = ax.twinx() if any(line.right for line in lines) else None
        for line in lines:
            if rows[0].get(line.column, "") == "":
                continue
            axis = right if line.right and right is not None else ax
            axis.plot(x, [float(r[line.column]) for r in rows], label=line.label, **line.style)
        if reference is not None:
            ax.axhline(reference[0], ls="--", c="grey", label=reference[1])
        if right is not None:
            right.set_ylabel(right_label or "")


def plot_bands(png_path: Path, bands: Sequence[tuple[str, dict]], xlabel: str, ylabel: str = "success rate",
               title: str | None = None, reference: tuple[float, str] | None = None,
               size: tuple[float, float] = (7, 4.5), rate: bool = True) -> None:
    """Mean curves with their 95% intervals as a PNG: ``bands`` of ``(label, {"steps", "mean",
    "low", "high"})`` (:func:`cerlla.experiments.combine`), a point where a trial evaluated;
    ``reference``: a dashed black ``(value, label)`` level (the oracle)."""
    with figure(png_path, xlabel, ylabel, size, title, rate) as ax:
        for label, s in bands:
            drawn, = ax.plot(s["steps"], s["mean"], marker="o", ms=3, label=label)
            ax.fill_between(s["steps"], s["low"], s["high"], color=drawn.get_color(), alpha=0.2)
        if reference is not None:
            ax.axhline(reference[0], ls="--", c="k", label=reference[1])
