"""DQN pretraining of the min and max task WVFs with all-goal targets.

One transition ``(s, a, s')`` gives exact targets for all 18 goals of both
tasks (the extended reward of the paper's equation 1):

- ``s'`` is not terminal: ``r = -0.1`` for every goal, bootstrapped (double DQN);
- the agent picked up object ``x``: for goal ``x`` the max task gets
  ``-0.1 + r_MAX = 1.9`` and the min task ``-0.1 + r_MIN``; every other goal gets the
  penalty ``r̄_MIN``; no bootstrap.

``r_MAX`` is the environment's reward for a right object (2); ``r_MIN``, the min task's
reward for any pickup, is by default the environment's for a wrong one (0).  At
discount 0.9 that makes ending at a wrong object next to the agent worth more
than walking to a right one 12 or more steps away, so every composed task
prefers that pickup (the most common failure of the exact WVFs).
``--min-reward -1`` puts a pickup's ``-1.1`` below every return of reaching a goal
and below never ending (``-1``), which removes those failures from the exact
WVFs (composition is unchanged: it selects entry by entry between the min and
max values), but not measurably from learned ones at 50k steps (six seeds,
``docs/HISTORY.md``): their own errors are larger.

Episodes that end in a pickup also give, for the picked goal, the return the
agent actually got from each of their steps: in a deterministic room that
return is achievable, so it is a lower bound on Q* ("optimality tightening",
He et al. 2017) and the target is the larger of it and the one-step target.
It carries the sparse hit signal back along the whole path at once.

Targets are clipped to the range every true value lies in,
``[min(r̄_MIN, -0.1 / (1 - gamma)), 1.9]``: bootstrapping through a max
otherwise lets values drift far above anything reachable (seen here: Q near +9
after 300k steps).  Outputs start at the value of never finishing,
``-0.1 / (1 - gamma)``, so an unlearned goal never outbids a learned one in
``max_g``.  Time-limit truncation is not terminal (time is not in the state).

Experience comes from the batched twin; each env slot acts epsilon-greedily
on the composed basis WVF of an attribute drawn per episode.  The replay stores frames losslessly as
cell codes (:class:`~cerlla.env.render.FrameCodec`), which the network reads as
it reads the frames they render (:meth:`~cerlla.wvf.network.WVFNetwork.identity_logits`),
and oversamples pickups, whose hit targets are the sparse signal.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from cerlla.domain.attributes import ATTRIBUTES, NUM_OBJECTS, attribute_mask
from cerlla.env.layout import GOAL_REWARD, STEP_REWARD, WRONG_REWARD
from cerlla.env.symmetry import NUM_SYMMETRIES, transform_actions, transform_codes, transform_directions
from cerlla.env.vector import LEFT, RIGHT, PickUpVectorEnv
from cerlla.io import check_run_dir, read_safetensors
from cerlla.plots import Line, plot_log
from cerlla.steps import StepCounter
from cerlla.training import OffPolicyTrainer
from cerlla.wvf.checkpoint import WVF_FILE, random_symbol_map, save_wvf
from cerlla.wvf.compose import goal_vector, greedy_actions, select
from cerlla.wvf.config import PretrainConfig
from cerlla.wvf.evaluate import basis_success
from cerlla.wvf.network import AGENT_KIND, EMPTY_KIND, INNER, MAX_TASK, MIN_TASK, NUM_ACTIONS, WVFNetwork

BASIS_GOALS = torch.stack([goal_vector(attribute_mask(a)) for a in ATTRIBUTES])
"""``(9, 18) bool``: the goals of each basis task."""
STATE_FILE = "train_state.safetensors"
BEST_DIR = "best"
"""Where a pretraining run keeps the WVF of its best evaluation (:meth:`Pretrainer.evaluation_row`)."""
LOG_FILE = "log.csv"
LOG_FIELDS = ("env_steps", "updates", "wall_s", "loss", "epsilon", "basis_mean", "basis_min")


class Replay:
    """A ring buffer of transitions, frames stored as ``(7, 7) uint8`` cell codes.

    ``end_goal`` and ``steps_to_end`` are filled in when the transition's
    episode ends in a pickup: the object picked and the steps after this one.
    ``episode`` identifies the episode (the count ``added`` when it began), so
    that the state ``k`` steps later in the same episode can be looked up:
    transitions of env slot ``e`` sit ``num_envs`` counts apart.
    """

    arrays: dict[str, np.ndarray]

    def __init__(self, capacity: int, num_envs: int):
        self.capacity, self.num_envs, self.size, self.added = capacity, num_envs, 0, 0
        self.arrays = {"obs": np.zeros((capacity, 7, 7), np.uint8), "next_obs": np.zeros((capacity, 7, 7), np.uint8),
                       "action": np.zeros(capacity, np.int64), "picked": np.full(capacity, -1, np.int64),
                       "end_goal": np.full(capacity, -1, np.int64), "steps_to_end": np.zeros(capacity, np.int64),
                       "episode": np.zeros(capacity, np.int64), "direction": np.zeros(capacity, np.int64),
                       "next_direction": np.zeros(capacity, np.int64)}

    @property
    def cursor(self) -> int:
        return self.added % self.capacity

    def add(self, obs, next_obs, action, picked, episode, direction, next_direction) -> None:
        n = len(action)
        idx = (self.cursor + np.arange(n)) % self.capacity
        for name, value in (("obs", obs), ("next_obs", next_obs), ("action", action), ("picked", picked),
                            ("episode", episode), ("direction", direction), ("next_direction", next_direction)):
            self.arrays[name][idx] = value
        self.arrays["end_goal"][idx] = -1
        self.added += n
        self.size = min(self.size + n, self.capacity)

    def mark_episode(self, first_added: int, env: int, num_envs: int, picked: int) -> None:
        """Record how an episode ended in all its transitions: those of slot ``env``
        added at counts ``first_added + k * num_envs + env`` up to the last one."""
        counts = np.arange(first_added + env, self.added, num_envs)
        idx = counts % self.capacity
        self.arrays["end_goal"][idx] = picked
        self.arrays["steps_to_end"][idx] = np.arange(len(counts))[::-1]

    def sample(self, rng: np.random.Generator, batch: int, pickup_fraction: float,
               augment: bool = False, lookahead: int = 0) -> dict[str, np.ndarray]:
        """``batch`` transitions, ``pickup_fraction`` of them pickups; with ``augment`` each
        under a random room symmetry (:mod:`cerlla.env.symmetry`).  With ``lookahead`` k,
        also ``obs_ahead``, the state k steps after ``obs``, and ``ahead_valid``: whether
        that state is stored and the episode had not ended before it."""
        valid = self.arrays["picked"][: self.size] >= 0
        pickups = np.flatnonzero(valid)
        n_pick = min(int(batch * pickup_fraction), len(pickups))
        idx = np.concatenate([rng.choice(pickups, n_pick) if n_pick else np.zeros(0, np.int64),
                              rng.integers(0, self.size, batch - n_pick)])
        out = {k: v[idx] for k, v in self.arrays.items()}
        if lookahead:
            count = self.added - 1 - (self.cursor - 1 - idx) % self.capacity
            ahead = (idx + lookahead * self.num_envs) % self.capacity
            out["ahead_valid"] = ((count + lookahead * self.num_envs < self.added)
                                  & (self.arrays["episode"][ahead] == out["episode"]))
            out["obs_ahead"] = self.arrays["obs"][ahead]
        if augment:
            symmetry = rng.integers(0, NUM_SYMMETRIES, batch)
            for k in np.unique(symmetry):
                rows = symmetry == k
                for name in ("obs", "next_obs", "obs_ahead")[: 3 if lookahead else 2]:
                    out[name][rows] = transform_codes(out[name][rows], k)
                out["action"][rows] = transform_actions(out["action"][rows], k)
                for name in ("direction", "next_direction"):
                    out[name][rows] = transform_directions(out[name][rows], k)
        return out


def end_values(min_reward: float = WRONG_REWARD) -> torch.Tensor:
    """``(2,) float64``: the return of picking the intended goal now, in the min task (the step and
    ``min_reward``, r_MIN) and in the max task (the step and the environment's ``GOAL_REWARD``)."""
    return torch.tensor([STEP_REWARD + min_reward, STEP_REWARD + GOAL_REWARD], dtype=torch.float64)


def value_range(gamma: float, penalty: float, min_reward: float = WRONG_REWARD) -> tuple[float, torch.Tensor]:
    """Bounds every true WVF value lies in: from ending at a wrong goal or never ending, up to
    the better of picking the intended goal now and never ending (``(2, 1)`` upper bounds: min,
    max task)."""
    upper = end_values(min_reward).clamp(min=never_ending_value(gamma)).float()[:, None]
    return min(penalty, never_ending_value(gamma)), upper


def never_ending_value(gamma: float) -> float:
    """Discounted return of stepping forever: ``-0.1 / (1 - gamma)``."""
    return STEP_REWARD / (1 - gamma)


def achieved_returns(steps_to_end: torch.Tensor, gamma: float, min_reward: float = WRONG_REWARD) -> torch.Tensor:
    """``(B, 2)``: return of a path that picks its goal after ``steps_to_end`` more steps (min, max task)."""
    discount = gamma ** steps_to_end.double()
    path = STEP_REWARD * (1 - discount) / (1 - gamma)
    return (path[:, None] + discount[:, None] * end_values(min_reward)).float()


def identity_labels(obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, picked: np.ndarray,
                    direction: np.ndarray, next_direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Identity labels for the cells of ``s`` and ``s'`` that a transition changed, from observation alone.

    Objects do not move, so after a turn the one changed cell is the agent's
    (facing the observed ``direction``, before and after); after a pickup it
    held the picked object (which the agent observes) and is empty after.
    Other steps are left unlabelled (a move changes two cells, a toggle may
    open a box).  Args: ``(B, 7, 7)`` cell codes of ``s`` and ``s'`` (compared
    tile by tile: equal codes are equal pixels), ``(B,)`` actions, picked
    objects (-1 none) and observed directions of ``s`` and ``s'``.
    Returns two ``(B, 5, 5) int64`` label maps inside the walls: a class of
    the identity head, or -100 (no label; the cross-entropy ignores it).
    """
    changed = (obs != next_obs)[:, INNER, INNER]
    turned = ((action == LEFT) | (action == RIGHT))[:, None, None]
    pickup = (picked >= 0)[:, None, None]
    before = np.where(pickup, picked[:, None, None], np.where(turned, AGENT_KIND + direction[:, None, None], -100))
    after = np.where(pickup, EMPTY_KIND, np.where(turned, AGENT_KIND + next_direction[:, None, None], -100))
    labelled = changed & (pickup | turned)
    return np.where(labelled, before, -100).astype(np.int64), np.where(labelled, after, -100).astype(np.int64)


def td_targets(online: WVFNetwork, target: WVFNetwork, next_obs: torch.Tensor, picked: torch.Tensor,
               gamma: float, penalty: float, end_goal: torch.Tensor | None = None,
               steps_to_end: torch.Tensor | None = None, ahead_obs: torch.Tensor | None = None,
               ahead_valid: torch.Tensor | None = None, lookahead: int = 0,
               min_reward: float = WRONG_REWARD) -> torch.Tensor:
    """All-goal targets ``(B, 2, 18)`` of both tasks for a batch of transitions, whose next
    states ``next_obs`` (and ``ahead_obs``) are frames or cell codes (:class:`WVFNetwork`'s input).

    With ``end_goal`` (the object the episode ended by picking, -1 if unknown) and
    ``steps_to_end``, the achieved return lower-bounds the target of that goal.
    With ``ahead_obs``, the states ``lookahead`` steps on (where ``ahead_valid``),
    the k-step return ``-0.1 (1 - gamma^k) / (1 - gamma) + gamma^k max_a Q(s_k, g, a)``
    lower-bounds every goal's target: in a deterministic room those steps and
    then the best continuation are achievable (He et al.'s optimality tightening).
    """
    lower, upper = value_range(gamma, penalty, min_reward)
    with torch.no_grad():
        best = online(next_obs).argmax(dim=-1, keepdim=True)               # (B, 2, 18, 1)
        bootstrap = target(next_obs).gather(-1, best).squeeze(-1)           # (B, 2, 18)
        y = STEP_REWARD + gamma * bootstrap
        if ahead_obs is not None:
            assert ahead_valid is not None                                    # given with ahead_obs
            if ahead_valid.any():
                rows = torch.nonzero(ahead_valid).squeeze(-1)
                far = target(ahead_obs[rows]).amax(dim=-1)                 # (n, 2, 18)
                discount = gamma ** lookahead
                k_step = STEP_REWARD * (1 - discount) / (1 - gamma) + discount * far
                y[rows] = torch.maximum(y[rows], k_step)
        y = torch.minimum(y.clamp(min=lower), upper)
        ended = picked >= 0
        hit = F.one_hot(picked.clamp(min=0), NUM_OBJECTS).bool()             # (B, 18)
        y_end = torch.where(hit[:, None], end_values(min_reward).to(y.dtype)[None, :, None], penalty)   # (B, 2, 18)
        y = torch.where(ended[:, None, None], y_end, y)
        if end_goal is not None:
            assert steps_to_end is not None                                   # given with end_goal
            rows = torch.nonzero(end_goal >= 0).squeeze(-1)
            goals = end_goal[rows]
            bound = achieved_returns(steps_to_end[rows], gamma, min_reward)   # (n, 2)
            y[rows, :, goals] = torch.maximum(y[rows, :, goals], bound)
        return y


class Pretrainer(OffPolicyTrainer):
    """The training loop (:class:`~cerlla.training.OffPolicyTrainer`), its state, and its
    checkpoints (for exact resume)."""

    state_file, log_file, log_fields = STATE_FILE, LOG_FILE, LOG_FIELDS
    extra_files = (WVF_FILE, BEST_DIR)
    resume_keys = ("num_envs", "channels", "hidden", "buffer_size", "seed")
    loop_arrays = ("behaviour_task", "episode_start", "direction")
    """(The current observation is the environment's own, ``env.codes``: restored with it.)"""
    cfg: PretrainConfig
    online: WVFNetwork
    target: WVFNetwork
    replay: Replay
    env: PickUpVectorEnv

    def __init__(self, cfg: PretrainConfig):
        self.cfg = cfg
        self.out = Path(cfg.out)
        check_run_dir(self.out, self.run_files, cfg.resume, cfg.overwrite)  # before any work
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.online = WVFNetwork(cfg.channels, cfg.hidden)
        self.online.init_values(never_ending_value(cfg.gamma))
        self.target = WVFNetwork(cfg.channels, cfg.hidden)
        self.target.load_state_dict(self.online.state_dict())
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr, foreach=True)
        self.replay = Replay(cfg.buffer_size, cfg.num_envs)
        self.env = PickUpVectorEnv(cfg.num_envs, obs_mode="symbolic")   # cell codes: the network reads them as frames
        obs, _ = self.env.reset(seed=cfg.seed)
        self.direction = obs["direction"]
        self.behaviour_task = self.rng.integers(0, len(ATTRIBUTES), cfg.num_envs)
        self.episode_start = np.zeros(cfg.num_envs, dtype=np.int64)
        """Replay count ``added`` when each slot's episode began."""
        if cfg.buffer_size < cfg.num_envs * self.env.max_steps:
            raise ValueError("buffer_size must hold a whole episode of every env slot")
        self.counter = StepCounter()
        self.updates, self.wall_s = 0, 0.0
        self.symbol_map = random_symbol_map(cfg.seed)
        self.last_eval: dict[str, float] = {}

    # ------------------------------------------------------------ acting and learning

    def act(self) -> np.ndarray:
        with torch.no_grad():
            q = self.online(torch.from_numpy(self.env.codes))                        # (B, 2, 18, 7)
        goals = BASIS_GOALS[torch.from_numpy(self.behaviour_task)]                # (B, 18)
        greedy = greedy_actions(select(q[:, MIN_TASK], q[:, MAX_TASK], goals)).numpy()
        explore = self.rng.random(len(greedy)) < self.epsilon()
        return np.where(explore, self.rng.integers(0, NUM_ACTIONS, len(greedy)), greedy)

    def collect(self) -> None:
        """One vector step: act, store the transitions, redraw goals of ended episodes."""
        actions = self.act()
        codes = self.env.codes.copy()                                # (B, 7, 7): what was acted on
        obs, _, terminated, truncated, info = self.env.step(actions)
        ended = terminated | truncated
        next_codes, next_direction = obs["codes"], obs["direction"].copy()   # codes: a fresh copy
        if ended.any():
            next_codes[ended] = info["final_obs"]["codes"][ended]
            next_direction[ended] = info["final_obs"]["direction"][ended]
            self.behaviour_task[ended] = self.rng.integers(0, len(ATTRIBUTES), int(ended.sum()))
        self.replay.add(codes, next_codes, actions, info["picked"],
                        self.episode_start, self.direction, next_direction)
        for env in np.flatnonzero(ended):
            if terminated[env]:
                self.replay.mark_episode(int(self.episode_start[env]), int(env), len(actions), int(info["picked"][env]))
            self.episode_start[env] = self.replay.added
        self.direction = obs["direction"]
        self.counter.add("train", len(actions))

    def update(self) -> float:
        c = self.cfg
        batch = self.replay.sample(self.rng, c.batch_size, c.pickup_fraction, c.augment, c.lookahead)
        obs, next_obs = torch.from_numpy(batch["obs"]), torch.from_numpy(batch["next_obs"])    # (B, 7, 7) codes
        picked = torch.from_numpy(batch["picked"])
        ahead: dict[str, Any] = {}
        if c.lookahead:
            ahead = {"ahead_obs": torch.from_numpy(batch["obs_ahead"]),
                     "ahead_valid": torch.from_numpy(batch["ahead_valid"]), "lookahead": c.lookahead}
        y = td_targets(self.online, self.target, next_obs, picked, c.gamma, c.penalty,
                       torch.from_numpy(batch["end_goal"]), torch.from_numpy(batch["steps_to_end"]),
                       min_reward=c.min_reward, **ahead)
        action = torch.from_numpy(batch["action"])
        q, identity = self.online.forward_with_identity(obs)                # (B, 2, 18, 7), (B, 23, 5, 5)
        q_taken = q.gather(-1, action.view(-1, 1, 1, 1).expand(-1, 2, NUM_OBJECTS, 1)).squeeze(-1)
        weight = torch.ones_like(y)
        ended = picked >= 0
        weight[ended] += (c.hit_weight - 1) * F.one_hot(picked[ended], NUM_OBJECTS)[:, None, :]
        loss = (F.smooth_l1_loss(q_taken, y, reduction="none") * weight).sum() / weight.sum()
        before, after = identity_labels(batch["obs"], batch["next_obs"], batch["action"], batch["picked"],
                                        batch["direction"], batch["next_direction"])
        if (before >= 0).any():
            logits = torch.cat([identity, self.online.identity_logits(next_obs)])
            labels = torch.from_numpy(np.concatenate([before, after]))
            loss = loss + c.identity_weight * F.cross_entropy(logits, labels, ignore_index=-100)
        return self.apply_gradient(loss)

    def evaluate(self) -> dict[str, float]:
        self.online.eval()
        rates = basis_success(self.online.q_values, self.cfg.eval_episodes, seed=10_000 + self.counter["train"],
                              counter=self.counter, purpose="eval")
        self.online.train()
        self.last_eval = rates
        return rates

    # ------------------------------------------------------------ checkpoints

    def save(self) -> None:
        """Write the WVF, then the training state (each atomically): a kill between the two
        resumes from the older state and, resuming exactly, writes the same WVF again (in the
        other order, a kill after the last state would leave the WVF one checkpoint behind)."""
        save_wvf(self.out, self.online, self.symbol_map, self.counter["train"], self.cfg.seed,
                 extra={"config": asdict(self.cfg), "counter": self.counter.to_dict(),
                        "wall_s": round(self.wall_s, 1), "basis": self.last_eval})
        super().save()

    # ------------------------------------------------------------ the run

    def evaluation_row(self) -> dict:
        """Evaluate; an evaluation better than every earlier one (:func:`basis_score`) also
        writes the WVF to ``out/best/`` (``--wvf OUT/best`` loads it), so a run that falls back
        later keeps its best without a hand stopping it."""
        rates = self.evaluate()
        row = {"basis_mean": round(float(np.mean(list(rates.values()))), 4),
               "basis_min": round(float(min(rates.values())), 4)}
        best = self.out / BEST_DIR / WVF_FILE
        kept = read_safetensors(best, tensors=False)[1] if best.exists() else None
        if kept is None or basis_score(rates) > basis_score(json.loads(kept["extra"])["basis"]):
            save_wvf(best.parent, self.online, self.symbol_map, self.counter["train"], self.cfg.seed,
                     extra={"config": asdict(self.cfg), "counter": self.counter.to_dict(), "basis": rates})
        return row

    def evaluation_text(self, row: Mapping[str, Any]) -> str:
        return f"basis mean {float(row['basis_mean']):.1%} min {float(row['basis_min']):.1%}"

    def plot(self) -> None:
        plot_log(self.out / LOG_FILE, self.out / "curve.png", PRETRAIN_LINES, "pretraining environment steps",
                 reference=(0.98, "98% (paper, after 19M steps)"))

    def summary(self) -> dict:
        best = self.out / BEST_DIR / WVF_FILE
        kept = read_safetensors(best, tensors=False)[1] if best.exists() else None
        return {"env_steps": self.counter["train"], "eval_steps": self.counter["eval"],
                "updates": self.updates, "wall_s": round(self.wall_s, 1), "basis": self.last_eval,
                "best": {"env_steps": int(kept["pretrain_steps"]), "basis": json.loads(kept["extra"])["basis"],
                         "wvf": str(best.parent)} if kept else None}


PRETRAIN_LINES = (Line("basis_mean", "basis WVFs, mean"), Line("basis_min", "basis WVFs, worst"))
"""A pretraining run's curve: basis success, mean and worst of the nine."""


def basis_score(rates: dict[str, float]) -> tuple[float, float]:
    """How good an evaluation of the nine basis WVFs is: the worst basis first (the target is
    every basis at 98%), then the mean."""
    return min(rates.values()), float(np.mean(list(rates.values())))
