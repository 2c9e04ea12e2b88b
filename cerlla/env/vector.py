"""The batched twin of :class:`~cerlla.env.pickup.PickUpObjectEnv`: ``B`` rooms stepped as arrays.

Same dynamics, layouts, rewards and pixels as the Minigrid environment (tested
frame by frame), at array speed.  Grids are ``(B, 7, 7)`` cell codes indexed
``[b, y, x]``; each step re-renders only the two cells that can change (the
agent's cell and the one in front of it).

Autoreset is Gymnasium's ``SAME_STEP`` mode: when an episode ends, the
observation returned is the first of the next episode and the last one is in
``info["final_obs"]`` (rows where ``info["_final_obs"]`` is true).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property
from typing import Any

import numpy as np
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cerlla.domain.attributes import TYPES
from cerlla.domain.tasks import TASKS, Task
from cerlla.env.layout import GOAL_REWARD, GRID_SIZE, MAX_STEPS, STEP_REWARD, Layouts, sample_layouts
from cerlla.env.pickup import PickUpObjectEnv, goal_table, task_of
from cerlla.env.render import AGENT_CODE, EMPTY, OBJECT_CODE, TILE_SIZE, WALL, render_codes, tile_table

DIR_TO_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
"""``(4, 2)``: the ``(dx, dy)`` of each Minigrid direction."""
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)
_BOX_CODES = np.array([OBJECT_CODE + i for i in range(18) if i % len(TYPES) == TYPES.index("box")])


class PickUpVectorEnv(VectorEnv):
    """``num_envs`` PickUpObject rooms as one ``gymnasium.vector.VectorEnv``.

    Observations are ``{"image": (B, 56, 56, 3) uint8, "direction": (B,) int64,
    "mission": tuple of B str}``.  ``info`` always holds, for every env:
    ``"task"`` ``(B,)`` the task index (of the episode that was stepped),
    ``"picked"`` ``(B,)`` the picked object index or -1, ``"success"`` ``(B,)`` bool.

    Reset options: ``{"task": (B,) int}`` pins each env slot to a task index
    (autoresets keep it); ``{"mission": str or B str, "goals": goals or B goals}``
    (goals as ``[[colour, type], ...]`` or an 18-bit mask) pins each slot to any
    instruction and goal set, added to ``tasks`` if new; ``{"layouts": Layouts}``
    starts every slot from an exact layout (a batch of ``B``).  Without these,
    every episode draws its task uniformly from ``tasks``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"]}

    def __init__(self, num_envs: int, tasks: Sequence[Task] = TASKS, max_steps: int = MAX_STEPS,
                 render_mode: str | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.num_envs = num_envs
        self.tasks = tuple(tasks)
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.goal_table = goal_table(self.tasks)
        self.instructions = np.array([t.instruction for t in self.tasks], dtype=object)
        self._tiles = tile_table(TILE_SIZE)
        b = num_envs
        self.grid = np.full((b, GRID_SIZE, GRID_SIZE), EMPTY, dtype=np.int64)
        self.agent_pos = np.zeros((b, 2), dtype=np.int64)
        self.agent_dir = np.zeros(b, dtype=np.int64)
        self.task = np.zeros(b, dtype=np.int64)
        self.step_count = np.zeros(b, dtype=np.int64)
        self.pinned_task: np.ndarray | None = None
        self.layouts = Layouts(task=self.task, objects=np.zeros((b, 5), dtype=np.int64),
                               object_pos=np.zeros((b, 5, 2), dtype=np.int64),
                               agent_pos=np.zeros((b, 2), dtype=np.int64),
                               agent_dir=np.zeros(b, dtype=np.int64))
        """The layout each env slot's current episode started from."""
        self.image = np.zeros((b, GRID_SIZE * TILE_SIZE, GRID_SIZE * TILE_SIZE, 3), dtype=np.uint8)
        self._arange = np.arange(b)
        self._started = False

    # ------------------------------------------------------------ spaces, built on first use
    # (batching the Text mission space deep-copies it once per env: 90 ms at 50 envs, more
    # than the 50 validation episodes it would describe take to play)

    @cached_property
    def _reference(self) -> PickUpObjectEnv:
        """One Minigrid env of the same tasks, whose spaces these are."""
        return PickUpObjectEnv(tasks=self.tasks, max_steps=self.max_steps)

    @cached_property
    def single_observation_space(self):
        return self._reference.observation_space

    @cached_property
    def single_action_space(self):
        return self._reference.action_space

    @cached_property
    def observation_space(self):
        return batch_space(self.single_observation_space, self.num_envs)

    @cached_property
    def action_space(self):
        return batch_space(self.single_action_space, self.num_envs)

    # ------------------------------------------------------------ episodes

    def _draw_tasks(self, envs: np.ndarray) -> np.ndarray:
        if self.pinned_task is not None:
            return self.pinned_task[envs]
        return self.np_random.integers(len(self.tasks), size=len(envs))

    def _start(self, envs: np.ndarray, layouts: Layouts) -> None:
        """Start episodes in env slots ``envs`` from ``layouts`` and draw them."""
        n = len(envs)
        grid = np.full((n, GRID_SIZE, GRID_SIZE), EMPTY, dtype=np.int64)
        grid[:, [0, -1], :] = WALL
        grid[:, :, [0, -1]] = WALL
        rows = np.repeat(np.arange(n), layouts.objects.shape[1])
        pos = layouts.object_pos.reshape(-1, 2)
        # Later objects overwrite earlier ones, as Minigrid's put_obj does (cells are distinct anyway).
        grid[rows, pos[:, 1], pos[:, 0]] = OBJECT_CODE + layouts.objects.reshape(-1)
        self.grid[envs] = grid
        for name in ("objects", "object_pos", "agent_pos", "agent_dir"):
            getattr(self.layouts, name)[envs] = getattr(layouts, name)
        self.agent_pos[envs] = layouts.agent_pos
        self.agent_dir[envs] = layouts.agent_dir
        self.task[envs] = layouts.task
        self.step_count[envs] = 0
        codes = grid.copy()
        codes[np.arange(n), layouts.agent_pos[:, 1], layouts.agent_pos[:, 0]] = AGENT_CODE + layouts.agent_dir
        self.image[envs] = render_codes(codes, TILE_SIZE)

    def _observe(self) -> dict[str, Any]:
        return {"image": self.image.copy(), "direction": self.agent_dir.copy(),
                "mission": tuple(self.instructions[self.task])}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "mission" in options or "goals" in options:
            if "task" in options or "mission" not in options or "goals" not in options:
                raise ValueError('reset options take "mission" with "goals", or "task", not both')
            options = dict(options, task=self._task_indices(options["mission"], options["goals"]))
        if "task" in options:
            pinned = np.asarray(options["task"], dtype=np.int64)
            if pinned.size != self.num_envs:
                raise ValueError(f"got {pinned.size} task indices for {self.num_envs} envs")
            pinned = pinned.reshape(self.num_envs)
            if pinned.min() < 0 or pinned.max() >= len(self.tasks):
                raise ValueError(f"task indices must lie in [0, {len(self.tasks)})")
            self.pinned_task = pinned
        layouts = options.get("layouts")
        if layouts is None:
            layouts = sample_layouts(self.np_random, self._draw_tasks(self._arange), self.goal_table)
        elif len(layouts) != self.num_envs:
            raise ValueError(f"got {len(layouts)} layouts for {self.num_envs} envs")
        self._start(self._arange, layouts)
        self._started = True
        return self._observe(), {"task": self.task.copy()}

    def _task_indices(self, missions, goals) -> np.ndarray:
        """``(B,)`` task indices of per-slot (or broadcast) missions and goals, adding new tasks to ``tasks``."""
        single = isinstance(missions, str)
        missions = [missions] * self.num_envs if single else list(missions)
        goals = [goals] * self.num_envs if single else list(goals)
        if len(missions) != self.num_envs or len(goals) != self.num_envs:
            raise ValueError(f"got {len(missions)} missions and {len(goals)} goal sets for {self.num_envs} envs")
        slots = []
        for mission, goal in zip(missions, goals):
            task = task_of(mission, goal)
            same = [i for i, t in enumerate(self.tasks)
                    if (t.instruction, t.goal_mask) == (task.instruction, task.goal_mask)]
            if not same:
                self.tasks += (task,)
                same = [len(self.tasks) - 1]
            slots.append(same[0])
        self.goal_table = goal_table(self.tasks)
        self.instructions = np.array([t.instruction for t in self.tasks], dtype=object)
        return np.array(slots, dtype=np.int64)

    # ------------------------------------------------------------ dynamics

    def _redraw(self, envs: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        """Re-render cell ``(x, y)`` of each env in ``envs``."""
        codes = self.grid[envs, y, x]
        here = (self.agent_pos[envs, 0] == x) & (self.agent_pos[envs, 1] == y)
        codes = np.where(here, AGENT_CODE + self.agent_dir[envs], codes)
        tiles = self._tiles[codes]  # (n, t, t, 3)
        t = TILE_SIZE
        view = self.image.reshape(self.num_envs, GRID_SIZE, t, GRID_SIZE, t, 3)
        view[envs, y, :, x, :, :] = tiles

    def actions_of(self, actions) -> np.ndarray:
        """``(B,) int64`` actions, or the ValueError Minigrid gives for an action it does not know
        (out of range, not a whole number, NaN), or one naming a batch of the wrong shape."""
        raw = np.asarray(actions)
        if raw.shape not in ((self.num_envs,), (self.num_envs, 1)):
            raise ValueError(f"expected {self.num_envs} actions (shape ({self.num_envs},)), got shape {raw.shape}")
        raw = raw.reshape(self.num_envs)
        if raw.dtype.kind not in "iub":
            whole = np.isfinite(raw) & (raw == np.round(raw)) if raw.dtype.kind == "f" else np.zeros(raw.shape, bool)
            if not whole.all():
                raise ValueError(f"Unknown action: {raw[np.flatnonzero(~whole)[0]]}")
        out = raw.astype(np.int64)
        bad = (out < 0) | (out > DONE)
        if bad.any():
            raise ValueError(f"Unknown action: {out[np.flatnonzero(bad)[0]]}")
        return out

    def step(self, actions):
        if not self._started:
            raise ResetNeeded("step() called before reset(); call reset()")
        actions = self.actions_of(actions)
        envs = self._arange
        old = self.agent_pos.copy()
        front = old + DIR_TO_VEC[self.agent_dir]
        ahead = self.grid[envs, front[:, 1], front[:, 0]]

        self.agent_dir = np.where(actions == LEFT, (self.agent_dir - 1) % 4, self.agent_dir)
        self.agent_dir = np.where(actions == RIGHT, (self.agent_dir + 1) % 4, self.agent_dir)
        moves = (actions == FORWARD) & (ahead == EMPTY)
        self.agent_pos[moves] = front[moves]
        picks = (actions == PICKUP) & (ahead >= OBJECT_CODE) & (ahead < AGENT_CODE)
        empties_box = (actions == TOGGLE) & np.isin(ahead, _BOX_CODES)  # Minigrid's Box.toggle
        cleared = picks | empties_box
        self.grid[envs[cleared], front[cleared, 1], front[cleared, 0]] = EMPTY
        self._redraw(envs, old[:, 0], old[:, 1])
        self._redraw(envs, front[:, 0], front[:, 1])

        picked = np.where(picks, ahead - OBJECT_CODE, -1)
        success = picks & self.goal_table[self.task, picked.clip(min=0)]
        self.step_count += 1
        terminated = picks
        truncated = self.step_count >= self.max_steps
        rewards = STEP_REWARD + GOAL_REWARD * success
        info: dict[str, Any] = {"task": self.task.copy(), "picked": picked, "success": success}

        done = np.flatnonzero(terminated | truncated)
        if len(done):
            final = self._observe()
            info["final_obs"], info["_final_obs"] = final, terminated | truncated
            layouts = sample_layouts(self.np_random, self._draw_tasks(done), self.goal_table)
            self._start(done, layouts)
        return self._observe(), rewards, terminated, truncated, info

    def render(self):
        return self.image.copy()

    # ------------------------------------------------------------ checkpointing

    _STATE = ("grid", "agent_pos", "agent_dir", "task", "step_count", "image")
    _LAYOUT = ("objects", "object_pos", "agent_pos", "agent_dir")

    def state_dict(self) -> tuple[dict[str, np.ndarray], dict]:
        """Everything needed to continue exactly: ``(arrays, json-able)``."""
        arrays = {name: getattr(self, name).copy() for name in self._STATE}
        arrays.update({f"layout_{name}": getattr(self.layouts, name).copy() for name in self._LAYOUT})
        if self.pinned_task is not None:
            arrays["pinned_task"] = self.pinned_task.copy()
        return arrays, {"np_random": self.np_random.bit_generator.state}

    def load_state_dict(self, arrays: dict[str, np.ndarray], extra: dict) -> None:
        for name in self._STATE:
            getattr(self, name)[...] = arrays[name]
        for name in self._LAYOUT:
            getattr(self.layouts, name)[...] = arrays[f"layout_{name}"]
        self.pinned_task = arrays["pinned_task"].copy() if "pinned_task" in arrays else None
        self.np_random.bit_generator.state = extra["np_random"]
        self._started = True
