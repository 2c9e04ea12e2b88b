"""Running trials: each one ``cerlla`` command writing its own run directory, as local processes
or as tasks on a Ray cluster.

A trial is ``(name, run_dir, cerlla arguments)``.  Its command is written to
``run_dir/trial.json`` before it starts; its process writes ``run_dir/stdout.log``; the last
JSON line it prints becomes ``run_dir/summary.json``, which marks it finished (finished trials
are skipped).  A run directory with something in it but no summary is an unfinished trial,
which only ``resume`` continues.  A trial whose recorded command differs from the one asked for
now (but in ``--out`` and ``--resume``) is refused, finished or not: one folder, one setting.

Backends:

- ``local`` (default): ``jobs`` processes at a time on this machine, each with ``cores / jobs``
  threads (the cores this process may run on).
- ``ray``: each trial is a Ray task asking for its CPU share (the cluster's CPUs / ``jobs``,
  at least one and at most the largest node's) and running the same command as a child process that dies with its worker.
  A task whose worker or node is lost is retried (up to :data:`RAY_RETRIES` times) and
  continues from its run directory's last save (``--resume``), so a lost worker costs the
  steps since that trial's last checkpoint.  Run directories must be on a filesystem every
  node sees (a single machine, NFS), and every node must run the same cerlla install.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from cerlla.config import arg
from cerlla.io import atomic_write_text

SUMMARY_FILE = "summary.json"
TRIAL_FILE = "trial.json"
"""``{"command": [cerlla arguments]}`` of the trial in a run directory, written before it starts."""
BACKENDS = ("local", "ray")
RAY_RETRIES = 3
"""Times a Ray trial is started again after its worker or node is lost."""

Trial = tuple[str, Path, list[str]]


def backend_arg():
    return arg("local", "where trials run: 'local' (processes on this machine) or 'ray' (tasks on a Ray cluster; "
                        "pip install -e '.[ray]')", choices=BACKENDS)


def address_arg():
    return arg(None, "with --backend ray: the cluster to join, e.g. 10.0.0.1:6379 or 'auto' (default: start a Ray "
                     "instance on this machine)")


def seeds_arg():
    return arg(None, "comma-separated seeds to run instead of 0..trials-1, e.g. evaluation seeds written down before "
                     "the run (trials added to an experiment directory join its figures)")


def trial_seeds(trials: int, seeds: str | None) -> list[int]:
    """The seeds of the trials: those of ``--seeds`` ("131,132"), else ``0..trials-1``; a ValueError
    names an entry that is not a non-negative integer, or a repeated one."""
    if not seeds:
        return list(range(trials))
    entries = [s.strip() for s in seeds.split(",")]
    bad = [s for s in entries if not s.isdigit()]
    if bad:
        raise ValueError(f"--seeds: {bad[0]!r} is not a seed (a non-negative integer); expected e.g. --seeds 131,132,133")
    values = [int(s) for s in entries]
    repeated = sorted({v for v in values if values.count(v) > 1})
    if repeated:
        raise ValueError(f"--seeds: seed {repeated[0]} is given twice")
    return values


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the system has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def settings(args: list[str]) -> dict[str, str]:
    """A trial command's ``{flag: value}`` (``"command"``: the subcommand; a switch's value is
    ``"(given)"``), but its ``--out`` (the folder may move) and ``--resume`` (how it is continued)."""
    found, rest = {"command": args[0] if args else ""}, args[1:]
    for i, token in enumerate(rest):
        if token.startswith("--"):
            value = rest[i + 1] if i + 1 < len(rest) and not rest[i + 1].startswith("--") else "(given)"
            found[token] = value
    found.pop("--out", None)
    found.pop("--resume", None)
    return found


def started(run_dir: Path) -> bool:
    """Whether a trial's process has begun in ``run_dir`` (it holds more than its :data:`TRIAL_FILE`)."""
    return run_dir.exists() and any(p.name != TRIAL_FILE for p in run_dir.iterdir())


def check_recorded(trials: list[Trial]) -> int:
    """A ValueError naming the first trial whose ``trial.json`` holds another command than the one
    asked for now (:func:`settings`); the number of started trials that hold no record (run
    before 2026-12-25, not checked)."""
    unrecorded = 0
    for name, run_dir, args in trials:
        record = run_dir / TRIAL_FILE
        if not record.exists():
            unrecorded += started(run_dir)
            continue
        try:
            before, now = settings(json.loads(record.read_text())["command"]), settings(args)
        except (ValueError, KeyError, TypeError, IndexError) as err:
            raise ValueError(f"{record}: not a trial's record ({type(err).__name__}: {err}); delete it, or the "
                             "trial's folder") from None
        differ = [f"{key} {before.get(key, '(not given)')} (now {now.get(key, '(not given)')})"
                  for key in sorted(set(before) | set(now)) if before.get(key) != now.get(key)]
        if differ:
            raise ValueError(f"{run_dir} holds {name} run with other settings: {', '.join(differ)}; use another "
                             "--out, or delete that trial's folder to run it again")
    return unrecorded


def unfinished(trials: list[Trial], resume: bool) -> list[Trial]:
    """The trials without a ``summary.json``; a FileExistsError if one of them has started and
    ``resume`` is off (an unfinished trial is only ever continued).  Call :func:`check_recorded`
    first."""
    queue = [t for t in trials if not (t[1] / SUMMARY_FILE).exists()]
    for _, run_dir, _ in queue:
        if not resume and started(run_dir):
            raise FileExistsError(f"{run_dir} holds an earlier trial: pass --resume, or another --out")
    return queue


def thread_env(threads: int) -> dict[str, str]:
    """This process's environment with ``threads`` threads for torch and BLAS."""
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def finish_trial(name: str, run_dir: Path, code: int) -> str:
    """Record a trial's result: its last JSON line, written to ``run_dir/summary.json`` and
    returned; a RuntimeError naming the log if it failed or printed none."""
    lines = (run_dir / "stdout.log").read_text().splitlines()
    result = next((line for line in reversed(lines) if line.startswith("{")), None)
    if code != 0 or result is None:
        raise RuntimeError(f"{name} failed (exit {code}); see {run_dir / 'stdout.log'}")
    atomic_write_text(run_dir / SUMMARY_FILE, result)
    return result


def run_trials(trials: list[Trial], jobs: int, resume: bool, progress=print, backend: str = "local",
               address: str | None = None) -> None:
    """Run the unfinished ``trials``, ``jobs`` at a time, on ``backend`` (see the module).

    Every check comes first: an unfinished trial without ``resume`` is an error before any
    trial starts.  A trial that fails (or Ctrl-C) stops the others, which ``resume`` then
    continues from their last saves.
    """
    check_backend(backend, address)
    unrecorded = check_recorded(trials)
    queue = unfinished(trials, resume)
    if unrecorded:
        progress(f"{unrecorded} started trials hold no {TRIAL_FILE} (run before it was written): their settings "
                 "are taken to be these")
    for _, run_dir, args in queue:
        run_dir.mkdir(parents=True, exist_ok=True)
        if not (run_dir / TRIAL_FILE).exists():
            atomic_write_text(run_dir / TRIAL_FILE, json.dumps({"command": args}))
    if backend == "ray":
        _run_on_ray(queue, jobs, address, progress)
    else:
        _run_locally(queue, jobs, progress)


def check_backend(backend: str, address: str | None) -> None:
    """A ValueError or RuntimeError saying what is wrong with ``backend`` and ``address`` (an
    unknown backend, Ray not installed, an address nothing answers at), raised before anything
    is written; nothing when the trials can start."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if address and backend != "ray":
        raise ValueError("--address is for --backend ray")
    if backend != "ray":
        return
    try:
        import ray  # noqa: F401
    except ImportError:
        raise RuntimeError("--backend ray needs Ray: pip install -e '.[ray]'") from None
    if address and address != "auto":
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"--address {address!r}: expected HOST:PORT (the head's `ray start --port`) or 'auto'")
        try:
            socket.create_connection((host, int(port)), timeout=5).close()
        except OSError as err:
            raise RuntimeError(f"--address {address}: no Ray cluster answers there ({err.strerror or err}); "
                               "start one with `ray start --head --port PORT`, or check the address") from None


def _run_locally(queue: list[Trial], jobs: int, progress) -> None:
    import threading
    from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

    env = thread_env(max(1, usable_cores() // max(1, jobs)))
    running: dict[str, subprocess.Popen[bytes]] = {}
    finished: list[str] = []
    stopping, starting = threading.Event(), threading.Lock()

    def trial(name: str, run_dir: Path, args: list[str]) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        with starting:                                          # none starts once the others are being stopped
            if stopping.is_set():
                return
            with (run_dir / "stdout.log").open("a") as log:   # the child keeps its own handle
                running[name] = subprocess.Popen([sys.executable, "-m", "cerlla", *args], stdout=log,
                                                 stderr=subprocess.STDOUT, env=env)
        progress(f"started {name}: cerlla {' '.join(args)}")
        result = finish_trial(name, run_dir, running[name].wait())
        finished.append(name)
        progress(f"finished {name} in {time.perf_counter() - start:,.0f} s ({len(finished)}/{len(queue)}): {result}")

    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    futures = [pool.submit(trial, *t) for t in queue]
    try:
        done, _ = wait(futures, return_when=FIRST_EXCEPTION)
        for future in done:
            future.result()                                     # the first failure, raised here
    finally:                                                    # done, failed or interrupted: stop the rest
        with starting:
            stopping.set()
            for future in futures:
                future.cancel()
            for proc in running.values():
                if proc.poll() is None:
                    proc.terminate()
        pool.shutdown(wait=True)


def _die_with_parent() -> None:
    """In a child, before it runs: be killed when the process that started it dies (Linux)."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)     # PR_SET_PDEATHSIG


def ray_trial(args: list[str], run_dir: str, threads: int) -> tuple[int, float, bool]:
    """The body of one trial's Ray task, run in a worker: the trial's command as a child process
    with ``threads`` threads; ``--resume`` added when the run directory already holds a start
    (a retry after a lost worker).  Returns ``(exit code, wall seconds, resumed)``."""
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    resumed = "--resume" not in args and any(p.name not in ("stdout.log", TRIAL_FILE) for p in out.iterdir())
    start = time.perf_counter()
    with (out / "stdout.log").open("a") as log:
        proc = subprocess.Popen([sys.executable, "-m", "cerlla", *args, *(["--resume"] if resumed else [])],
                                stdout=log, stderr=subprocess.STDOUT, env=thread_env(threads),
                                preexec_fn=_die_with_parent)
    return proc.wait(), time.perf_counter() - start, resumed


def _run_on_ray(queue: list[Trial], jobs: int, address: str | None, progress) -> None:
    import ray

    started = not ray.is_initialized()
    if started:
        try:
            ray.init(address=address, num_cpus=None if address else usable_cores(), include_dashboard=False,
                     log_to_driver=False)
        except (ConnectionError, RuntimeError) as err:              # what ray.init raises when it cannot join
            raise RuntimeError(f"--backend ray: could not join the cluster at {address or 'this machine'} ({err}); "
                               "a cluster with token authentication needs its token here too (RAY_AUTH_MODE=token "
                               "and RAY_AUTH_TOKEN, or Ray's token file)") from None
    nodes = [int(n["Resources"].get("CPU", 0)) for n in ray.nodes() if n["Alive"]]
    cpus = sum(nodes)
    threads = max(1, min(cpus // max(1, jobs), max(nodes, default=1)))    # a share that fits on one node
    task = ray.remote(num_cpus=threads, max_retries=RAY_RETRIES, retry_exceptions=False)(ray_trial)
    names = {task.remote(args, str(run_dir), threads): (name, run_dir) for name, run_dir, args in queue}
    progress(f"queued {len(names)} trials on Ray ({cpus} CPUs on {len(nodes)} nodes, {threads} a trial)")
    pending, finished = list(names), 0
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            name, run_dir = names[done[0]]
            try:
                code, wall, resumed = ray.get(done[0])
            except ray.exceptions.RayError as error:                 # lost more often than it is retried
                raise RuntimeError(f"{name}: its Ray task failed ({type(error).__name__}); see "
                                   f"{run_dir / 'stdout.log'}") from None
            result = finish_trial(name, run_dir, code)
            finished += 1
            again = " (resumed after a lost worker)" if resumed else ""
            progress(f"finished {name} in {wall:,.0f} s{again} ({finished}/{len(names)}): {result}")
    finally:                                                    # done, failed or interrupted: stop the rest
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
