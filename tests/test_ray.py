"""Trials on a real Ray cluster: a head and a second worker node on 127.0.0.1, one CPU each,
with Ray's token authentication, as a user would start them with ``ray start``."""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from tests.crash import PYTHON, TRAIN_STATE, durable, resumed_at, same_state

RAY = str(Path(sys.executable).parent / "ray")
TRIALS = 4
EXPERIMENT = ["experiment", "simultaneous", "--agents", "baseline", "--trials", str(TRIALS), "--baseline-steps", "512",
              "--eval-every", "256", "--eval-episodes", "1", "--baseline-channels", "8", "--jobs", "2"]
"""Four small baseline trials, two at a time, a checkpoint every 256 steps (two each)."""


def wait_for_nodes(address: str, nodes: int, env: dict, timeout_s: float = 120) -> None:
    """Return once ``nodes`` nodes of the cluster at ``address`` are alive."""
    code = ("import ray, sys, time\n"
            f"ray.init(address={address!r}, log_to_driver=False)\n"
            f"while sum(n['Alive'] for n in ray.nodes()) < {nodes}:\n    time.sleep(0.5)\n")
    deadline = time.monotonic() + timeout_s
    while subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=timeout_s).returncode:
        assert time.monotonic() < deadline, f"the Ray cluster at {address} did not come up"
        time.sleep(1)


@contextmanager
def ray_cluster(nodes: int = 2) -> Iterator[tuple[str, dict]]:
    """A cluster of ``nodes`` one-CPU nodes on this machine: ``(address, environment)``; the
    environment carries the cluster's token.  Each node is a ``ray start --block`` in its own
    session, killed with its process group at the end (no other Ray on the machine is touched)."""
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"127.0.0.1:{port}"
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")               # short: Ray's sockets live in it
    node = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats", "--block"]
    starts = [[RAY, "start", "--head", "--port", str(port), "--include-dashboard", "false", "--temp-dir", temp, *node]]
    starts += [[RAY, "start", "--address", address, *node]] * (nodes - 1)
    procs = []
    try:
        for i, argv in enumerate(starts):
            procs.append(subprocess.Popen(argv, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.STDOUT))
            wait_for_nodes(address, i + 1, env)
        yield address, env
    finally:
        for proc in reversed(procs):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def trial_dirs(out: Path) -> list[Path]:
    return [out / "baseline" / f"trial-{seed}" for seed in range(TRIALS)]


def parent_of(pid: int) -> int | None:
    """The parent of process ``pid``, or None once it has ended."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except FileNotFoundError:
        return None


def kill_a_worker_mid_trial(out: Path, proc: subprocess.Popen, timeout_s: float = 600) -> tuple[Path, int, int]:
    """SIGKILL the Ray worker of the first trial seen running with a checkpoint behind it:
    ``(its run directory, the steps of that checkpoint, the trial's pid)``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        for run_dir in trial_dirs(out):
            if not (run_dir / TRAIN_STATE).exists() or (run_dir / "summary.json").exists():
                continue
            saved = durable("train-baseline", run_dir)["steps"]
            pid = int((run_dir / ".lock").read_text().split()[1])
            worker = parent_of(pid)
            if worker is not None:                                    # (None: it ended meanwhile)
                os.kill(worker, signal.SIGKILL)
                return run_dir, saved, pid
        time.sleep(0.05)
    raise AssertionError("no trial was seen running after a checkpoint")


@pytest.mark.slow
def test_ray_trials_match_local_ones_and_a_killed_worker_costs_only_steps_since_the_last_save(tmp_path):
    local = subprocess.run(PYTHON + EXPERIMENT + ["--out", str(tmp_path / "local")], capture_output=True, text=True,
                           timeout=900)
    assert local.returncode == 0, local.stdout + local.stderr
    with ray_cluster(nodes=2) as (address, env):
        no_token = {k: v for k, v in env.items() if not k.startswith("RAY_AUTH")}
        refused = subprocess.run(PYTHON + EXPERIMENT + ["--out", str(tmp_path / "refused"), "--backend", "ray",
                                                        "--address", address], env=no_token, capture_output=True,
                                 text=True, timeout=300)
        assert refused.returncode == 2 and "Traceback" not in refused.stderr
        assert f"could not join the cluster at {address}" in refused.stderr and "RAY_AUTH_TOKEN" in refused.stderr
        proc = subprocess.Popen(PYTHON + EXPERIMENT + ["--out", str(tmp_path / "ray"), "--backend", "ray",
                                                       "--address", address, "--jobs", "1"],   # 2 CPUs a trial,
                                                                                                # more than a node has
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            killed, saved, trial_pid = kill_a_worker_mid_trial(tmp_path / "ray", proc)
            output, _ = proc.communicate(timeout=900)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, output
    assert "Traceback" not in output and "on Ray (2 CPUs on 2 nodes, 1 a trial)" in output
    resumed = [line for line in output.splitlines() if "(resumed after a lost worker)" in line]
    assert len(resumed) == 1 and resumed[0].startswith(f"finished baseline trial {killed.name.split('-')[1]} in")
    assert not Path(f"/proc/{trial_pid}").exists()                    # the trial died with its worker
    retry = (killed / "stdout.log").read_text()
    assert resumed_at("train-baseline", retry) is not None and resumed_at("train-baseline", retry) >= saved > 0
    for ray_dir, local_dir in zip(trial_dirs(tmp_path / "ray"), trial_dirs(tmp_path / "local")):
        a, b = (json.loads((d / "summary.json").read_text()) for d in (ray_dir, local_dir))
        assert {k: v for k, v in a.items() if k != "wall_s"} == {k: v for k, v in b.items() if k != "wall_s"}
        assert same_state(ray_dir / TRAIN_STATE, local_dir / TRAIN_STATE) == []
        assert durable("train-baseline", ray_dir)["log"] == durable("train-baseline", local_dir)["log"]
    assert (tmp_path / "ray" / "success.png").exists()                # the figure, as after local trials


def test_ray_backend_flags_are_checked_before_anything_runs(tmp_path):
    from cerlla.trials import run_trials

    with socket.socket() as s:                                         # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "experiment"
    proc = subprocess.run(PYTHON + EXPERIMENT + ["--out", str(out), "--backend", "ray", "--address", f"127.0.0.1:{port}"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"--address 127.0.0.1:{port}: no Ray cluster answers there" in proc.stderr and not out.exists()
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        run_trials([], jobs=1, resume=False, backend="ray", address="nowhere")
    with pytest.raises(ValueError, match="--address is for --backend ray"):
        run_trials([], jobs=1, resume=False, backend="local", address="127.0.0.1:1")
    with pytest.raises(ValueError, match="--backend must be one of local, ray"):
        run_trials([], jobs=1, resume=False, backend="slurm")
