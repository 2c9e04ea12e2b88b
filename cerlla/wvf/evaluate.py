"""Batched rollouts of composed WVF policies in the fast environment."""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch

from cerlla.domain.attributes import NUM_OBJECTS
from cerlla.domain.expression import Expr
from cerlla.domain.tasks import TASKS, Task
from cerlla.env.layout import Layouts, goal_cumulative, sample_layouts
from cerlla.env.loop_guard import LoopGuard
from cerlla.env.pickup import goal_table
from cerlla.env.vector import PickUpVectorEnv
from cerlla.steps import StepCounter
from cerlla.wvf.compose import Basis, action_values, compose, select

QFunction = Callable[[np.ndarray], tuple[torch.Tensor, torch.Tensor]]
"""``(B, 56, 56, 3) uint8`` frames -> ``(Q_min, Q_max)``, each ``(B, 18, 7)``."""


ActionValues = Callable[[np.ndarray, np.ndarray], torch.Tensor | np.ndarray]
"""``(frames (n, 56, 56, 3) uint8, pair (n,) int)`` -> ``(n, 7)``: the action values
of each env, given the index of the (task, agent) pair it plays; the agent acts
greedily on them."""


def episode_layouts(tasks: Sequence[Task], env_tasks: Sequence[Task], episodes: int, seed: int) -> Layouts:
    """``episodes`` layouts for each of ``tasks`` in turn, their ``task`` indexing ``env_tasks``.
    A task's episodes depend on ``seed``, its instruction and ``episodes`` alone, not on the other
    tasks of the batch, so a rate measured once holds for any batch it is part of."""
    table = goal_cumulative(goal_table(env_tasks))
    return Layouts.join([sample_layouts(np.random.default_rng([seed, zlib.crc32(t.instruction.encode())]),
                                        np.full(episodes, env_tasks.index(t)), table) for t in tasks])


def play_episodes(act: Callable[[np.ndarray, dict], np.ndarray], tasks: Sequence[Task], episodes: int,
                  seed: int, counter: StepCounter, purpose: str = "eval") -> np.ndarray:
    """Success rate of each task: ``episodes`` episodes of ``tasks[i]`` in env slots
    ``i * episodes ...``, all at once in the batched twin, each slot playing exactly one episode
    (:func:`episode_layouts`: the same for every agent run with the same seed).
    ``act(active, obs)`` gives the ``(n,)`` actions of the slots ``active`` (``(n,)``, those
    whose episode runs) from the twin's observation ``obs``; every step taken is added to
    ``counter`` under ``purpose``.

    Returns ``(len(tasks),) float``: success rates in [0, 1].
    """
    if not tasks:
        return np.zeros(0)
    env_tasks = list(dict.fromkeys(tasks))
    vec = PickUpVectorEnv(len(tasks) * episodes, tasks=env_tasks)
    obs, _ = vec.reset(seed=seed, options={"layouts": episode_layouts(tasks, env_tasks, episodes, seed)})
    actions = np.zeros(vec.num_envs, dtype=np.int64)

    def act_running(obs: dict, running: np.ndarray) -> np.ndarray:
        active = np.flatnonzero(running)
        actions[active] = act(active, obs)
        return actions

    won, _ = play_out(vec, obs, act_running, counter, purpose)
    return won.reshape(len(tasks), episodes).mean(axis=1)


def play_out(vec: PickUpVectorEnv, obs: dict, act: Callable[[dict, np.ndarray], np.ndarray], counter: StepCounter,
             purpose: str, running: np.ndarray | None = None,
             stop: Callable[[np.ndarray, np.ndarray], bool] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Step ``vec`` from ``obs`` until every slot in ``running`` (``(num_envs,) bool``, default
    all) has ended its episode: the one episode loop that evaluation, validation and goal
    verification share.  ``act(obs, running)`` gives the ``(num_envs,)`` actions (those of slots
    not running are played but never counted); each step's running slots are added to
    ``counter`` under ``purpose``.  ``stop(success, ended)`` (``ended``: the slots whose episode
    that step ended), called after each step, ends the loop early when true.

    Returns ``(success (num_envs,) bool, picked (num_envs,) int64)``: each ended slot's reward
    and the goal it picked up (-1: none before the step limit); False and -1 where no episode ended.
    """
    running = np.ones(vec.num_envs, dtype=bool) if running is None else running.copy()
    success, picked = np.zeros(vec.num_envs, dtype=bool), np.full(vec.num_envs, -1, dtype=np.int64)
    while running.any():
        obs, _, terminated, truncated, info = vec.step(act(obs, running))
        counter.add(purpose, int(running.sum()))
        ended = running & (terminated | truncated)
        success[ended], picked[ended] = info["success"][ended], info["picked"][ended]
        running &= ~ended
        if stop is not None and stop(success, ended):
            break
    return success, picked


def run_pairs(policy: ActionValues, tasks: Sequence[Task], episodes: int, seed: int, counter: StepCounter,
              purpose: str = "eval", loop_guard: bool = True) -> np.ndarray:
    """:func:`play_episodes`, acting greedily on ``policy``'s values (through a
    :class:`~cerlla.env.loop_guard.LoopGuard` unless ``loop_guard`` is false); pair ``i`` is
    ``tasks[i]``.  Returns ``(len(tasks),) float``: success rates in [0, 1]."""
    pair = np.repeat(np.arange(len(tasks)), episodes)
    guard = LoopGuard(len(pair), enabled=loop_guard)

    def act(active: np.ndarray, obs: dict) -> np.ndarray:
        frames = obs["image"][active]
        return guard.act(active, frames, policy(frames, pair[active]))

    return play_episodes(act, tasks, episodes, seed, counter, purpose)


def rollout_success(q_values: QFunction, tasks: Sequence[Task], trees: Sequence[Expr | None],
                    episodes: int, seed: int, counter: StepCounter, purpose: str = "eval",
                    symbols: Basis | None = None, loop_guard: bool = True) -> np.ndarray:
    """Success rate of each (task, expression) pair (see :func:`run_pairs`).

    Pair ``i`` acts greedily on the composed WVF of ``trees[i]``; ``None`` (an
    expression that did not parse) fails every episode without a step.

    Returns ``(len(tasks),) float``: success rates in [0, 1].
    """
    live = [i for i, tree in enumerate(trees) if tree is not None]
    group_trees = list(dict.fromkeys(trees[i] for i in live))  # compose each distinct tree once a step
    group_of_pair = np.array([group_trees.index(trees[i]) for i in live], dtype=np.int64)

    def policy(frames: np.ndarray, pair: np.ndarray) -> torch.Tensor:
        q_min, q_max = q_values(frames)
        values = torch.zeros(len(frames), q_min.shape[-1])
        for g in np.unique(group_of_pair[pair]):
            rows = np.flatnonzero(group_of_pair[pair] == g)
            values[rows] = action_values(compose(group_trees[g], q_min[rows], q_max[rows], symbols))
        return values

    success = np.zeros(len(tasks))
    success[live] = run_pairs(policy, [tasks[i] for i in live], episodes, seed, counter, purpose, loop_guard)
    return success


def basis_success(q_values: QFunction, episodes: int, seed: int, counter: StepCounter,
                  purpose: str = "eval", loop_guard: bool = True) -> dict[str, float]:
    """Success of each basis WVF alone on its own task ("pick up a red object", ...)."""
    from cerlla.domain.attributes import ATTRIBUTES
    from cerlla.domain.expression import Var

    tasks = [next(t for t in TASKS if t.expression == a) for a in ATTRIBUTES]
    rates = rollout_success(q_values, tasks, [Var(a) for a in ATTRIBUTES], episodes, seed, counter, purpose,
                            loop_guard=loop_guard)
    return dict(zip(ATTRIBUTES, rates.tolist()))


def oracle_success(q_values: QFunction, episodes: int, seed: int, counter: StepCounter,
                   tasks: Sequence[Task] = TASKS, purpose: str = "eval", loop_guard: bool = True) -> dict[str, float]:
    """The oracle agent: each task's ground-truth expression, composed."""
    rates = rollout_success(q_values, tasks, [t.tree for t in tasks], episodes, seed, counter, purpose,
                            loop_guard=loop_guard)
    return {t.instruction: r for t, r in zip(tasks, rates.tolist())}


class Validation(NamedTuple):
    """What :func:`validate` found: the verdict, the wins and episodes played, and
    ``outcomes`` ``(episodes,) int8``: 1 won, 0 lost, -1 not played."""

    passed: bool
    wins: int
    played: int
    outcomes: np.ndarray


def validate(q_values: QFunction, task: Task, tree: Expr, episodes: int, threshold: float, seed: int,
             counter: StepCounter, symbols: Basis | None = None, stop_early: bool = True,
             wave: int = 20, purpose: str = "validate", loop_guard: bool = True,
             stop_on_pass: bool = True, order: np.ndarray | None = None) -> Validation:
    """Does the composed WVF of ``tree`` succeed in at least ``threshold`` of ``episodes`` episodes of ``task``?

    Episode ``i`` always starts from the ``i``-th layout drawn from ``seed``
    and the policy is greedy, so every episode's outcome is fixed in advance.
    With ``stop_early`` the episodes run in waves no larger than the losses
    still allowed plus one (at most ``wave``), and stop as soon as the verdict
    is decided either way (enough wins, or too many losses): the verdict is the
    one all ``episodes`` would give, and a candidate that loses everything
    costs just the episodes that reject it.  Without it, all episodes run at
    once, as the paper did.  With ``stop_on_pass`` off, only a decided failure
    stops early, so a pass has played every episode and ``wins`` is exact
    (to compare candidates on the same episodes).  ``order``: the episode
    indices in the order they are played (default ``0..episodes-1``), e.g. the
    ones another candidate lost first.  ``loop_guard`` as in :func:`run_pairs`.
    """
    need = int(np.ceil(threshold * episodes - 1e-9))
    outcomes = np.full(episodes, -1, dtype=np.int8)
    if stop_early and need > episodes:
        return Validation(False, 0, 0, outcomes)           # decided before any episode: no step spent
    order = np.arange(episodes) if order is None else np.asarray(order)
    layouts = sample_layouts(np.random.default_rng(seed), np.zeros(episodes, dtype=np.int64),
                             goal_cumulative(goal_table([task])))
    vec = PickUpVectorEnv(wave if stop_early else episodes, tasks=[task])
    guard, envs = LoopGuard(vec.num_envs, enabled=loop_guard), np.arange(vec.num_envs)
    wins = losses = played = 0

    def act(obs: dict, running: np.ndarray) -> np.ndarray:
        q_min, q_max = q_values(obs["image"])
        return guard.act(envs, obs["image"], action_values(compose(tree, q_min, q_max, symbols)))

    def decided() -> bool:
        return stop_early and (losses > episodes - need or (stop_on_pass and wins >= need))

    def count(success: np.ndarray, ended: np.ndarray) -> bool:
        nonlocal wins, losses
        outcomes[index[ended]] = success[ended]
        wins += int(success[ended].sum())
        losses += int((~success[ended]).sum())
        return decided()

    while played < episodes:
        size = min(wave, episodes - need - losses + 1, episodes - played) if stop_early else episodes
        index = order[np.arange(played, played + vec.num_envs).clip(max=episodes - 1)]   # pad a short wave
        obs, _ = vec.reset(options={"layouts": layouts[index]})
        guard.reset()
        played += size
        play_out(vec, obs, act, counter, purpose, running=np.arange(vec.num_envs) < size, stop=count)
        if decided():
            break
    return Validation(wins >= need, wins, wins + losses, outcomes)


REACHABLE_VALUE = -0.7
"""A goal is reachable from a frame when its max-task value ``max_a Q_max(s, g, a)`` is above
this.  On the shipped WVFs (256 seeded rooms) every object in the room scores at least -0.41 and
every object absent at most -0.93: the room's contents read off the values, no name attached."""


def reachable_goals(q_max: torch.Tensor) -> np.ndarray:
    """``(B, 18, 7)`` max-task values -> ``(B,) int64``: the 18-bit mask of the goals each frame can reach."""
    reachable = (q_max.amax(dim=-1) > REACHABLE_VALUE).numpy()
    return (reachable * (1 << np.arange(reachable.shape[1]))).sum(axis=1)


class GoalEpisodes(NamedTuple):
    """What :func:`goal_episodes` saw, each ``(episodes,)``: ``sent`` the goals (an 18-bit mask)
    each episode was sent to (0: it played the expression), ``picked`` the goal picked up (-1:
    none before the step limit), ``success`` whether the task rewarded it."""

    sent: np.ndarray
    picked: np.ndarray
    success: np.ndarray


def goal_episodes(q_values: QFunction, task: Task, tree: Expr, send: Callable[[list[int]], list[int]],
                  episodes: int, seed: int, counter: StepCounter, symbols: Basis | None = None,
                  purpose: str = "validate", loop_guard: bool = True) -> GoalEpisodes:
    """``episodes`` episodes of ``task`` at once, from layouts drawn from ``seed``: each is sent to
    the goals ``send`` chooses for it and picks the nearest of them (the composed WVF of a task with
    those goals), or, where ``send`` gives 0, acts greedily on the composed WVF of ``tree``.

    ``send``: the 18-bit masks of the goals reachable in each first frame (:func:`reachable_goals`,
    ``episodes`` of them) -> the masks of the goals to go to (0: play ``tree``).
    Every step is added to ``counter`` under ``purpose``."""
    layouts = sample_layouts(np.random.default_rng(seed), np.zeros(episodes, dtype=np.int64),
                             goal_cumulative(goal_table([task])))
    vec = PickUpVectorEnv(episodes, tasks=[task])
    obs, _ = vec.reset(options={"layouts": layouts})
    sent = np.asarray(send(reachable_goals(q_values(obs["image"])[1]).tolist()), dtype=np.int64)
    goals = torch.from_numpy((sent[:, None] >> np.arange(NUM_OBJECTS)) & 1 == 1)
    probe = torch.from_numpy(sent != 0)[:, None]
    guard, envs = LoopGuard(episodes, enabled=loop_guard), np.arange(episodes)

    def act(obs: dict, running: np.ndarray) -> np.ndarray:
        q_min, q_max = q_values(obs["image"])
        values = torch.where(probe, action_values(select(q_min, q_max, goals)),
                             action_values(compose(tree, q_min, q_max, symbols)))
        return guard.act(envs, obs["image"], values)

    success, picked = play_out(vec, obs, act, counter, purpose)
    return GoalEpisodes(sent, picked, success)
