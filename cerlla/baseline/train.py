"""Train a baseline agent: one instruction-conditioned DQN for all tasks of the set.

The paper's baselines learn Q(s, instruction, a) end to end from the task
reward (-0.1 a step, +2 for picking a right object; an episode ends at any
pickup or after 100 steps).  Here: the BabyAI network
(:mod:`cerlla.baseline.model`) with a GRU or a frozen mpnet instruction
encoder, double DQN with a Polyak target, Huber loss, uniform replay of
frames stored as cell codes, every episode's task drawn uniformly from the
training set.  Evaluation: greedy success on every task of each set, the
same episodes (``eval_episodes`` each) for every agent given the same seed.
Steps are counted as for CERLLA: training steps under ``"train"``,
evaluation apart.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F

from cerlla.baseline.config import BaselineConfig
from cerlla.baseline.encoders import make_encoder
from cerlla.baseline.model import VIEW_CODES, BabyAIQNetwork
from cerlla.domain.families import family_spec, family_tasks, split_tasks
from cerlla.domain.tasks import Task
from cerlla.env.render import FrameCodec
from cerlla.env.vector import PickUpVectorEnv
from cerlla.io import check_run_dir, moved_with_run, read_safetensors
from cerlla.plots import Line, plot_log
from cerlla.steps import StepCounter
from cerlla.training import OffPolicyTrainer
from cerlla.wvf.evaluate import run_pairs
from cerlla.wvf.network import NUM_ACTIONS

STATE_FILE = "train_state.safetensors"
LOG_FILE = "log.csv"
LOG_FIELDS = ("env_steps", "updates", "wall_s", "loss", "epsilon", "train_mean", "held_out_mean")


class TransitionReplay:
    """Uniform replay of ``(s, task, a, r, s', terminated)``; frames as ``(7, 7)`` cell codes."""

    arrays: dict[str, np.ndarray]

    def __init__(self, capacity: int):
        self.capacity, self.size, self.added = capacity, 0, 0
        self.arrays = {"obs": np.zeros((capacity, 7, 7), np.uint8), "next_obs": np.zeros((capacity, 7, 7), np.uint8),
                       "task": np.zeros(capacity, np.int64), "action": np.zeros(capacity, np.int64),
                       "reward": np.zeros(capacity, np.float32), "terminated": np.zeros(capacity, bool)}

    def add(self, **batch: np.ndarray) -> None:
        n = len(batch["action"])
        index = (self.added + np.arange(n)) % self.capacity
        for key, value in batch.items():
            self.arrays[key][index] = value
        self.added += n
        self.size = min(self.capacity, self.size + n)

    def sample(self, rng: np.random.Generator, batch: int) -> dict[str, np.ndarray]:
        index = rng.integers(0, self.size, batch)
        return {k: v[index] for k, v in self.arrays.items()}


def recorded_config(saved: dict[str, Any], run_dir: str | Path) -> dict[str, Any]:
    """A baseline run's saved config with its task file where it is now: one recorded relative
    (before 2026-12-25) read from here, as it was; one recorded absolute found where a move of
    the run took it (:func:`cerlla.io.moved_with_run`)."""
    saved = moved_with_run(saved, ("family",), run_dir)
    return {**saved, "family": family_spec(saved["family"])} if "family" in saved else saved


class BaselineTrainer(OffPolicyTrainer):
    """The baseline agent's training loop, state and checkpoints (exact resume)."""

    state_file, log_file, log_fields = STATE_FILE, LOG_FILE, LOG_FIELDS
    resume_keys = ("encoder", "family", "tasks", "task_ids", "view", "channels", "num_envs", "buffer_size", "seed")
    loop_arrays = ("task",)
    """(The current observation is the environment's own, ``env.codes``: restored with it.)"""
    cfg: BaselineConfig
    online: BabyAIQNetwork
    target: BabyAIQNetwork
    replay: TransitionReplay
    env: PickUpVectorEnv

    def __init__(self, cfg: BaselineConfig):
        self.cfg = replace(cfg, family=family_spec(cfg.family), out=str(Path(cfg.out).absolute()))   # recorded absolute
        self.out = Path(cfg.out)
        check_run_dir(self.out, self.run_files, cfg.resume, cfg.overwrite)  # before any work
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.family = family_tasks(cfg.family)
        self.train_tasks, self.held_out = split_tasks(cfg.family, cfg.tasks, cfg.seed, cfg.task_ids)
        instructions = [t.instruction for t in self.family]                 # the network indexes the family
        table = None
        if cfg.encoder == "mpnet" and cfg.resume and (self.out / STATE_FILE).exists():
            table = read_safetensors(self.out / STATE_FILE)[0]["online.encoder.table"]   # no model needed
        self.online = BabyAIQNetwork(make_encoder(cfg.encoder, instructions, table), cfg.channels)
        self.target = BabyAIQNetwork(make_encoder(cfg.encoder, instructions,
                                                  cast(torch.Tensor, self.online.encoder.table)   # mpnet's buffer
                                                  if cfg.encoder == "mpnet" else None), cfg.channels)
        self.target.load_state_dict(self.online.state_dict())
        self.target.eval()                                  # batch norm: the online net's running statistics
        self.optimizer = torch.optim.Adam([p for p in self.online.parameters() if p.requires_grad], lr=cfg.lr,
                                          foreach=True)
        self.view = VIEW_CODES[cfg.view]
        self.replay = TransitionReplay(cfg.buffer_size)
        self.codec = FrameCodec()
        self.env = PickUpVectorEnv(cfg.num_envs, tasks=self.train_tasks, obs_mode="symbolic")   # no pixels
        self.task_index = np.array([self.family.index(t) for t in self.train_tasks])
        """Env task index -> index into the family (the network's)."""
        obs, info = self.env.reset(seed=cfg.seed)
        self.task = self.task_index[info["task"]]
        self.counter = StepCounter()
        self.updates, self.wall_s = 0, 0.0
        self.last_eval: dict = {}

    # ------------------------------------------------------------ acting and learning

    def values(self, network: BabyAIQNetwork, codes: np.ndarray, instruction: torch.Tensor) -> torch.Tensor:
        """``network``'s ``(n, 7)`` action values of ``(n, 7, 7)`` cell codes in the run's view."""
        return network.from_codes(self.view(torch.from_numpy(codes)), instruction)

    def action_values(self, frames: np.ndarray, task: np.ndarray) -> torch.Tensor:
        """``(n, 56, 56, 3) uint8`` frames, ``(n,)`` task indices -> ``(n, 7)`` online Q values."""
        return self.code_action_values(self.codec.encode(frames), task)

    @torch.no_grad()
    def code_action_values(self, codes: np.ndarray, task: np.ndarray) -> torch.Tensor:
        """:meth:`action_values` of frames already as ``(n, 7, 7)`` cell codes."""
        self.online.eval()
        values = self.values(self.online, codes, self.online.encoder(torch.as_tensor(task)))
        self.online.train()
        return values

    def collect(self) -> None:
        codes = self.env.codes.copy()                            # (B, 7, 7): acted on, then replayed
        greedy = self.code_action_values(codes, self.task).argmax(-1).numpy()
        explore = self.rng.random(len(greedy)) < self.epsilon()
        actions = np.where(explore, self.rng.integers(0, NUM_ACTIONS, len(greedy)), greedy)
        obs, reward, terminated, truncated, info = self.env.step(actions)
        next_codes = obs["codes"]                                # a fresh copy (copy=True)
        ended = terminated | truncated
        if ended.any():
            next_codes[ended] = info["final_obs"]["codes"][ended]
        self.replay.add(obs=codes, next_obs=next_codes,
                        task=self.task, action=actions, reward=reward.astype(np.float32), terminated=terminated)
        self.task = self.task_index[self.env.task]
        self.counter.add("train", len(actions))

    def update(self) -> float:
        """One double-DQN step on a replayed batch, through the networks' cell-code path
        (:meth:`BabyAIQNetwork.from_codes`; a transition's two frames share its instruction)."""
        c = self.cfg
        b = self.replay.sample(self.rng, c.batch_size)
        task = torch.from_numpy(b["task"])
        instruction = self.online.encoder(task)
        with torch.no_grad():
            best = self.values(self.online, b["next_obs"], instruction.detach()).argmax(-1, keepdim=True)
            next_value = self.values(self.target, b["next_obs"], self.target.encoder(task)).gather(-1, best).squeeze(-1)
            y = torch.from_numpy(b["reward"]) + c.gamma * next_value * torch.from_numpy(~b["terminated"])
        action = torch.from_numpy(b["action"])[:, None]
        q = self.values(self.online, b["obs"], instruction).gather(-1, action).squeeze(-1)
        return self.apply_gradient(F.smooth_l1_loss(q, y))

    def success(self, tasks: list[Task], seed: int) -> np.ndarray:
        """``(len(tasks),)`` greedy success of the agent on each task, ``eval_episodes`` each
        (through the same loop guard as the WVF agents)."""
        index = np.array([self.family.index(t) for t in tasks])
        return run_pairs(lambda frames, pair: self.action_values(frames, index[pair]), tasks, self.cfg.eval_episodes,
                         seed, self.counter, "eval", self.cfg.loop_guard)

    def evaluate(self) -> dict:
        result = {}
        for name, tasks in (("train", self.train_tasks), ("held_out", self.held_out)):
            if tasks:
                rates = self.success(tasks, seed=50_000 + self.counter["train"])
                result[name] = {"mean": float(rates.mean()),
                                "success": dict(zip([t.instruction for t in tasks], rates.tolist()))}
        self.last_eval = result
        return result

    def evaluation_row(self) -> dict:
        result = self.evaluate()
        return {"train_mean": round(result["train"]["mean"], 4),
                "held_out_mean": round(result["held_out"]["mean"], 4) if "held_out" in result else ""}

    def evaluation_text(self, row: Mapping[str, Any]) -> str:
        text = f"success {float(row['train_mean']):.1%}"
        if row.get("held_out_mean", "") != "":
            text += f" (held-out {float(row['held_out_mean']):.1%})"
        return text

    def as_recorded(self, saved: dict[str, Any]) -> dict[str, Any]:
        return recorded_config(saved, self.out)

    # ------------------------------------------------------------ the run

    def plot(self) -> None:
        lines = [Line("train_mean", f"{self.cfg.encoder} baseline, training tasks", {"marker": "o"}),
                 Line("held_out_mean", f"{self.cfg.encoder} baseline, held-out", {"marker": "s"})]
        plot_log(self.out / LOG_FILE, self.out / "curve.png", lines, "environment steps")

    def summary(self) -> dict:
        out = {"env_steps": self.counter["train"], "updates": self.updates, "wall_s": round(self.wall_s, 1),
               "train_mean": round(self.last_eval["train"]["mean"], 4)}
        if "held_out" in self.last_eval:
            out["held_out_mean"] = round(self.last_eval["held_out"]["mean"], 4)
        return out
