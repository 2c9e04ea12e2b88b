"""The loop that WVF pretraining and the baselines share: off-policy (DQN-style) training.

A subclass collects one batched-environment step at a time (``collect``),
takes one gradient update per ``steps_per_update`` environment steps once
``learning_starts`` steps are in (``update``), and evaluates every
``eval_every`` steps (``evaluation_row``: the metrics logged; ``evaluation_text``:
how the progress line shows them), and between evaluations shows a progress line every
``progress_every`` seconds (steps, steps/s, loss, exploration, the last
evaluation, ETA).  Every ``checkpoint_every`` steps the loop writes one atomic
safetensors file with everything needed to continue exactly: the online and
target networks, the Adam state, the replay, the environment, the random
generators, the counters and the ``loop_arrays`` (the in-flight state of
the subclass's loop).  Steps are counted under ``"train"``; evaluation apart.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping
from dataclasses import Field, asdict, fields
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from cerlla.io import (
    CheckpointError,
    append_csv_row,
    atomic_save,
    atomic_write_text,
    load_optimizer,
    optimizer_tensors,
    read_safetensors,
    start_run_dir,
)
from cerlla.steps import StepCounter


class Resumable(Protocol):
    """What the loop saves and restores of a trainer's environment (the batched twin's own methods)."""

    def state_dict(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]: ...

    def load_state_dict(self, arrays: dict[str, np.ndarray], extra: dict[str, Any]) -> None: ...


def mean_loss(losses: list[float]) -> float:
    """The mean of the losses of some updates; NaN before the first."""
    return float(np.mean(losses)) if losses else float("nan")


class TrainerConfig(Protocol):
    """The fields the loop reads of a trainer's ``cfg``: a :class:`LoopConfig` dataclass that adds
    ``steps``, ``num_envs`` and ``steps_per_update``."""

    __dataclass_fields__: ClassVar[dict[str, Field[Any]]]
    steps: int
    num_envs: int
    steps_per_update: int
    epsilon_start: float
    epsilon_end: float
    epsilon_decay_steps: int
    target_tau: float
    learning_starts: int
    eval_every: int
    checkpoint_every: int
    progress_every: float
    resume: bool
    overwrite: bool


class ReplayArrays(Protocol):
    """What the loop saves and restores of a trainer's replay."""

    arrays: dict[str, np.ndarray]
    size: int
    added: int


class OffPolicyTrainer:
    """Subclasses set ``cfg`` (with the fields the loop reads), ``out``, ``online``, ``target``,
    ``optimizer``, ``replay`` (``arrays``, ``size``, ``added``), ``env``, ``rng``, ``counter``,
    ``updates``, ``wall_s``, ``last_eval``, and the class attributes below."""

    state_file: str = "train_state.safetensors"
    log_file: str = "log.csv"
    log_fields: tuple[str, ...] = ()
    extra_files: tuple[str, ...] = ()
    """The run's other files and folders (``--overwrite`` removes them with the state and the log)."""
    resume_keys: tuple[str, ...] = ()
    """Config fields a resumed run must share with the saved one."""
    loop_arrays: tuple[str, ...] = ()
    """Attributes (numpy arrays) holding the loop's in-flight state, e.g. the current frames."""
    cfg: TrainerConfig
    out: Path
    online: torch.nn.Module
    target: torch.nn.Module
    optimizer: torch.optim.Optimizer
    replay: ReplayArrays
    env: Resumable
    rng: np.random.Generator
    counter: StepCounter
    updates: int
    wall_s: float
    last_eval: dict
    losses: list[float]
    """The losses of the updates since the last evaluation (their mean is logged there; saved
    in checkpoints, so a resumed run logs the same mean)."""

    @property
    def run_files(self) -> tuple[str, ...]:
        """Everything the run writes in ``out``."""
        return (self.state_file, self.log_file, *self.extra_files)

    def epsilon(self) -> float:
        """Linearly decayed exploration rate at the current step."""
        c = self.cfg
        frac = min(1.0, self.counter["train"] / max(1, c.epsilon_decay_steps))
        return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

    def collect(self) -> None:
        raise NotImplementedError

    def update(self) -> float:
        """One gradient step; the loss."""
        raise NotImplementedError

    def apply_gradient(self, loss: torch.Tensor) -> float:
        """One Adam step on ``loss`` (gradient norm clipped at 10), then the Polyak target update
        (buffers, e.g. batch-norm statistics, copied); counts the update; the loss's value."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.online.parameters(), 10.0)
        self.optimizer.step()
        with torch.no_grad():                    # each tensor as a loop of lerp_ / copy_ would, in one call
            torch._foreach_lerp_(list(self.target.parameters()), list(self.online.parameters()), self.cfg.target_tau)
            torch._foreach_copy_(list(self.target.buffers()), list(self.online.buffers()))
        self.updates += 1
        return loss.item()

    def evaluation_row(self) -> dict:
        """Evaluate now: the metrics for the log."""
        raise NotImplementedError

    def evaluation_text(self, row: Mapping[str, Any]) -> str:
        """A log row's metrics (numbers, or the log's strings), short, for the progress line."""
        raise NotImplementedError

    def save(self) -> None:
        """The training state, atomically (a crash leaves the previous checkpoint)."""
        tensors = {f"online.{k}": v for k, v in self.online.state_dict().items()}
        tensors.update({f"target.{k}": v for k, v in self.target.state_dict().items()})
        adam, param_groups = optimizer_tensors(self.optimizer)
        tensors.update(adam)
        tensors.update({f"replay.{k}": torch.from_numpy(v[: self.replay.size].copy())
                        for k, v in self.replay.arrays.items()})
        env_arrays, env_extra = self.env.state_dict()
        tensors.update({f"env.{k}": torch.from_numpy(v) for k, v in env_arrays.items()})
        tensors.update({f"loop.{name}": torch.from_numpy(getattr(self, name).copy()) for name in self.loop_arrays})
        tensors["torch_rng"] = torch.get_rng_state()
        meta = {"config": json.dumps(asdict(self.cfg)), "param_groups": param_groups,
                "replay_added": str(self.replay.added), "counter": json.dumps(self.counter.to_dict()),
                "updates": str(self.updates), "wall_s": repr(self.wall_s),
                "rng": json.dumps(self.rng.bit_generator.state), "env": json.dumps(env_extra),
                "last_eval": json.dumps(self.last_eval), "losses": json.dumps(self.losses)}
        atomic_save(tensors, self.out / self.state_file, meta)

    def as_recorded(self, saved: dict[str, Any]) -> dict[str, Any]:
        """A saved config's settings as this code records them (a subclass normalises paths)."""
        return saved

    def load(self) -> None:
        """Continue from the checkpoint in ``out``; a run with other ``resume_keys`` is refused."""
        tensors, meta = read_safetensors(self.out / self.state_file)
        saved = self.as_recorded(json.loads(meta["config"]))
        defaults = {f.name: f.default for f in fields(self.cfg)}    # a key newer than the run: its default then
        mismatched = sorted(k for k in self.resume_keys if saved.get(k, defaults[k]) != getattr(self.cfg, k))
        if mismatched:
            raise CheckpointError(f"cannot resume {self.out}: it was started with other settings: " + ", ".join(
                f"{k} (--{k.replace('_', '-')} {saved.get(k, defaults[k])}, now {getattr(self.cfg, k)})"
                for k in mismatched))

        def group(prefix):
            return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}

        self.online.load_state_dict(group("online."))
        self.target.load_state_dict(group("target."))
        load_optimizer(self.optimizer, tensors, meta["param_groups"])
        replay = group("replay.")
        self.replay.size = len(next(iter(replay.values())))
        for k, v in replay.items():
            self.replay.arrays[k][: self.replay.size] = v.numpy()
        self.replay.added = int(meta["replay_added"])
        self.env.load_state_dict({k: v.numpy() for k, v in group("env.").items()}, json.loads(meta["env"]))
        for name, value in group("loop.").items():
            setattr(self, name, value.numpy().copy())
        torch.set_rng_state(tensors["torch_rng"])
        self.rng.bit_generator.state = json.loads(meta["rng"])
        self.losses = json.loads(meta.get("losses", "[]"))     # a checkpoint older than this key: the mean restarts
        self.counter = StepCounter(json.loads(meta["counter"]))
        self.updates, self.wall_s = int(meta["updates"]), float(meta["wall_s"])
        self.last_eval = json.loads(meta["last_eval"])

    def progress_line(self, new_steps: int, seconds: float, losses: list[float], text: str) -> str:
        """One line of progress: steps, the rate of ``new_steps`` in ``seconds``, updates, the mean
        of ``losses`` (those since the last evaluation), exploration, ``text`` and the ETA."""
        c, steps = self.cfg, self.counter["train"]
        steps_per_s = new_steps / max(seconds, 1e-9)
        eta_min = (c.steps - steps) / max(steps_per_s, 1e-9) / 60
        return (f"steps {steps:,}/{c.steps:,}  {steps_per_s:,.0f} steps/s  updates {self.updates:,}  "
                f"loss {mean_loss(losses):.4f}  eps {self.epsilon():.2f}  {text}  ETA {eta_min:.1f} min")

    def plot(self) -> None:
        """Redraw the run's curve from its log."""

    def summary(self) -> dict:
        raise NotImplementedError

    def log(self, row: dict) -> None:
        append_csv_row(self.out / self.log_file, self.log_fields, row)

    def forget_log_after(self, steps: int) -> dict[str, str] | None:
        """Drop the log's rows beyond ``steps`` (the checkpoint's): a run killed between logging an
        evaluation and its next checkpoint evaluates there again on resume, and logs it once.
        The last row kept (``None`` for none)."""
        import csv
        import io

        path = self.out / self.log_file
        if not path.exists():
            return None
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
        kept = [r for r in rows if int(r["env_steps"]) <= steps]
        if len(kept) < len(rows):
            assert reader.fieldnames is not None                            # the rows were read under a header
            text = io.StringIO()
            writer = csv.DictWriter(text, fieldnames=reader.fieldnames)     # the log's own columns
            writer.writeheader()
            writer.writerows(kept)
            atomic_write_text(path, text.getvalue())
        return kept[-1] if kept else None

    def run(self, progress=print) -> dict:
        """Train to ``steps``, evaluating, logging and checkpointing as the config says; the
        summary.  The run directory is locked while it runs (:func:`~cerlla.io.claim_run_dir`)."""
        lock = start_run_dir(self.out, self.run_files, self.cfg.resume, self.cfg.overwrite)
        try:
            return self._run(progress)
        finally:
            lock.close()

    def _run(self, progress) -> dict:
        c = self.cfg
        self.losses = []
        last_text = "not evaluated yet"
        if c.resume and (self.out / self.state_file).exists():
            self.load()
            logged = self.forget_log_after(self.counter["train"])
            if logged is not None:
                last_text = f"{self.evaluation_text(logged)} at {int(logged['env_steps']):,} steps"
            progress(f"resumed {self.out} at {self.counter['train']:,} steps")
        else:
            if c.resume:                                   # killed before its first checkpoint: say so, start anew
                progress(f"--resume: {self.out} has no checkpoint yet (the first is written at "
                         f"{min(c.checkpoint_every, c.steps):,} steps): starting from step 0")
            for name in (self.log_file, *self.extra_files):   # what a killed life before it left
                path = self.out / name
                shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
            progress(f"started {self.out}: {c.steps:,} steps, {c.num_envs} rooms, an update every "
                     f"{c.steps_per_update} steps from step {c.learning_starts:,}")
        start, start_steps = time.perf_counter(), self.counter["train"]
        next_eval = (self.counter["train"] // c.eval_every + 1) * c.eval_every
        next_ckpt = (self.counter["train"] // c.checkpoint_every + 1) * c.checkpoint_every
        debt, shown_at = 0, start
        while self.counter["train"] < c.steps:
            self.collect()
            debt += c.num_envs
            if self.counter["train"] >= c.learning_starts:
                while debt >= c.steps_per_update:
                    self.losses.append(self.update())
                    debt -= c.steps_per_update
            else:
                debt = 0
            steps = self.counter["train"]
            if steps >= next_eval or steps >= c.steps:
                next_eval += c.eval_every
                metrics = self.evaluation_row()
                last_text = self.evaluation_text(metrics)
                elapsed = time.perf_counter() - start
                row = {"env_steps": steps, "updates": self.updates, "wall_s": round(self.wall_s + elapsed, 1),
                       "loss": round(mean_loss(self.losses), 5), "epsilon": round(self.epsilon(), 3), **metrics}
                self.log(row)
                progress(self.progress_line(steps - start_steps, elapsed, self.losses, last_text))
                self.losses, shown_at = [], time.perf_counter()
            elif time.perf_counter() - shown_at >= c.progress_every:
                shown_at = time.perf_counter()
                progress(self.progress_line(steps - start_steps, shown_at - start, self.losses,
                                            f"last evaluation: {last_text}"))
            if steps >= next_ckpt or steps >= c.steps:
                next_ckpt += c.checkpoint_every
                self.wall_s += time.perf_counter() - start
                start, start_steps = time.perf_counter(), steps
                self.save()
                self.plot()
        return self.summary()
