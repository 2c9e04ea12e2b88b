"""A catalogue of user-facing faults, each run as a real command, and the table of what comes of them.

Each :class:`Case` is one fault a user can meet: a bad flag, a damaged checkpoint or run file, a
task file with a bad entry, a place that cannot be written, a misbehaving OpenAI-compatible
server, a misuse of the environment's API.  Its ``setup`` makes what it needs in an empty
directory (``{DIR}`` in its arguments and its message), and its command runs there, in a
subprocess: ``cerlla ...`` as ``python -m cerlla ...``, and ``python -c CODE`` for the
environment's Python API.  ``{URL}`` is a local server that misbehaves on purpose, by the model
name asked for (``MisbehavingChat`` of ``tests/test_openai_backend.py``, every fault for good).

What must come of a case (:func:`problems`):

- its exit status: 2, or 0 where the documented outcome is success (``status``);
- no traceback on stderr;
- a failure's message is the last line of stderr and matches ``message``; no line before it
  holds "error" (those lines are argparse's usage, or the command's progress); a success prints
  a line matching ``message`` (on stdout or stderr);
- nothing lost: every file and folder ``setup`` made is still there, byte for byte (but lock
  files, ``.lock``: they are the run's lock, not its data), except a torn last line the case expects
  dropped (``torn``); and nothing was added, unless the case starts a run (``starts``: it claims
  the run directory, then meets the fault): a fault of the arguments is found before anything is
  touched.

A ``python -c`` case runs its code under a wrapper that prints the exception the code raises as
one line, ``Type: message``, and exits 2 (a user sees the same exception, with its traceback).

``python -m tests.faults --markdown docs/RELIABILITY.md`` runs every case and writes the table;
``tests/test_faults.py`` runs them as tests.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import date
from pathlib import Path
from typing import IO

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
LOCK_FILE = ".lock"
"""A run directory's lock file (:func:`cerlla.io.claim_run_dir`): rewritten by each process that claims it."""
DEAD_URL = "http://127.0.0.1:9/v1"
"""A server that is not there (the discard port: nothing listens on it)."""

REPORT = """\
import sys
try:
    exec(compile(sys.argv[1], "<python -c>", "exec"), {"__name__": "__main__"})
except Exception as err:
    print(f"{type(err).__name__}: {err}", file=sys.stderr)
    sys.exit(2)
"""
"""What a ``python -c CODE`` case runs: CODE, and the exception it raises as one line."""


@dataclass(frozen=True)
class Case:
    """One fault, the command that meets it, and what must come of it (see the module docstring)."""

    id: str
    fault: str
    argv: tuple[str, ...]
    """``("cerlla", ...)`` or ``("python", "-c", CODE)``; ``{DIR}`` and ``{URL}`` are filled in."""
    message: str
    """A regex the message must match (searched); ``{DIR}`` and ``{URL}`` are filled in, escaped."""
    setup: Callable[[Path], object] | None = None
    """Makes the case's files in DIR; may return something to ``close()`` once the command has run."""
    status: int = 2
    torn: str | None = None
    """A file (from DIR) whose torn last line the command drops, keeping every whole line."""
    starts: bool = False
    fast: bool = False
    """In the fast tier of the tests (``pytest -m 'not slow'``)."""
    timeout: float = 120.0


@dataclass
class Outcome:
    """What a case's command did, and what is wrong with it (``problems``: none when it passes)."""

    status: int | None
    stdout: str
    stderr: str
    seconds: float
    line: str = ""
    """The message: the last line of stderr, or for a success the line that matches."""
    problems: list[str] = field(default_factory=list)


# ---------------------------------------------------------------- what the cases make

def write(path: Path, text: str | bytes) -> Path:
    """Write ``path`` (its folders too); the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def file_in(name: str, text: str) -> Callable[[Path], Path]:
    """A setup that writes ``text`` to ``DIR/name``."""
    return lambda d: write(d / name, text)


def shipped_wvf(d: Path) -> Path:
    """A copy of the shipped WVF checkpoint and its ``.sha256`` in ``DIR/wvf``; its weights file."""
    from cerlla.wvf.checkpoint import WVF_FILE, default_wvf_dir

    for name in (WVF_FILE, WVF_FILE + ".sha256"):
        write(d / "wvf" / name, (default_wvf_dir() / name).read_bytes())
    return d / "wvf" / WVF_FILE


def flip_a_bit(path: Path, at: float) -> None:
    """Flip one bit of a safetensors file's tensor data (past its JSON header), ``at`` of the way in."""
    data = bytearray(path.read_bytes())
    start = 8 + int.from_bytes(data[:8], "little")
    data[start + int((len(data) - start) * at)] ^= 0x10
    path.write_bytes(bytes(data))


def flipped_shipped_wvf(d: Path) -> None:
    """The shipped checkpoint's copy, a bit flipped near its end (its ``.sha256`` beside it)."""
    flip_a_bit(shipped_wvf(d), 0.9)


def flipped_saved_wvf(d: Path) -> None:
    """The shipped WVFs saved again by ``save_wvf`` (which writes the checksum), one bit flipped."""
    from cerlla.wvf.checkpoint import load_wvf, save_wvf

    wvf = load_wvf()
    flip_a_bit(save_wvf(d / "wvf", wvf.network, wvf.symbol_map, wvf.pretrain_steps, wvf.seed), 0.5)


def truncated_wvf(d: Path) -> None:
    """The shipped checkpoint's copy, cut after 1000 bytes (a copy or a download cut short)."""
    path = shipped_wvf(d)
    path.write_bytes(path.read_bytes()[:1000])


def empty_sidecar_wvf(d: Path) -> None:
    write(shipped_wvf(d).with_suffix(".safetensors.sha256"), "")


def resaved_wvf(edit: Callable[[dict, dict], None]) -> Callable[[Path], None]:
    """A setup: the shipped WVF checkpoint's tensors and metadata, changed by ``edit(tensors,
    metadata)``, saved as ``DIR/wvf/wvf.safetensors`` (without a checksum, as older checkpoints)."""
    def setup(d: Path) -> None:
        from safetensors import safe_open
        from safetensors.torch import load_file, save_file

        from cerlla.wvf.checkpoint import WVF_FILE, default_wvf_dir

        source = default_wvf_dir() / WVF_FILE
        tensors = load_file(str(source))
        with safe_open(str(source), framework="pt") as f:
            metadata = dict(f.metadata())
        edit(tensors, metadata)
        (d / "wvf").mkdir()
        save_file(tensors, str(d / "wvf" / WVF_FILE), metadata=metadata)
    return setup


def nan_weight(tensors: dict, metadata: dict) -> None:
    next(t for t in tensors.values() if t.is_floating_point()).view(-1)[0] = float("nan")


def narrower_network(tensors: dict, metadata: dict) -> None:
    metadata["network"] = json.dumps({**json.loads(metadata["network"]), "channels": 8})


def train_state_as_wvf(d: Path) -> None:
    """What a pretraining run's ``train_state.safetensors`` looks like to ``load_wvf``: tensors,
    and metadata without the WVF format tag."""
    import torch
    from safetensors.torch import save_file

    (d / "run").mkdir()
    save_file({"online.pixels.weight": torch.zeros(2)}, str(d / "run" / "train_state.safetensors"),
              metadata={"config": "{}", "counter": "{}"})


GOOD = json.dumps({"instruction": "pick up a red key", "expression": "Symbol_1", "success": 1.0, "env_steps": 5})
OTHER = json.dumps({"instruction": "pick up a ball", "expression": "Symbol_2", "success": 0.98, "env_steps": 9})


def learn_run(examples: str | None = GOOD + "\n", state: dict | None = None, raw_state: str | None = None,
              config: dict | None = None, unsaved: dict | None = None) -> Callable[[Path], None]:
    """A setup: a `cerlla learn` run in ``DIR/run``: its ``examples.jsonl`` (``examples``), a
    ``state.json`` of the shape ``Learner.save`` writes (its config that of ``LearnConfig(**config)``
    with the entries ``unsaved``, values no run saves, over it; entries ``state`` over the whole, or
    the text ``raw_state`` instead) and a ``log.csv``."""
    def setup(d: Path) -> None:
        from dataclasses import asdict

        from cerlla.parser.protocol import LearnConfig
        from cerlla.parser.run import STATE_TYPES

        whole = {key: kind() if isinstance(kind, type) else 0 for key, kind in STATE_TYPES.items()}
        whole["config"] = asdict(LearnConfig(**(config or {})).effective()) | (unsaved or {})
        write(d / "run" / "state.json", raw_state if raw_state is not None else json.dumps({**whole, **(state or {})}))
        write(d / "run" / "log.csv", "env_steps,learning_episodes,solved,eval_mean,oracle_mean,wall_s\n0,0,0,0.0,1.0,1.0\n")
        if examples is not None:
            write(d / "run" / "examples.jsonl", examples)
    return setup


OPENAI_RUN = {"llm": "openai:m", "protocol": "paper"}
"""The config of a run whose language model is behind a server (paper protocol): resuming it loads no model."""


def together(*setups: Callable[[Path], object]) -> Callable[[Path], None]:
    """A setup that runs each of ``setups``."""
    def setup(d: Path) -> None:
        for each in setups:
            each(d)
    return setup


def locked_dir(d: Path) -> IO[str]:
    """``DIR/run``, locked by this process (as a running `cerlla learn` holds it); the open lock."""
    from cerlla.io import claim_run_dir

    (d / "run").mkdir()
    return claim_run_dir(d / "run")


TINY_PRETRAIN = ("--num-envs", "8", "--steps-per-update", "8", "--batch-size", "16", "--buffer-size", "2000",
                 "--learning-starts", "64", "--eval-every", "1000000000", "--eval-episodes", "1", "--channels", "4",
                 "--hidden", "16")
"""Pretraining settings small enough to run in seconds."""


def pretrained_run(d: Path) -> None:
    """A finished 64-step pretraining run (:data:`TINY_PRETRAIN`) in ``DIR/run``."""
    from cerlla.cli import build_parser
    from cerlla.config import config_from_args
    from cerlla.wvf.pretrain import Pretrainer

    args = build_parser().parse_args(["pretrain", "--steps", "64", *TINY_PRETRAIN, "--out", str(d / "run")])
    Pretrainer(config_from_args(args._config_cls, args)).run(progress=lambda line: None)


def truncated_parser(d: Path) -> None:
    """A run whose fine-tuned parser's weights file was cut short (a small model of the same kind)."""
    from transformers import LlamaConfig, LlamaForCausalLM
    from transformers.utils import logging

    logging.disable_progress_bar()
    learn_run()(d)
    config = LlamaConfig(vocab_size=32, hidden_size=8, intermediate_size=16, num_hidden_layers=1,
                         num_attention_heads=1, num_key_value_heads=1)
    LlamaForCausalLM(config).save_pretrained(d / "run" / "parser")
    weights = d / "run" / "parser" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])


def tasks_file(bad: str) -> Callable[[Path], Path]:
    """A setup: ``DIR/mine.jsonl``, a good task on line 1 and ``bad`` on line 2."""
    good = json.dumps({"instruction": "fetch a red key", "goals": [["red", "key"]]})
    return file_in("mine.jsonl", f"{good}\n{bad}\n")


def finished_experiment(d: Path) -> None:
    """An experiment of one baseline trial, finished with 1,000 steps (its ``trial.json`` says so)."""
    write(d / "exp" / "experiment.json", json.dumps({"kind": "heldout", "agents": ["baseline"], "seeds": [0],
                                                     "baseline_view": "egocentric"}))
    trial = d / "exp" / "baseline" / "trial-0"
    write(trial / "trial.json", json.dumps({"command": ["train-baseline", "--encoder", "gru", "--steps", "1000",
                                                       "--out", str(trial)]}))
    write(trial / "summary.json", json.dumps({"env_steps": 1000, "train_mean": 0.1, "held_out_mean": 0.1}))


def unfinished_experiment(d: Path) -> None:
    """An experiment of three baseline trials whose first was cut short."""
    write(d / "exp" / "experiment.json", json.dumps({"kind": "heldout", "agents": ["baseline"], "trials": 3,
                                                     "baseline_view": "egocentric"}))
    write(d / "exp" / "baseline" / "trial-0" / "stdout.log", "steps 64/256\n")


# ---------------------------------------------------------------- the catalogue

def cerlla(*args: str) -> tuple[str, ...]:
    return ("cerlla", *args)


def python(code: str) -> tuple[str, ...]:
    return ("python", "-c", code)


MAKE = 'import gymnasium, cerlla; env = gymnasium.make("cerlla/PickUpObject-v0"); '
"""The start of a snippet that makes the Minigrid environment as Gymnasium users do."""
TWIN = "import numpy as np; from cerlla.env.vector import PickUpVectorEnv; env = PickUpVectorEnv(3); "
"""The start of a snippet that makes the batched twin of three rooms."""
SERVER = ("--base-url", "{URL}", "--protocol", "paper", "--out", "{DIR}/run")
"""`cerlla learn` flags of a run against the misbehaving server."""
SERVER_SAYS = r"^cerlla learn: error: the server at {URL} "


def bad_flag(command: str, flag: str, value: str, says: str, *, fast: bool = False) -> Case:
    """A case of a flag's value refused as the flag is parsed (argparse's message: ``says``)."""
    return Case(f"{command}-{flag.lstrip('-')}={value}", f"`{flag} {value}` on `cerlla {command}`", cerlla(command, flag, value),
                rf"^cerlla {command}: error: argument {flag}: {says}$", fast=fast)


def server_fault(model: str, fault: str, says: str, *extra: str, timeout: float = 120.0) -> Case:
    """A case of `cerlla learn` against the misbehaving server, asking for ``model`` (its fault)."""
    return Case(f"openai-{model}", fault, cerlla("learn", "--llm", f"openai:{model}", *extra, *SERVER),
                SERVER_SAYS + says, starts=True, timeout=timeout)


def store_line(name: str, fault: str, line: str, says: str) -> Case:
    """A case of a bad second line in a run's ``examples.jsonl``, met by ``cerlla parse --examples``."""
    return Case(f"store-{name}", f"`examples.jsonl`: {fault}", cerlla("parse", "--examples", "--run", "{DIR}/run"),
                r"^cerlla parse: error: {DIR}/run/examples\.jsonl, line 2: " + says,
                learn_run(examples=f"{GOOD}\n{line}\n{OTHER}\n"))


def run_state(name: str, fault: str, says: str, **state) -> Case:
    """A case of a bad ``state.json``, met by ``cerlla parse --examples``."""
    return Case(f"state-{name}", f"`state.json`: {fault}", cerlla("parse", "--examples", "--run", "{DIR}/run"),
                r"^cerlla parse: error: {DIR}/run/state\.json: " + says, learn_run(**state))


def task_entry(name: str, fault: str, entry: str, says: str) -> Case:
    """A case of a bad second entry in a task file, met by ``cerlla tasks --family FILE``."""
    return Case(f"tasks-{name}", f"a task file: {fault}", cerlla("tasks", "--family", "{DIR}/mine.jsonl"),
                r"^cerlla tasks: error: {DIR}/mine\.jsonl, line 2" + says, tasks_file(entry))


def misuse(name: str, fault: str, code: str, says: str, *, fast: bool = False) -> Case:
    """A case of the environment's API misused by ``code`` (``python -c``), and the exception it must raise."""
    return Case(f"env-{name}", fault, python(code), says, fast=fast)


AT_LEAST = "must be at least {}, got {}"
CASES: list[Case] = [
    # ------------------------------------------------------------ flags, checked as they are parsed
    bad_flag("pretrain", "--steps", "0", AT_LEAST.format(1, 0), fast=True),
    bad_flag("pretrain", "--steps", "-1", AT_LEAST.format(1, -1)),
    bad_flag("pretrain", "--eval-every", "0", AT_LEAST.format(1, 0)),
    bad_flag("pretrain", "--checkpoint-every", "0", AT_LEAST.format(1, 0)),
    *(bad_flag(command, "--seed", "-1", AT_LEAST.format(0, -1))
      for command in ("evaluate", "render", "episode", "learn", "pretrain", "train-baseline")),
    bad_flag("learn", "--threshold", "1.5", "must be between 0 and 1, got 1.5"),
    bad_flag("learn", "--temperature", "nan", "nan is not a number"),
    Case("learn-unknown-llm", "an unknown `--llm`", cerlla("learn", "--llm", "nonsense", "--out", "{DIR}/run"),
         r"^cerlla learn: error: unknown --llm 'nonsense': use 'local' or 'openai:MODEL'$"),
    Case("learn-task-ids", "`--task-ids` naming a task that is not in the family",
         cerlla("learn", "--task-ids", "3,999", "--out", "{DIR}/run"),
         r"^cerlla learn: error: task number 2 of '3,999' is '999': expected a number in 0\.\.161"),

    # ------------------------------------------------------------ run directories
    Case("learn-out-holds-run", "`--out` holding a run, without `--resume` or `--overwrite`",
         cerlla("learn", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --out {DIR}/run holds a run \(examples\.jsonl, state\.json, log\.csv\): --resume "
         r"continues it, --overwrite starts it again", learn_run()),
    Case("learn-overwrite-bad-llm", "`--overwrite` of a run with another argument wrong: the run is kept",
         cerlla("learn", "--overwrite", "--llm", "foo", "--out", "{DIR}/run"),
         r"^cerlla learn: error: unknown --llm 'foo'", learn_run()),
    Case("learn-overwrite-bad-family", "`--overwrite` of a run with a bad task file: the run is kept",
         cerlla("learn", "--overwrite", "--family", "{DIR}/mine.jsonl", "--out", "{DIR}/run"),
         r"^cerlla learn: error: {DIR}/mine\.jsonl, line 2 .*unknown colour 'pink'",
         together(learn_run(), tasks_file(json.dumps({"instruction": "a pink key", "goals": [["pink", "key"]]})))),
    Case("learn-resume-overwrite", "`--resume` and `--overwrite` together",
         cerlla("learn", "--resume", "--overwrite", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --resume continues a run and --overwrite starts it again: give one of them$",
         learn_run()),
    Case("learn-resume-other-settings", "`learn --resume` with another seed and protocol than the run's",
         cerlla("learn", "--resume", "--seed", "1", "--protocol", "paper", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --resume: {DIR}/run was started with other settings: .*--seed 0 \(now 1\)"
         r".*--protocol cerlla \(now paper\)", learn_run()),
    Case("learn-start-from-own-out", "`--start-from` the run `--overwrite` would delete: refused, kept",
         cerlla("learn", "--start-from", "{DIR}/run", "--overwrite", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --start-from {DIR}/run is this run's own --out", learn_run()),
    Case("learn-start-from-other-wvf", "`--start-from` a run that learnt on other WVFs (its symbols mean other attributes)",
         cerlla("learn", "--start-from", "{DIR}/run", "--out", "{DIR}/new"),
         r"^cerlla learn: error: --start-from {DIR}/run learnt on other WVFs than --wvf \(the shipped\) "
         r"\(SHA-256 000000000000\.\.\.", learn_run(state={"wvf_sha256": "0" * 64})),
    Case("learn-paper-vouch", "`--protocol paper` with cerlla's `--vouch` (it would be turned off)",
         cerlla("learn", "--protocol", "paper", "--vouch", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --protocol paper runs as published, without --vouch or --ground"),
    Case("learn-vouch-rollouts", "`--vouch` with `--verify rollouts` (it would do nothing)",
         cerlla("learn", "--vouch", "--verify", "rollouts", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --vouch keeps a reading on goal verification's episodes: it needs --verify goals"),
    Case("learn-ground-analogy", "`--ground` beside the analogy parse (it would do nothing)",
         cerlla("learn", "--ground", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --ground is the grounded T=0 parse in place of the analogy parse .* add --no-analogy"),
    Case("learn-task-ids-half", "`--task-ids` with `--tasks half` (the split would be dropped)",
         cerlla("learn", "--tasks", "half", "--task-ids", "1,2", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --task-ids picks the training tasks itself: give it with --tasks all, not --tasks half$"),
    Case("learn-half-of-one", "`--tasks half` of a one-task file (no training task left)",
         cerlla("learn", "--family", "{DIR}/one.jsonl", "--tasks", "half", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --tasks half of {DIR}/one\.jsonl's 1 task leaves no training task",
         file_in("one.jsonl", json.dumps({"instruction": "fetch a red key", "goals": [["red", "key"]]}) + "\n")),
    Case("learn-locked", "`--out` a run another process is running in",
         cerlla("learn", "--llm", "openai:m", *SERVER),
         rf"^cerlla learn: error: --out {{DIR}}/run is in use by process {os.getpid()}: wait for it to end",
         locked_dir),
    Case("pretrain-out-file", "`--out` naming a file", cerlla("pretrain", "--out", "{DIR}/afile"),
         r"^cerlla pretrain: error: --out {DIR}/afile is a file, not a directory", file_in("afile", "notes\n")),
    Case("pretrain-out-under-file", "`--out` inside a regular file (a place that cannot be written)",
         cerlla("pretrain", "--out", "{DIR}/afile/run"),
         r"^cerlla pretrain: error: --out {DIR}/afile/run cannot be written", file_in("afile", "notes\n")),
    Case("pretrain-out-proc", "`--out` inside /proc (cannot be written, even by root)",
         cerlla("pretrain", "--out", "/proc/cerlla-faults"),
         r"^cerlla pretrain: error: (--out )?/proc/cerlla-faults(: No such file or directory| cannot be written)"),
    Case("pretrain-resume-no-checkpoint", "`pretrain --resume` before the first checkpoint: says so, starts at 0",
         cerlla("pretrain", "--resume", "--steps", "64", *TINY_PRETRAIN, "--out", "{DIR}/run"),
         r"^--resume: {DIR}/run has no checkpoint yet \(the first is written at 64 steps\): starting from step 0$",
         status=0, starts=True),
    Case("pretrain-resume-other-seed", "`pretrain --resume` with another seed than the run's",
         cerlla("pretrain", "--resume", "--seed", "1", "--steps", "128", *TINY_PRETRAIN, "--out", "{DIR}/run"),
         r"^cerlla pretrain: error: cannot resume {DIR}/run: it was started with other settings: "
         r"seed \(--seed 0, now 1\)", pretrained_run, starts=True),
    Case("pretrain-resume-damaged-state", "`pretrain --resume` of a run whose training state is garbage",
         cerlla("pretrain", "--resume", "--out", "{DIR}/run"),
         r"^cerlla pretrain: error: {DIR}/run/train_state\.safetensors is corrupted or not a safetensors file",
         together(file_in("run/train_state.safetensors", "half a checkpoint"), file_in("run/log.csv", "env_steps\n")),
         starts=True),
    Case("experiment-unfinished-trial", "an experiment whose trial was cut short, run again without `--resume`",
         cerlla("experiment", "heldout", "--agents", "baseline", "--trials", "1", "--out", "{DIR}/exp"),
         r"^cerlla experiment: error: {DIR}/exp/baseline/trial-0 holds an earlier trial: pass --resume",
         unfinished_experiment),
    Case("experiment-finished-other-settings", "`--resume` of an experiment whose finished trial ran other settings",
         cerlla("experiment", "heldout", "--agents", "baseline", "--trials", "1", "--resume", "--out", "{DIR}/exp"),
         r"^cerlla experiment: error: {DIR}/exp/baseline/trial-0 holds baseline trial 0 run with other settings: "
         r".*--steps 1000 \(now 200000\).*use another --out", finished_experiment),
    Case("task-success-state-list", "`task-success` of a run whose `state.json` is a list",
         cerlla("task-success", "{DIR}/run"),
         r"^cerlla task-success: error: {DIR}/run/state\.json: a run state is a JSON object, got list$",
         learn_run(raw_state="[]")),

    # ------------------------------------------------------------ checkpoints
    Case("wvf-flipped-bit-shipped", "a copy of the shipped checkpoint with one bit flipped in its tensor data",
         cerlla("evaluate", "--wvf", "{DIR}/wvf", "--episodes", "1"),
         r"^cerlla evaluate: error: {DIR}/wvf/wvf\.safetensors is damaged: its content \(wvf\.safetensors\.sha256\) "
         r"does not match the checksum", flipped_shipped_wvf),
    Case("wvf-flipped-bit-saved", "a saved checkpoint (checksum in its metadata) with one bit flipped",
         cerlla("explain", "Symbol_0", "--wvf", "{DIR}/wvf"),
         r"^cerlla explain: error: {DIR}/wvf/wvf\.safetensors is damaged: its tensor data does not match the checksum",
         flipped_saved_wvf),
    Case("wvf-truncated", "a truncated checkpoint: refused before the language model loads, no run started",
         cerlla("learn", "--wvf", "{DIR}/wvf", "--out", "{DIR}/run"),
         r"^cerlla learn: error: {DIR}/wvf/wvf\.safetensors is corrupted or not a safetensors file", truncated_wvf),
    Case("wvf-nan", "a checkpoint whose weights hold NaN",
         cerlla("render", "--expression", "Symbol_0", "--wvf", "{DIR}/wvf", "--out", "{DIR}/e.gif"),
         r"^cerlla render: error: {DIR}/wvf/wvf\.safetensors: the weights '[\w.]+' hold NaN or infinite values",
         resaved_wvf(nan_weight)),
    Case("wvf-other-network", "a checkpoint whose weights do not fit the network its metadata declares",
         cerlla("explain", "Symbol_0", "--wvf", "{DIR}/wvf"),
         r"^cerlla explain: error: {DIR}/wvf/wvf\.safetensors does not match the network it declares .*size mismatch",
         resaved_wvf(narrower_network)),
    Case("wvf-train-state", "a pretraining run's training state given as `--wvf`",
         cerlla("evaluate", "--wvf", "{DIR}/run/train_state.safetensors"),
         r"^cerlla evaluate: error: {DIR}/run/train_state\.safetensors is not a cerlla WVF checkpoint \(format None",
         train_state_as_wvf),
    Case("wvf-empty-sidecar", "the shipped checkpoint's `.sha256` file empty (a copy cut off)",
         cerlla("evaluate", "--wvf", "{DIR}/wvf", "--episodes", "1"),
         r"^cerlla evaluate: error: {DIR}/wvf/wvf\.safetensors is damaged: its content \(wvf\.safetensors\.sha256\) "
         r"does not match", empty_sidecar_wvf),
    Case("parser-truncated", "a run's fine-tuned parser whose weights file was cut short",
         cerlla("parse", "pick up a red key", "--run", "{DIR}/run"),
         r"^cerlla parse: error: the saved parser in {DIR}/run/parser is damaged \(.*\): restore it", truncated_parser),
    Case("bench-parse-no-parser", "`bench parse --run` of a run with no parser saved yet",
         cerlla("bench", "parse", "--run", "{DIR}/run"),
         r"^cerlla bench: error: {DIR}/run/parser holds no saved parser \(no config\.json\)", learn_run()),

    # ------------------------------------------------------------ run files
    Case("store-torn-last-line", "`examples.jsonl`: a torn last line (a kill during an append), read by another "
         "process: left out, reported, the file its run's to mend", cerlla("parse", "--examples", "--run", "{DIR}/run"),
         r"^{DIR}/run/examples\.jsonl, line 2: a torn last line \(an append cut short\) is left out$",
         learn_run(examples=f"{GOOD}\n{OTHER[:30]}"), status=0),
    store_line("torn-middle-line", "a torn line that is not the last", OTHER[:30], r"not a verified example"),
    store_line("unknown-key", "a line with an unknown key", OTHER[:-1] + ', "extra": 1}',
               r"not a verified example \(unknown key 'extra'\)"),
    store_line("wrong-type", "a line whose success rate is a string", OTHER.replace("0.98", '"high"'),
               r"not a verified example \('success' has the wrong type \(str; expected int or float\)\)"),
    store_line("bad-expression", "a line whose expression does not parse", OTHER.replace('"Symbol_2"', '"Symbol_2 &"'),
               r"not a verified example \(.*position"),
    store_line("vouched-not-bool", "a line whose vouched flag is not true or false", OTHER[:-1] + ', "vouched": "yes"}',
               r"not a verified example \('vouched' has the wrong type \(str; expected bool\)\)"),
    run_state("unknown-key", "an unknown key", r"unknown key 'extra'$", state={"extra": 1}),
    run_state("list", "a list", r"a run state is a JSON object, got list$", raw_state="[]"),
    run_state("wrong-type", "a count that is a string", r"'episodes' is missing or not of type int", state={"episodes": "ten"}),
    run_state("garbled", "not JSON", r"not a readable run state \(", raw_state='{"config": {"seed": 0'),
    run_state("word-record", "a word record (`--vouch`) that is not two word counts",
              r"'word_record' is \[right marks, wrong marks\], two \{word: count\} objects$", state={"word_record": [{}]}),
    Case("state-config-wrong-type", "`state.json`: a setting of the wrong type in its config",
         cerlla("parse", "--examples", "--run", "{DIR}/run"), r"^cerlla parse: error: {DIR}/run/state\.json, config: 'family'",
         learn_run(unsaved={"family": 5})),
    Case("parse-not-a-run", "`parse --run` of a directory that is not a learning run",
         cerlla("parse", "pick up a red key", "--run", "{DIR}"),
         r"^cerlla parse: error: {DIR} is not a learning run \(no state\.json\)"),
    Case("parse-no-parser", "`parse` of a run that has not saved its fine-tuned parser yet",
         cerlla("parse", "pick up a red key", "--run", "{DIR}/run"),
         r"^cerlla parse: error: {DIR}/run has no fine-tuned parser yet", learn_run()),
    Case("parse-nothing", "`parse` with no instructions, `--all` or `--examples`", cerlla("parse", "--run", "{DIR}/run"),
         r"^cerlla parse: error: give instructions, '-' to read them from standard input, or --all, or --examples$", learn_run()),
    Case("parse-stdin-and-more", "`parse -` (instructions from standard input) beside other instructions",
         cerlla("parse", "-", "pick up a red key", "--run", "{DIR}/run"),
         r"^cerlla parse: error: '-' reads the instructions from standard input: give it alone, without other "
         r"instructions, --all or --examples$", learn_run()),
    Case("parse-all-and-instructions", "`parse --all` beside given instructions (they would be dropped)",
         cerlla("parse", "--all", "pick up a red key", "--run", "{DIR}/run"),
         r"^cerlla parse: error: --all parses the family instead of given instructions: give one or the other$",
         learn_run()),
    Case("evaluate-run-and-wvf", "`evaluate --run` with `--wvf` and `--oracle` (the run's own WVFs are used)",
         cerlla("evaluate", "--run", "{DIR}/run", "--wvf", "{DIR}/wvf", "--oracle"),
         r"^cerlla evaluate: error: --wvf, --oracle are for the WVFs' own evaluation: --run evaluates the run's "
         r"parser on its own WVFs", learn_run()),
    Case("evaluate-family-alone", "`evaluate --family` without `--oracle` (the family would not be read)",
         cerlla("evaluate", "--family", "extended"),
         r"^cerlla evaluate: error: --family chooses the tasks of --oracle \(or of --run\): add one of them$"),
    Case("evaluate-t0-parse-alone", "`evaluate --t0-parse` without `--run`",
         cerlla("evaluate", "--t0-parse", "plain"),
         r"^cerlla evaluate: error: --t0-parse is for --run \(a learning run's T=0 parse\)$", fast=True),
    Case("render-no-expression", "`render` without `--expression`", cerlla("render"),
         r"^cerlla render: error: the following arguments are required: --expression$"),
    Case("learn-resume-bad-store", "`learn --resume` of a run whose `examples.jsonl` has a bad line: refused, kept",
         cerlla("learn", "--resume", "--llm", "openai:m", *SERVER),
         r"^cerlla learn: error: {DIR}/run/examples\.jsonl, line 1: not a verified example",
         learn_run(examples='{"instruction": "pick up a key"}\n', config=OPENAI_RUN), starts=True),

    # ------------------------------------------------------------ task files, tasks, expressions, output files
    task_entry("unknown-colour", "an unknown colour", json.dumps({"instruction": "a pink key", "goals": [["pink", "key"]]}),
               r" .*goal 1 has the unknown colour 'pink'"),
    task_entry("not-json", "a line that is not JSON", '{"instruction": "x", "goals": [', r": not valid JSON"),
    task_entry("unknown-key", "a misspelt key", json.dumps({"instruction": "x", "goal": [["red", "key"]]}),
               r": unknown key 'goal'"),
    task_entry("twice", "an instruction given twice with different goals",
               json.dumps({"instruction": "fetch a red key", "goals": [["blue", "key"]]}),
               r": 'fetch a red key' is also at line 1 with another goal set"),
    Case("tasks-missing-file", "`--family` naming a task file that does not exist",
         cerlla("evaluate", "--oracle", "--family", "{DIR}/mine.jsonl", "--episodes", "1"),
         r"^cerlla evaluate: error: {DIR}/mine\.jsonl: no such task file$"),
    Case("episode-unknown-task", "an instruction that is no task", cerlla("episode", "--task", "pick up a unicorn"),
         r"^cerlla episode: error: no task has the instruction 'pick up a unicorn'; `cerlla tasks` lists them$"),
    Case("render-bad-expression", "an expression cut short", cerlla("render", "--expression", "Symbol_1 &"),
         r"^cerlla render: error: .*dangling operator '&'.*position"),
    Case("render-out-missing-folder", "`render --out` in a folder that does not exist",
         cerlla("render", "--expression", "Symbol_0", "--out", "{DIR}/gifs/e.gif"),
         r"^cerlla render: error: --out {DIR}/gifs/e\.gif: the folder {DIR}/gifs does not exist"),
    Case("render-out-directory", "`render --out` naming a directory",
         cerlla("render", "--expression", "Symbol_0", "--out", "{DIR}"),
         r"^cerlla render: error: --out {DIR} is a directory: give a file name"),

    # ------------------------------------------------------------ the OpenAI-compatible backend
    server_fault("locked", "a server that refuses the API key (401)", r"refused the API key \(401\): check \$OPENAI_API_KEY"),
    server_fault("missing", "a server without the model asked for (404)",
                 r"has no model 'missing' \(404\): check the name in --llm openai:MODEL"),
    server_fault("bad", "a server that refuses the request (400)", r"refused the request \(400\): .*unknown field grammar"),
    server_fault("empty", "a server that answers `{}`", r"sent a reply without choices 5 times"),
    server_fault("garbled", "a server whose body is not JSON", r"sent a reply that is not a completion .* 5 times"),
    server_fault("flaky", "a server that keeps failing with 503 (retried with back-off)",
                 r"kept failing \(503\) after 4 retries"),
    server_fault("silent", "a server that accepts the connection and never answers in time",
                 r"did not answer within 1 s \(4 retries\)$", "--timeout", "1", timeout=40),
    Case("openai-unreachable", "no server at `--base-url`",
         cerlla("learn", "--llm", "openai:m", "--base-url", DEAD_URL, "--protocol", "paper", "--out", "{DIR}/run"),
         rf"^cerlla learn: error: cannot reach the server at {re.escape(DEAD_URL)} \(4 retries\)", starts=True),
    Case("openai-malformed-url", "a `--base-url` without its scheme",
         cerlla("learn", "--llm", "openai:m", "--base-url", "127.0.0.1:8000/v1", "--protocol", "paper", "--out", "{DIR}/run"),
         r"^cerlla learn: error: --base-url '127\.0\.0\.1:8000/v1' is not an http\(s\) URL"),
    Case("openai-no-key", "`--llm openai:MODEL` without `$OPENAI_API_KEY` or `--base-url`",
         cerlla("learn", "--llm", "openai:gpt-4o", "--protocol", "paper", "--out", "{DIR}/run"),
         r"^cerlla learn: error: set OPENAI_API_KEY to use OpenAI, or give --base-url for another server$"),
    Case("openai-cerlla-protocol", "`--llm openai:MODEL` with the cerlla protocol, which fine-tunes the local model",
         cerlla("learn", "--llm", "openai:m", "--base-url", "{URL}", "--out", "{DIR}/run"),
         r"^cerlla learn: error: the cerlla protocol fine-tunes the local model; use --protocol paper"),

    # ------------------------------------------------------------ the environment's API
    misuse("step-before-reset", "`step` before `reset`", MAKE + "env.step(0)", r"^ResetNeeded: .*before .*reset", fast=True),
    misuse("step-after-end", "`step` after the agent picked an object, without `reset`",
           MAKE + "env.reset(seed=0); env.action_space.seed(0); "
                  "any(env.step(env.action_space.sample())[2] for _ in range(99)); env.step(0)",
           r"^ResetNeeded: step\(\) called before reset\(\) or after the episode ended"),
    misuse("action-7", "action 7 (there are 7: 0..6)", MAKE + "env.reset(seed=0); env.step(7)",
           r"^ValueError: Unknown action: 7$", fast=True),
    misuse("action-3.9", "action 3.9", MAKE + "env.reset(seed=0); env.step(3.9)", r"^ValueError: Unknown action: 3\.9$"),
    misuse("action-nan", "action NaN", MAKE + "env.reset(seed=0); env.step(float('nan'))",
           r"^ValueError: Unknown action: nan$"),
    misuse("action-array", "two actions to the single environment",
           "import numpy as np; " + MAKE + "env.reset(seed=0); env.step(np.array([3, 2]))",
           r"^ValueError: expected one action, got an array of shape \(2,\)$"),
    misuse("max-steps-0", "`max_steps=0`", 'import gymnasium, cerlla; gymnasium.make("cerlla/PickUpObject-v0", max_steps=0)',
           r"^ValueError: max_steps must be at least 1, got 0$"),
    misuse("twin-step-before-reset", "the batched twin: `step` before `reset`", TWIN + "env.step(np.zeros(3, dtype=int))",
           r"^ResetNeeded: step\(\) called before reset\(\)"),
    misuse("twin-wrong-shape", "the batched twin: two actions for three rooms",
           TWIN + "env.reset(seed=0); env.step(np.zeros(2, dtype=int))",
           r"^ValueError: expected 3 actions \(shape \(3,\)\), got shape \(2,\)$", fast=True),
    misuse("twin-action-3.9", "the batched twin: action 3.9, as the Minigrid environment",
           TWIN + "env.reset(seed=0); env.step(np.array([0, 3.9, 0]))", r"^ValueError: Unknown action: 3\.9$"),
    misuse("twin-task-count", "the batched twin: two task indices for three rooms",
           TWIN + 'env.reset(seed=0, options={"task": [0, 1]})', r"^ValueError: got 2 task indices for 3 envs$"),
]


# ---------------------------------------------------------------- running a case

def environment() -> dict[str, str]:
    """The commands' environment: this one, headless, offline, without an OpenAI key, this checkout first."""
    env = {k: v for k, v in os.environ.items() if k != "OPENAI_API_KEY"}
    path = os.pathsep.join(filter(None, (str(ROOT), env.get("PYTHONPATH"))))
    return {**env, "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy", "HF_HUB_OFFLINE": "1", "PYTHONPATH": path}


def filled(text: str, directory: Path, url: str, escape=lambda s: s) -> str:
    return text.replace("{DIR}", escape(str(directory))).replace("{URL}", escape(url))


def command_line(case: Case, directory: Path, url: str) -> list[str]:
    """The argv that runs ``case`` (``python`` is this interpreter)."""
    argv = [filled(a, directory, url) for a in case.argv]
    if argv[0] == "cerlla":
        return [sys.executable, "-m", "cerlla", *argv[1:]]
    return [sys.executable, "-c", REPORT, argv[2]]


def snapshot(directory: Path) -> dict[str, bytes | None]:
    """Everything under ``directory`` but lock files, by its path from there: a folder (``None``), a
    file's bytes."""
    return {str(p.relative_to(directory)): None if p.is_dir() else p.read_bytes()
            for p in sorted(directory.rglob("*")) if p.name != LOCK_FILE}


def lost_files(case: Case, before: dict[str, bytes | None], after: dict[str, bytes | None]) -> list[str]:
    """What ``case``'s command lost or changed of what was there ``before`` it, or added where it must not."""
    found = []
    for name, data in before.items():
        kept = data[:data.rfind(b"\n") + 1] if data is not None and name == case.torn else data
        if name not in after:
            found.append(f"{name} was deleted")
        elif after[name] != kept:
            found.append(f"{name} was changed" if name != case.torn else f"{name} lost more than its torn last line")
    if not case.starts:
        found += [f"{name} was made by a refused command" for name in sorted(after.keys() - before.keys())]
    return found


def problems(case: Case, outcome: Outcome, directory: Path, url: str) -> list[str]:
    """What is wrong with ``outcome`` for ``case`` (see the module docstring); sets ``outcome.line``."""
    if outcome.status is None:
        return [f"no end within {case.timeout:g} s"]
    found = []
    if outcome.status != case.status:
        found.append(f"exit status {outcome.status}, expected {case.status}")
    if "Traceback" in outcome.stderr:
        found.append("a traceback on stderr")
    pattern = re.compile(filled(case.message, directory, url, re.escape))
    lines = [line for line in outcome.stderr.splitlines() if line.strip()]
    if case.status == 0:
        said = [line for line in outcome.stdout.splitlines() + lines if pattern.search(line)]
        outcome.line = said[0] if said else (lines or outcome.stdout.splitlines() or [""])[-1]
        if not said:
            found.append("no line of the output matches the message")
        return found
    outcome.line = lines[-1] if lines else ""
    if not pattern.search(outcome.line):
        found.append("the last line of stderr does not match the message")
    if any("error" in line.lower() for line in lines[:-1]):
        found.append("stderr says 'error' before its last line")
    return found


def run_case(case: Case, directory: Path, url: str) -> Outcome:
    """Set ``case`` up in ``directory`` (empty), run its command there, and judge what came of it."""
    held = case.setup(directory) if case.setup else None
    before = snapshot(directory)
    start = time.perf_counter()
    try:
        proc = subprocess.run(command_line(case, directory, url), cwd=directory, env=environment(), capture_output=True,
                              text=True, timeout=case.timeout)
        outcome = Outcome(proc.returncode, proc.stdout, proc.stderr, time.perf_counter() - start)
    except subprocess.TimeoutExpired:
        outcome = Outcome(None, "", "", time.perf_counter() - start)
    finally:
        if hasattr(held, "close"):
            held.close()
    outcome.problems = problems(case, outcome, directory, url) + lost_files(case, before, snapshot(directory))
    return outcome


@contextmanager
def misbehaving_server() -> Iterator[str]:
    """``http://127.0.0.1:PORT/v1`` of ``MisbehavingChat`` (tests/test_openai_backend.py), up while
    the ``with`` lasts, its faults for good: ``flaky`` and ``busy`` never stop failing."""
    if str(HERE) not in sys.path:                 # the module imports its neighbours by name, as pytest lets it
        sys.path.insert(0, str(HERE))
    from test_openai_backend import MisbehavingChat, serve, stop

    class FailingForGood(MisbehavingChat):
        failures, calls = 10**9, []

    server = serve(FailingForGood)
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    finally:
        stop(server)


# ---------------------------------------------------------------- the table

def shown_command(case: Case) -> str:
    """The case's command as a user types it, with DIR and URL for the places."""
    if case.argv[0] == "python":
        return f"python -c {shlex.quote(case.argv[2])}"
    return "cerlla " + shlex.join(filled(a, Path("DIR"), "URL") for a in case.argv[1:])


def shown_result(case: Case, outcome: Outcome, directory: Path, url: str, width: int = 160) -> str:
    """Exit status and message (places shortened, trimmed to ``width``), and anything wrong."""
    line = outcome.line.replace(str(directory), "DIR").replace(url, "URL")
    text = f"{outcome.status}: {line}" if len(line) <= width else f"{outcome.status}: {line[:width - 1]}…"
    return text + (" — **FAILS**: " + "; ".join(outcome.problems) if outcome.problems else "")


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def machine() -> str:
    """The CPU, its cores (and those this process may use), the system and Python."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    models = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (f"{models[0] if models else platform.machine()}, {os.cpu_count()}-core CPU ({usable} usable by this "
            f"run), {platform.system()} {platform.release()}, Python {platform.python_version()}")


def markdown(rows: list[tuple[Case, Outcome, str]], written_by: str, seconds: float) -> str:
    """The table: one row a case (``rows``: the case, its outcome, its result's text)."""
    failing = sum(bool(o.problems) for _, o, _ in rows)
    head = [
        "# Reliability: the fault catalogue", "",
        f"Written by `{written_by}` on {date.today().isoformat()}, on {machine()}, in {seconds:.0f} s: "
        f"{len(rows)} cases, {len(rows) - failing} as documented, {failing} failing.", "",
        "Each case of `tests/faults.py` sets up its files in an empty directory (DIR), runs the command there and "
        "checks: the exit status (2, or 0 where the documented outcome is success), no traceback, the message is "
        "stderr's last line and says what it must, and every file the setup made is still there, unchanged (a "
        "refused command wrote nothing). URL is a local server that misbehaves on purpose, by the model name "
        "asked for. A `python -c` case shows the exception its code raises (as `Type: message`).", "",
        "| case | command | result |", "|---|---|---|"]
    body = [f"| **{c.id}**: {cell(c.fault)} | `{cell(shown_command(c))}` | {cell(result)} |" for c, _, result in rows]
    return "\n".join(head + body) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run every case (or those named) and write the table; exit 1 if a case fails."""
    import tempfile

    parser = argparse.ArgumentParser(prog="python -m tests.faults", description=__doc__.splitlines()[0])
    parser.add_argument("--markdown", metavar="PATH", help="write the table here (default: print it)")
    parser.add_argument("ids", nargs="*", help="run only these cases")
    args = parser.parse_args(argv)
    cases = [c for c in CASES if not args.ids or c.id in args.ids]
    rows, start = [], time.perf_counter()
    with misbehaving_server() as url:
        for case in cases:
            with tempfile.TemporaryDirectory(prefix="cerlla-fault-") as tmp:
                directory = Path(tmp).resolve()
                outcome = run_case(case, directory, url)
                rows.append((case, outcome, shown_result(case, outcome, directory, url)))
            print(f"{case.id} ({outcome.seconds:.1f} s): {rows[-1][2]}", file=sys.stderr, flush=True)
    written_by = "python -m tests.faults" + (f" --markdown {args.markdown}" if args.markdown else "")
    table = markdown(rows, written_by, time.perf_counter() - start)
    if args.markdown:
        Path(args.markdown).write_text(table)
    else:
        print(table, end="")
    return int(any(o.problems for _, o, _ in rows))


if __name__ == "__main__":
    sys.exit(main())
