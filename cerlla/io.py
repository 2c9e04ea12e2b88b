"""Run files: one home for claiming, clearing and checking where a run writes, and for
writing its files so that a crash leaves the old file or the new, never half.

A run directory holds a run's files (its state, log, store, checkpoints).  An
existing run is never emptied or overwritten without ``--resume`` (continue
it) or ``--overwrite`` (start again), and the place is checked before any work
is done: a file where a directory should be, or a place that cannot be written,
is named at once, not after hours of training.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, TYPE_CHECKING

if TYPE_CHECKING:
    import torch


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


LOCK_FILE = ".lock"
"""The file in a run directory that the process owning the run holds locked (:func:`claim_run_dir`)."""


def claim_run_dir(out: Path) -> IO[str]:
    """Lock ``out`` for this process (``out`` exists): the open lock file, to be kept open while
    the run goes on; the kernel releases the lock when the process ends, however it ends.  A
    ValueError if another process holds it."""
    handle = (out / LOCK_FILE).open("a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        owner = handle.read().strip() or "another process"
        handle.close()
        raise ValueError(f"--out {out} is in use by {owner}: wait for it to end, or choose another --out") from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"process {os.getpid()}\n")
    handle.flush()
    return handle


def start_run_dir(out: Path, run_files: tuple[str, ...], resume: bool, overwrite: bool) -> IO[str]:
    """Create ``out``, lock it (:func:`claim_run_dir`; keep what it returns), remove the
    half-written ``*.tmp`` files a killed owner left (the lock says none is being written now)
    and, with ``overwrite`` (not ``resume``), remove the run files it holds.  Call
    :func:`check_run_dir` first, before the work that may fail on bad input."""
    held = check_run_dir(out, run_files, resume, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    lock = claim_run_dir(out)
    for stale in out.glob("*.tmp"):
        if stale.is_file():
            stale.unlink()
    if overwrite:
        for name in held:
            path = out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    return lock


KILL_AT = "CERLLA_KILL_AT"
"""Environment variable naming the moment at which :func:`failpoint` kills the process."""

_arrivals: dict[str, int] = {}


def failpoint(moment: str) -> None:
    """A named moment of a long command (``atomic-save``, ``atomic-write``, ``append``,
    ``fine-tuning``, ``rollouts``, ``parser-save``) where the crash tests end the process with
    SIGKILL, as the kernel's OOM killer or a lost machine would: when ``$CERLLA_KILL_AT`` is
    ``moment`` (the first arrival) or ``moment:N`` (the N-th).  Does nothing otherwise."""
    wanted = os.environ.get(KILL_AT)
    if not wanted or wanted.partition(":")[0] != moment:
        return
    _arrivals[moment] = _arrivals.get(moment, 0) + 1
    if _arrivals[moment] == int(wanted.partition(":")[2] or 1):
        os.kill(os.getpid(), signal.SIGKILL)


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupted or does not match this code."""


CHECKSUM_KEY = "sha256"
"""The metadata key of a safetensors file's :func:`tensor_digest`."""


def tensor_digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) of every tensor's name, dtype, shape and bytes, in name order."""
    import torch

    digest = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        digest.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def file_digest(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def atomic_save(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]) -> None:
    """Write a safetensors file so that a crash leaves the old file or the new, never half; its
    metadata carries the :func:`tensor_digest` that :func:`read_safetensors` checks."""
    metadata = {**metadata, CHECKSUM_KEY: tensor_digest(tensors)}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp, metadata=metadata)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; a checkpoint is meant to be shared
        failpoint("atomic-save")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def optimizer_tensors(optimizer: torch.optim.Optimizer, prefix: str = "adam.") -> tuple[dict[str, torch.Tensor], str]:
    """An optimizer's state as flat tensors ``{prefix}{param}.{name}`` and its param groups as JSON."""
    opt = optimizer.state_dict()
    tensors = {f"{prefix}{idx}.{k}": v.reshape(-1) if k == "step" else v
               for idx, state in opt["state"].items() for k, v in state.items()}
    return tensors, json.dumps(opt["param_groups"])


def load_optimizer(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], param_groups: str,
                   prefix: str = "adam.") -> None:
    """Inverse of :func:`optimizer_tensors` (``tensors`` may hold other keys too)."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith(prefix):
            idx, name = key[len(prefix):].split(".", 1)
            state.setdefault(int(idx), {})[name] = value.reshape(()) if name == "step" else value
    optimizer.load_state_dict({"state": state, "param_groups": json.loads(param_groups)})


def atomic_write_text(path: Path, text: str) -> None:
    """Write a text file so that a crash leaves the old file or the new, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    failpoint("atomic-write")
    os.replace(tmp, path)


def moved_with_run(settings: dict, keys: tuple[str, ...], run_dir: str | Path) -> dict:
    """A run's recorded ``settings`` with each absolute path among ``keys`` that no longer exists
    found where the run's move took it.  Runs record their files and their own directory
    (``out``) absolute; a checkout moved or copied with its runs (``/a/proj`` to ``/b/proj``)
    then finds ``/a/proj/mine.json`` at ``/b/proj/mine.json``, the same place relative to the run
    now in ``run_dir``.  Paths that exist, relative ones, and ones not found there stay as recorded."""
    recorded_run, here = settings.get("out"), os.path.abspath(run_dir)
    if not isinstance(recorded_run, str) or not os.path.isabs(recorded_run) or os.path.normpath(recorded_run) == here:
        return settings
    moved = dict(settings)
    for key in keys:
        value = settings.get(key)
        if isinstance(value, str) and os.path.isabs(value) and not os.path.exists(value):
            candidate = os.path.normpath(os.path.join(here, os.path.relpath(value, recorded_run)))
            if os.path.exists(candidate):
                moved[key] = candidate
    return moved


def build_once(target: Path, build: Callable[[Path], None], marker: str) -> Path:
    """``target``, a folder that ``build(tmp)`` fills, built once however many processes ask
    at the same moment (trials that start together all need the same model cache).

    The first asker builds while the others wait on a lock file beside ``target``; it fills a
    private folder and renames it into place, so a killed build leaves no half folder and
    ``marker`` (a file relative to ``target``) appears only with the whole.  A ``target``
    without its marker (an older, interrupted build) is removed and built again, and so are the
    private folders of killed builds; a whole one is never touched, so a process reading it is safe.
    """
    if (target / marker).exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with (target.parent / f"{target.name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (target / marker).exists():  # built while this process waited
            return target
        if target.exists():
            shutil.rmtree(target)
        # Killed builds' private folders (and the older code's X.tmp, X.tmp<pid>): no one else builds now.
        for stale in [*target.parent.glob(f"{target.name}.build-*"), *target.parent.glob(f"{target.name}.tmp*")]:
            shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f"{target.name}.build-"))
        try:
            build(tmp)
            if not (tmp / marker).exists():
                raise RuntimeError(f"building {target} left no {marker} in it")
            os.chmod(tmp, 0o755)  # mkdtemp makes folders private; a cache is meant to be shared
            os.rename(tmp, target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def append_csv_row(path: Path, fields: tuple[str, ...], row: dict) -> None:
    """Append ``row`` to the CSV log at ``path``, writing the header first if the file is new."""
    import csv

    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerow(row)


def read_safetensors(path: Path, tensors: bool = True) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and metadata of a safetensors file (without ``tensors``, the metadata only and no
    tensor read), or a :class:`CheckpointError` saying why not.  The tensors must match the
    checksum in the metadata (:func:`atomic_save` writes it) or, for a file saved without one, the
    SHA-256 in a ``FILE.sha256`` beside it when there is one (the shipped checkpoints')."""
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        loaded = load_file(str(path)) if tensors else {}
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{path} is corrupted or not a safetensors file: {err}") from err
    if tensors and CHECKSUM_KEY in metadata and tensor_digest(loaded) != metadata[CHECKSUM_KEY]:
        raise CheckpointError(f"{path} is damaged: its tensor data does not match the checksum it was saved with; "
                              "restore it or train it again")
    if tensors and CHECKSUM_KEY not in metadata:
        check_sidecar(path)
    return loaded, metadata


def check_sidecar(path: Path) -> None:
    """A :class:`CheckpointError` if a ``PATH.sha256`` beside ``path`` holds another SHA-256
    than its bytes' (an empty one matches nothing); nothing if there is none."""
    sidecar = path.with_name(path.name + ".sha256")
    if sidecar.exists() and file_digest(path) != (sidecar.read_text().split() or [""])[0]:
        raise CheckpointError(f"{path} is damaged: its content ({sidecar.name}) does not match the checksum it was "
                              "saved with; restore it or train it again")
