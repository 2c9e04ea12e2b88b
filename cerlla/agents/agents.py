"""The :class:`Agent` interface and the agents that implement it (see the package docstring)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from cerlla.domain.expression import Expr
from cerlla.domain.tasks import TASKS, Task
from cerlla.env.loop_guard import LoopGuard
from cerlla.env.vector import DONE
from cerlla.steps import StepCounter
from cerlla.wvf.checkpoint import WVF
from cerlla.wvf.compose import action_values
from cerlla.wvf.evaluate import play_episodes


class Agent(Protocol):
    """Acts in ``num_envs`` rooms.

    ``reset(num_envs)``: episodes start in that many rooms.  ``act(frames, instructions, envs)``:
    ``frames`` ``(n, 56, 56, 3) uint8`` of rooms ``envs`` (``(n,)`` indices; all of them by
    default), one instruction each; returns ``(n,) int64`` Minigrid actions.  ``end(envs)``: the
    episodes of those rooms ended (with autoreset, new ones begin there).
    """

    def reset(self, num_envs: int) -> None: ...

    def act(self, frames: np.ndarray, instructions: Sequence[str], envs: np.ndarray | None = None) -> np.ndarray: ...

    def end(self, envs: np.ndarray) -> None: ...


class GuardedAgent:
    """Acts greedily on its :meth:`values`, ``(n, 7)``, through a :class:`LoopGuard` that
    remembers each room's frames this episode (off with ``loop_guard=False``)."""

    def __init__(self, loop_guard: bool = True):
        self.loop_guard = loop_guard
        self.guard = LoopGuard(1, enabled=loop_guard)

    def values(self, frames: np.ndarray, instructions: Sequence[str]) -> torch.Tensor:
        raise NotImplementedError

    def reset(self, num_envs: int) -> None:
        self.guard = LoopGuard(num_envs, enabled=self.loop_guard)

    def act(self, frames: np.ndarray, instructions: Sequence[str], envs: np.ndarray | None = None) -> np.ndarray:
        envs = np.arange(len(frames)) if envs is None else np.asarray(envs)
        if not len(frames) == len(instructions) == len(envs):
            raise ValueError(f"got {len(frames)} frames, {len(instructions)} instructions and {len(envs)} rooms")
        if len(envs) and envs.max() >= len(self.guard.length):
            raise ValueError(f"room {envs.max()} of {len(self.guard.length)}: call reset(num_envs) first")
        return self.guard.act(envs, frames, self.values(frames, instructions))

    def end(self, envs: np.ndarray) -> None:
        self.guard.reset(envs)


class ComposedWVFAgent(GuardedAgent):
    """Acts on the WVF composed from each instruction's expression: ``tree_of(instruction)``, an
    expression tree over the WVF's symbols or attribute names, or None: then the agent answers
    Minigrid's ``done``, which changes nothing in this room, and the episode fails by timeout, as
    an expression that does not parse fails in evaluation."""

    def __init__(self, wvf: WVF, tree_of: Callable[[str], Expr | None], loop_guard: bool = True):
        super().__init__(loop_guard)
        self.wvf, self.tree_of = wvf, tree_of
        self.trees: dict[str, Expr | None] = {}
        """Each instruction's tree, asked for once."""

    def tree(self, instruction: str) -> Expr | None:
        if instruction not in self.trees:
            self.trees[instruction] = self.tree_of(instruction)
        return self.trees[instruction]

    @torch.no_grad()
    def values(self, frames: np.ndarray, instructions: Sequence[str]) -> torch.Tensor:
        q_min, q_max = self.wvf.q_values(frames)
        values = torch.zeros(len(frames), q_min.shape[-1])
        rows_of: dict[str, list[int]] = {}
        for i, text in enumerate(instructions):
            rows_of.setdefault(text, []).append(i)
        for instruction, rows in rows_of.items():
            tree = self.tree(instruction)
            if tree is not None:
                values[rows] = action_values(self.wvf.compose(tree, q_min[rows], q_max[rows]))
        return values

    def act(self, frames: np.ndarray, instructions: Sequence[str], envs: np.ndarray | None = None) -> np.ndarray:
        actions = super().act(frames, instructions, envs)
        actions[[i for i, text in enumerate(instructions) if self.tree(text) is None]] = DONE
        return actions


def cerlla_agent(run_dir: str | Path, loop_guard: bool = True) -> ComposedWVFAgent:
    """CERLLA as a learning run left it: its parser's T=0 parse of each instruction, composed
    through the run's WVFs.  Any instruction, learnt or not."""
    from cerlla.parser.run import load_run_parser
    from cerlla.parser.search import parse_or_none

    run_parser, wvf = load_run_parser(run_dir)
    return ComposedWVFAgent(wvf, lambda instruction: parse_or_none(run_parser.parser.greedy([instruction])[0]),
                            loop_guard)


def oracle_agent(wvf: WVF, tasks: Sequence[Task] = TASKS, loop_guard: bool = True) -> ComposedWVFAgent:
    """The oracle: each task's ground-truth expression (over attribute names), composed; an
    instruction that is none of ``tasks`` is a ValueError."""
    truth = {t.instruction: t.tree for t in tasks}

    def tree_of(instruction: str) -> Expr:
        if instruction not in truth:
            raise ValueError(f"the oracle knows no task {instruction!r}")
        return truth[instruction]

    return ComposedWVFAgent(wvf, tree_of, loop_guard)


class BaselineAgent(GuardedAgent):
    """A baseline (``cerlla.baseline.train.BaselineTrainer``) acting on its online Q-network; it
    knows the instructions of its family only (a ValueError names another)."""

    def __init__(self, trainer, loop_guard: bool = True):
        super().__init__(loop_guard)
        self.trainer = trainer
        self.index = {t.instruction: i for i, t in enumerate(trainer.family)}

    def values(self, frames: np.ndarray, instructions: Sequence[str]) -> torch.Tensor:
        unknown = [i for i in instructions if i not in self.index]
        if unknown:
            raise ValueError(f"the baseline was trained on another family: it knows no {unknown[0]!r}")
        return self.trainer.action_values(frames, np.array([self.index[i] for i in instructions]))


def baseline_agent(run_dir: str | Path, loop_guard: bool = True) -> BaselineAgent:
    """A baseline as its run (``cerlla train-baseline --out run_dir``) left it: the online
    Q-network of its last checkpoint, with the run's settings (this process's torch random
    state is left as it was); a FileNotFoundError if ``run_dir`` holds no checkpoint."""
    import json
    from dataclasses import fields

    from cerlla.baseline.train import STATE_FILE, BaselineConfig, BaselineTrainer, recorded_config
    from cerlla.io import read_safetensors

    run = Path(run_dir)
    if not (run / STATE_FILE).is_file():
        raise FileNotFoundError(f"{run} holds no baseline checkpoint ({STATE_FILE}); train one with "
                                f"`cerlla train-baseline --out {run}`")
    saved = recorded_config(json.loads(read_safetensors(run / STATE_FILE, tensors=False)[1]["config"]), run)  # load(): tensors
    known = {f.name for f in fields(BaselineConfig)}
    cfg = BaselineConfig(**{**{k: v for k, v in saved.items() if k in known}, "out": str(run), "resume": True,
                            "overwrite": False})
    with torch.random.fork_rng():
        trainer = BaselineTrainer(cfg)
        trainer.load()
    return BaselineAgent(trainer, loop_guard)


def run_agent(agent: Agent, tasks: Sequence[Task], episodes: int, seed: int,
              counter: StepCounter | None = None) -> np.ndarray:
    """``(len(tasks),) float`` success rate of ``agent`` on each task: ``episodes`` episodes of
    each in the batched twin, one per room, on the layouts every agent run with ``seed`` meets
    (:func:`~cerlla.wvf.evaluate.play_episodes`); its steps are added to ``counter`` (``eval``)."""
    agent.reset(len(tasks) * episodes)
    return play_episodes(lambda active, obs: agent.act(obs["image"][active], [obs["mission"][i] for i in active],
                                                       active),
                         tasks, episodes, seed, StepCounter() if counter is None else counter)
