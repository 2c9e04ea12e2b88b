"""Crash campaigns: the four long commands killed with SIGKILL, resumed, and checked.

A *life* is one process of a command; each life but the last ends in SIGKILL, either at a
named moment (``$CERLLA_KILL_AT``, see :func:`cerlla.io.failpoint`) or at a random time
after its start, and the next life runs the same command with ``--resume``.  After each kill
the run directory's durable record is read back (:func:`durable`), and the checks are:

- **nothing verified is lost**: every example whose line was whole in ``examples.jsonl`` when
  a kill came is in the final store (or a shorter expression for its instruction is);
- **the step counter continues exactly**: each resumed life says it resumed at the steps the
  record held (never 0, never more), and the final count is the budget (trainers) or at least
  every stored example's (learning);
- **the result is an uninterrupted run's** where the process is deterministic: the trainers'
  final state tensors (networks, optimizer, replay, RNG) and log rows, and an experiment's
  trial summary, equal those of a run never killed.

``python -m tests.crash --kills 20 --seed 0 --markdown docs/CRASH.md`` spreads that many random
kills over the four commands and writes the table the README's reliability section shows;
``tests/test_crash.py`` runs named moments of each command in the slow tier.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from cerlla.io import KILL_AT

PYTHON = [sys.executable, "-m", "cerlla"]
TIMEOUT_S = 600
"""Longest a life may take before the campaign gives up on it."""

COMMANDS: dict[str, list[str]] = {
    "pretrain": ["pretrain", "--steps", "1536", "--num-envs", "8", "--steps-per-update", "8", "--batch-size", "16",
                 "--buffer-size", "2000", "--learning-starts", "64", "--eval-every", "512", "--checkpoint-every",
                 "256", "--eval-episodes", "2", "--channels", "4", "--hidden", "16", "--epsilon-decay-steps", "1000"],
    "train-baseline": ["train-baseline", "--steps", "1536", "--num-envs", "8", "--steps-per-update", "8",
                       "--batch-size", "16", "--buffer-size", "2000", "--learning-starts", "64", "--eval-every",
                       "512", "--checkpoint-every", "256", "--eval-episodes", "1", "--channels", "8",
                       "--task-ids", "0,1,2,150", "--epsilon-decay-steps", "1000"],
    "learn": ["learn", "--task-ids", "150,144,3,77,20", "--steps", "30000", "--seed", "1", "--eval-every", "400",
              "--eval-episodes", "5"],
    "experiment": ["experiment", "simultaneous", "--agents", "baseline", "--trials", "1", "--baseline-steps", "1024",
                   "--eval-every", "256", "--eval-episodes", "1", "--baseline-channels", "8", "--jobs", "1"],
}
"""Each long command in a small configuration (its ``--out`` is added)."""

TRAIN_STATE = "train_state.safetensors"
TRIAL = Path("baseline") / "trial-0"
"""The experiment's one trial, within its ``--out``."""


@dataclass
class Life:
    """One process of a campaign: how it ended and what it said."""

    killed_at: str | None
    """The moment it was killed at (``None``: it ran to the end)."""
    returncode: int
    seconds: float
    output: str
    """What it printed (stdout and stderr)."""
    record: dict = field(default_factory=dict)
    """:func:`durable` after it ended."""


def run_life(command: str, out: Path, resume: bool, kill_at: str | None = None, kill_after_s: float | None = None,
             env: dict | None = None) -> Life:
    """One life of ``command`` writing to ``out``: killed at the named ``kill_at`` moment, or
    ``kill_after_s`` seconds after its start (the whole process group: an experiment's trials
    too), or left to end."""
    argv = PYTHON + COMMANDS[command] + ["--out", str(out)] + (["--resume"] if resume else [])
    child_env = {**os.environ, "OMP_NUM_THREADS": "1", **(env or {})}
    child_env.pop(KILL_AT, None)
    if kill_at:
        child_env[KILL_AT] = kill_at
    said = out.parent / f"{out.name}.output"
    said.parent.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    with said.open("w") as output:
        proc = subprocess.Popen(argv, stdout=output, stderr=subprocess.STDOUT, env=child_env, start_new_session=True)
        try:
            proc.wait(timeout=kill_after_s if kill_after_s is not None else TIMEOUT_S)
        except subprocess.TimeoutExpired:
            if kill_after_s is None:
                os.killpg(proc.pid, signal.SIGKILL)
                raise
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    seconds = time.monotonic() - start
    if proc.returncode == -signal.SIGKILL:
        try:
            os.killpg(proc.pid, signal.SIGKILL)                 # a trial the named moment left behind
        except ProcessLookupError:
            pass
    moment = kill_at or (f"{kill_after_s:.1f} s" if proc.returncode == -signal.SIGKILL else None)
    return Life(moment, proc.returncode, seconds, said.read_text(), durable(command, out))


def read_examples(path: Path) -> list[dict]:
    """The entries of the whole lines of a store, in order (a torn last line is not one)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines(keepends=True) if line.endswith("\n")]


def log_rows(path: Path) -> list[dict]:
    """The rows of a CSV log, without its wall-clock column (it differs between any two runs)."""
    if not path.exists():
        return []
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(path.open())]


def durable(command: str, out: Path) -> dict:
    """What the run directory holds that a resumed life starts from: ``steps`` (the counter the
    next life must resume at; ``None`` before the first save), ``examples`` (learning) and the
    log's rows."""
    from cerlla.io import read_safetensors

    if command == "learn":
        entries = read_examples(out / "examples.jsonl")
        state = json.loads((out / "state.json").read_text()) if (out / "state.json").exists() else None
        steps = None
        if state is not None:
            steps = max([state["counter"].get("validate", 0)] + [e["env_steps"] for e in entries])
        return {"steps": steps, "examples": {e["instruction"]: e["expression"] for e in entries},
                "log": log_rows(out / "log.csv")}
    run = out / TRIAL if command == "experiment" else out
    if not (run / TRAIN_STATE).exists():
        return {"steps": None, "log": log_rows(run / "log.csv")}
    _, meta = read_safetensors(run / TRAIN_STATE, tensors=False)
    return {"steps": json.loads(meta["counter"])["train"], "log": log_rows(run / "log.csv")}


def same_state(a: Path, b: Path) -> list[str]:
    """Names of the tensors of two trainer states that differ (``[]``: the same run)."""
    import torch

    from cerlla.io import read_safetensors

    ta, _ = read_safetensors(a)
    tb, _ = read_safetensors(b)
    return sorted(k for k in ta.keys() | tb.keys() if k not in ta or k not in tb or not torch.equal(ta[k], tb[k]))


def resumed_at(command: str, output: str) -> int | None:
    """The steps a life of ``command`` (not ``experiment``, whose trials say it in their own
    logs) says it resumed at (``None``: it started anew)."""
    pattern = r"resumed \S+: ([\d,]+) steps" if command == "learn" else r"resumed \S+ at ([\d,]+) steps"
    found = re.search(pattern, output)
    return int(found.group(1).replace(",", "")) if found else None


def check_lives(command: str, out: Path, lives: list[Life], straight: Path | None) -> list[str]:
    """What the campaign's checks found wrong (``[]``: nothing); ``straight``: the run directory
    of an uninterrupted run of the same command, for the commands whose result is deterministic."""
    problems = []
    for i, life in enumerate(lives):
        if life.killed_at is not None and life.returncode != -signal.SIGKILL:
            problems.append(f"life {i} was to be killed at {life.killed_at} but ended with {life.returncode}")
        if life.killed_at is None and life.returncode != 0:
            problems.append(f"life {i} ended with {life.returncode}: {life.output.strip().splitlines()[-1:]}")
        if "Traceback" in life.output:
            problems.append(f"life {i} printed a traceback")
        if i and command != "experiment":
            before = lives[i - 1].record["steps"]
            said = resumed_at(command, life.output)
            if before is not None and said != before and (said is not None or life.killed_at is None):
                problems.append(f"life {i} resumed at {said} steps, the record held {before}")  # (killed before saying)
    final = lives[-1].record
    if command == "learn":
        from cerlla.domain.expression import length, parse

        for life in lives[:-1]:
            for instruction, expression in life.record["examples"].items():
                kept = final["examples"].get(instruction)
                if kept is None or length(parse(kept)) > length(parse(expression)):
                    problems.append(f"verified example {instruction!r} -> {expression} was lost")
        steps = [int(r["env_steps"]) for r in final["log"]]
        if steps != sorted(set(steps)):
            problems.append(f"the log's steps are not strictly increasing: {steps}")
    else:
        run, ref = (out / TRIAL, straight / TRIAL) if command == "experiment" else (out, straight)
        if straight is not None:
            differ = same_state(run / TRAIN_STATE, ref / TRAIN_STATE)
            if differ:
                problems.append(f"the final state differs from an uninterrupted run's in {differ[:5]}")
            if final["log"] != durable(command, straight)["log"]:
                problems.append("the log differs from an uninterrupted run's")
        if command == "experiment" and straight is not None:
            a, b = (json.loads((d / "summary.json").read_text()) for d in (run, ref))
            if {k: v for k, v in a.items() if k != "wall_s"} != {k: v for k, v in b.items() if k != "wall_s"}:
                problems.append("the trial's summary differs from an uninterrupted run's")
    return problems


def campaign(command: str, root: Path, kills: list[str | float], straight: Path | None = None) -> tuple[list[Life], list[str]]:
    """Run ``command`` in ``root/run`` through one life per entry of ``kills`` (a named moment,
    or seconds after the life's start), then a last life to the end; ``(lives, problems)``."""
    out = root / "run"
    lives = []
    for i, kill in enumerate(kills):
        named = kill if isinstance(kill, str) else None
        after = None if isinstance(kill, str) else float(kill)
        lives.append(run_life(command, out, resume=i > 0, kill_at=named, kill_after_s=after))
    lives.append(run_life(command, out, resume=bool(kills)))
    return lives, check_lives(command, out, lives, straight)


def random_kills(command: str, root: Path, count: int, rng, straight: Life) -> tuple[list[tuple], list[str]]:
    """``count`` SIGKILLs of ``command``, each at a time drawn uniformly between 1 s and the
    ``straight`` (uninterrupted) run's duration after a life's start; a life that ends first is
    no kill, and the next kills go to a fresh run.  ``(table rows, problems)``."""
    rows, problems, kills, chain = [], [], 0, 0
    while kills < count:
        out, lives = root / f"chain-{chain}" / "run", []
        while kills < count:
            lives.append(run_life(command, out, resume=bool(lives), kill_after_s=round(rng.uniform(1.0, straight.seconds), 1)))
            if lives[-1].killed_at is None:                     # it ended before its kill
                break
            kills += 1
            tail = lives[-1].output.strip().splitlines()[-1:] or ["(nothing yet)"]
            record = lives[-1].record
            rows.append((command, chain, lives[-1].killed_at, record["steps"], len(record.get("examples", {})) or "-",
                         tail[0][:90]))
        if lives[-1].killed_at is not None:
            lives.append(run_life(command, out, resume=True))
        found = check_lives(command, out, lives, root / "straight")
        problems += found
        end = lives[-1].record
        rows.append((command, chain, "- (ran to the end)", end["steps"], len(end.get("examples", {})) or "-",
                     "checks passed" if not found else "; ".join(found)))
        chain += 1
    return rows, problems


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kills", type=int, default=20, help="random kills, spread evenly over the four commands")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    parser.add_argument("--root", default="runs/crash", help="where the runs go")
    parser.add_argument("--markdown", help="write the table here")
    args = parser.parse_args()
    import random
    import shutil

    rng = random.Random(args.seed)
    root = Path(args.root)
    shutil.rmtree(root, ignore_errors=True)
    rows, problems, durations = [], [], {}
    per = [args.kills // len(COMMANDS) + (i < args.kills % len(COMMANDS)) for i in range(len(COMMANDS))]
    for command, count in zip(COMMANDS, per):
        straight = run_life(command, root / command / "straight", resume=False)
        assert straight.returncode == 0, straight.output[-2000:]
        durations[command] = straight.seconds
        found_rows, found = random_kills(command, root / command, count, rng, straight)
        rows += found_rows
        problems += found
        print(f"{command}: uninterrupted {straight.seconds:.0f} s, {count} kills: {found or 'OK'}", flush=True)
    if args.markdown:
        lines = [f"# SIGKILL at random moments: {args.kills} kills, seed {args.seed}", "",
                 f"Written by `python -m tests.crash --kills {args.kills} --seed {args.seed} --markdown {args.markdown}` "
                 f"on {time.strftime('%Y-%m-%d')} (2-core CPU machine, beside other jobs).  Each command (in the small "
                 "configuration of `tests/crash.py`) ran once uninterrupted ("
                 + ", ".join(f"{c} {d:.0f} s" for c, d in durations.items()) + "), then again, its whole process group "
                 "killed with SIGKILL at a time drawn uniformly between 1 s and that duration after each life's start, "
                 "each next life resumed with `--resume`; a life that ended before its kill is no kill, and the next "
                 "kills went to a fresh run (chain).  Checks after each run's end (`tests/crash.py`): no verified example "
                 "lost, each life resumed at exactly the steps on record, the trainers' final state tensors and logs and "
                 "the experiment trial's summary equal to the uninterrupted run's.", "",
                 "| command | run | killed at (since the life's start) | steps on record | examples on record | "
                 "its last line of output / the checks |", "|---|---|---|---|---|---|"]
        lines += ["| " + " | ".join("none yet" if v is None else str(v).replace("|", "\\|") for v in row) + " |"
                  for row in rows]
        lines += ["", f"Kills: {sum(1 for r in rows if not str(r[2]).startswith('-'))}; problems found: {len(problems)}."]
        Path(args.markdown).write_text("\n".join(lines) + "\n")
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
