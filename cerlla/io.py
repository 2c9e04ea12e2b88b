"""Run directories: one home for claiming, clearing and checking where a run writes.

A run directory holds a run's files (its state, log, store, checkpoints).  An
existing run is never emptied or overwritten without ``--resume`` (continue
it) or ``--overwrite`` (start again), and the place is checked before any work
is done: a file where a directory should be, or a place that cannot be written,
is named at once, not after hours of training.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def check_run_dir(out: Path, run_files: tuple[str, ...], resume: bool, overwrite: bool) -> list[str]:
    """The run files already in ``out`` (``[]`` for a new place), or a ValueError that says what
    is wrong with ``out`` and what to do.  Touches nothing."""
    if resume and overwrite:
        raise ValueError("--resume continues a run and --overwrite starts it again: give one of them")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a directory: choose another --out")
    held = [name for name in run_files if (out / name).exists()] if out.is_dir() else []
    if held and not resume and not overwrite:
        raise ValueError(f"--out {out} holds a run ({', '.join(held)}): --resume continues it, --overwrite "
                         "starts it again, or choose another --out")
    parent = out if out.exists() else next(p for p in out.parents if p.exists())
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out} cannot be written ({parent} is not writable): choose another --out")
    return held


def start_run_dir(out: Path, run_files: tuple[str, ...], resume: bool, overwrite: bool) -> None:
    """Create ``out`` and, with ``overwrite`` (not ``resume``), remove the run files it holds.
    Call :func:`check_run_dir` first, before the work that may fail on bad input."""
    held = check_run_dir(out, run_files, resume, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for name in held:
            path = out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
