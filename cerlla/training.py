"""The loop that WVF pretraining and the baselines share: off-policy (DQN-style) training.

A subclass collects one batched-environment step at a time (``collect``),
takes one gradient update per ``steps_per_update`` environment steps once
``learning_starts`` steps are in (``update``), evaluates every
``eval_every`` steps (``evaluation_row``: the metrics logged and the line
shown), and writes an atomic checkpoint every ``checkpoint_every`` steps
(``save``), from which ``load`` resumes exactly.  Steps are counted under
``"train"``; evaluation steps apart.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from cerlla.steps import StepCounter
from cerlla.wvf.checkpoint import append_csv_row


class OffPolicyTrainer:
    """Subclasses set ``cfg`` (with the fields the loop reads), ``out``, ``counter``,
    ``updates``, ``wall_s``, and the class attributes below."""

    state_file: str = "train_state.safetensors"
    log_file: str = "log.csv"
    log_fields: tuple[str, ...] = ()
    cfg: object
    out: Path
    counter: StepCounter
    updates: int
    wall_s: float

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

    def evaluation_row(self) -> tuple[dict, str]:
        """Evaluate now: ``(metrics for the log, a short text for the progress line)``."""
        raise NotImplementedError

    def save(self) -> None:
        raise NotImplementedError

    def load(self) -> None:
        raise NotImplementedError

    def plot(self) -> None:
        """Redraw the run's curve from its log."""

    def summary(self) -> dict:
        raise NotImplementedError

    def log(self, row: dict) -> None:
        append_csv_row(self.out / self.log_file, self.log_fields, row)

    def run(self, progress=print) -> dict:
        c = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        if c.resume and (self.out / self.state_file).exists():
            self.load()
            progress(f"resumed {self.out} at {self.counter['train']:,} steps")
        elif (self.out / self.log_file).exists():
            (self.out / self.log_file).unlink()
        start, start_steps, losses = time.perf_counter(), self.counter["train"], []
        next_eval = (self.counter["train"] // c.eval_every + 1) * c.eval_every
        next_ckpt = (self.counter["train"] // c.checkpoint_every + 1) * c.checkpoint_every
        debt = 0
        while self.counter["train"] < c.steps:
            self.collect()
            debt += c.num_envs
            if self.counter["train"] >= c.learning_starts:
                while debt >= c.steps_per_update:
                    losses.append(self.update())
                    debt -= c.steps_per_update
            else:
                debt = 0
            steps = self.counter["train"]
            if steps >= next_eval or steps >= c.steps:
                next_eval += c.eval_every
                metrics, text = self.evaluation_row()
                elapsed = time.perf_counter() - start
                sps = (steps - start_steps) / max(elapsed, 1e-9)
                eta = (c.steps - steps) / max(sps, 1e-9)
                loss = float(np.mean(losses)) if losses else float("nan")
                losses = []
                row = {"env_steps": steps, "updates": self.updates, "wall_s": round(self.wall_s + elapsed, 1),
                       "loss": round(loss, 5), "epsilon": round(self.epsilon(), 3), **metrics}
                self.log(row)
                progress(f"steps {steps:,}/{c.steps:,}  {sps:,.0f} steps/s  updates {self.updates:,}  "
                         f"loss {loss:.4f}  eps {row['epsilon']:.2f}  {text}  ETA {eta / 60:.1f} min")
            if steps >= next_ckpt or steps >= c.steps:
                next_ckpt += c.checkpoint_every
                self.wall_s += time.perf_counter() - start
                start, start_steps = time.perf_counter(), steps
                self.save()
                self.plot()
        return self.summary()
