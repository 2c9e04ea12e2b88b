"""The batched twin of :class:`~cerlla.env.pickup.PickUpObjectEnv`: ``B`` rooms stepped as arrays.

Same dynamics, layouts, rewards and pixels as the Minigrid environment (tested
frame by frame), at array speed.  Grids are ``(B, 7, 7)`` cell codes indexed
``[b, y, x]``.  The dynamics and the drawing run in compiled loops over the
rooms (:func:`step_rooms`, :func:`draw_tiles`, :func:`start_rooms`; numba,
``nogil``) that write into preallocated buffers and redraw only the tiles a
step changes: the agent's cell and the one in front of it when their code
changed, and whole frames only for rooms that start an episode.

Autoreset is Gymnasium's ``SAME_STEP`` mode: when an episode ends, the
observation returned is the first of the next episode and the last one is in
``info["final_obs"]`` (rows where ``info["_final_obs"]`` is true; the other
rows are zeros, or, with ``copy=False``, whatever an earlier step left there).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import njit

from cerlla.domain.attributes import TYPES
from cerlla.domain.tasks import TASKS, Task
from cerlla.env.layout import GOAL_REWARD, GRID_SIZE, MAX_STEPS, STEP_REWARD, Layouts, goal_cumulative, sample_layouts
from cerlla.env.pickup import PickUpObjectEnv, goal_table, task_of
from cerlla.env.render import AGENT_CODE, EMPTY, NUM_CODES, OBJECT_CODE, TILE_SIZE, WALL, render_codes, tile_table

DIR_TO_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
"""``(4, 2)``: the ``(dx, dy)`` of each Minigrid direction."""
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)
IS_BOX = np.array([OBJECT_CODE <= c < AGENT_CODE and (c - OBJECT_CODE) % len(TYPES) == TYPES.index("box")
                   for c in range(NUM_CODES)])
"""``(NUM_CODES,) bool``: the codes of boxes, which Minigrid's ``Box.toggle`` empties."""
OBS_MODES = ("rgb", "symbolic")


@njit(cache=True, nogil=True, inline="always")
def _show(codes, changed, b, slot, x, y, code):
    """Show ``code`` at cell ``(x, y)`` of room ``b`` in ``codes``; ``changed[b, slot]`` is the
    cell's row-major index if its code changed, else -1."""
    if codes[b, y, x] == code:
        changed[b, slot] = -1
    else:
        codes[b, y, x] = code
        changed[b, slot] = y * codes.shape[2] + x


@njit(cache=True, nogil=True)
def step_rooms(actions, grid, codes, changed, agent_pos, agent_dir, task, step_count, goal_table,
               max_steps, picked, success, terminated, truncated, rewards, ended, done):
    """One step of every room, in place: ``(-1, n)`` with ``n`` rooms whose episode ended, or
    ``(b, 0)`` with ``b`` the first action outside ``0..6`` (and then nothing is stepped).

    Args:
        actions: ``(B,) int64``.
        grid: ``(B, 7, 7) uint8`` cell codes without the agent; objects picked or toggled away are cleared.
        codes: ``(B, 7, 7) uint8``, what each cell shows (the agent drawn in); the symbolic observation.
        changed: ``(B, 2) int64`` output: the cells (row-major index, or -1) whose code the step
            changed, the ones :func:`draw_tiles` redraws (the agent's cell and the one in front).
        agent_pos, agent_dir, task, step_count: ``(B, 2)``, ``(B,)``, ``(B,)``, ``(B,)`` int64, updated.
        goal_table: ``(T, 18) bool``.
        max_steps: steps after which an episode is truncated.
        picked, success, terminated, truncated, rewards: ``(B,)`` outputs: the picked object or -1,
            whether it satisfies the task, whether the episode ended by a pickup or by time, and
            ``STEP_REWARD + GOAL_REWARD * success``.
        ended, done: ``(B,) bool`` whether each room's episode ended, and ``(B,) int64`` whose
            first ``n`` entries are those rooms, in order.
    """
    for b in range(actions.shape[0]):
        if actions[b] < LEFT or actions[b] > DONE:
            return b, 0
    n = 0
    for b in range(actions.shape[0]):
        x0, y0, d = agent_pos[b, 0], agent_pos[b, 1], agent_dir[b]
        fx, fy = x0 + DIR_TO_VEC[d, 0], y0 + DIR_TO_VEC[d, 1]
        ahead = grid[b, fy, fx]
        a = actions[b]
        moved, p = False, -1
        if a == LEFT:
            d = (d + 3) % 4
        elif a == RIGHT:
            d = (d + 1) % 4
        elif a == FORWARD and ahead == EMPTY:
            moved = True
        elif a == PICKUP and OBJECT_CODE <= ahead < AGENT_CODE:
            p = ahead - OBJECT_CODE
            grid[b, fy, fx] = EMPTY
        elif a == TOGGLE and IS_BOX[ahead]:
            grid[b, fy, fx] = EMPTY
        agent_dir[b] = d
        if moved:
            agent_pos[b, 0], agent_pos[b, 1] = fx, fy
            _show(codes, changed, b, 0, x0, y0, grid[b, y0, x0])
            _show(codes, changed, b, 1, fx, fy, AGENT_CODE + d)
        else:
            _show(codes, changed, b, 0, x0, y0, AGENT_CODE + d)
            _show(codes, changed, b, 1, fx, fy, grid[b, fy, fx])
        right = p >= 0 and goal_table[task[b], p]
        picked[b], success[b], terminated[b] = p, right, p >= 0
        step_count[b] += 1
        truncated[b] = step_count[b] >= max_steps
        rewards[b] = STEP_REWARD + GOAL_REWARD if right else STEP_REWARD
        ended[b] = terminated[b] or truncated[b]
        if ended[b]:
            done[n] = b
            n += 1
    return -1, n


@njit(cache=True, nogil=True)
def draw_tiles(changed, codes, image, tiles):
    """Redraw the ``changed`` cells ``(B, 2)`` (row-major indices, -1 none) of each room's frame
    from ``codes``: ``image`` and ``tiles`` come as rows of pixels ``(B, 56, 56 * 3)`` and
    ``(NUM_CODES, 8, 8 * 3)``.  Apart from :func:`step_rooms` so that its loop never touches
    pixels: in one loop, the pixel writes (which could alias the codes) slow the symbolic step 3x."""
    t, row, size = tiles.shape[1], tiles.shape[2], codes.shape[2]
    for b in range(changed.shape[0]):
        for slot in range(changed.shape[1]):
            cell = changed[b, slot]
            if cell >= 0:
                y, x = cell // size, cell % size
                code = codes[b, y, x]
                for i in range(t):
                    for k in range(row):
                        image[b, y * t + i, x * row + k] = tiles[code, i, k]


@njit(cache=True, nogil=True)
def start_rooms(envs, layout, started, room, grid, codes, image, tiles):
    """Start episodes in rooms ``envs`` ``(n,)``: ``layout`` is their batch of ``n`` layouts
    (task ``(n,)``, objects ``(n, k)``, object_pos ``(n, k, 2)``, agent_pos ``(n, 2)``, agent_dir
    ``(n,)``), copied into ``started`` (objects, object_pos, agent_pos, agent_dir of every room's
    episode: the env's :class:`~cerlla.env.layout.Layouts`); ``room`` (task, agent_pos,
    agent_dir, step_count of every room) is set to the episode's start, and each room is drawn
    whole into ``grid``, ``codes`` and ``image`` (see :func:`step_rooms`)."""
    task, objects, object_pos, agent_pos, agent_dir = layout
    size = grid.shape[1]
    for i in range(envs.shape[0]):
        b = envs[i]
        started[0][b], started[1][b], started[2][b], started[3][b] = objects[i], object_pos[i], agent_pos[i], agent_dir[i]
        room[0][b], room[1][b], room[2][b], room[3][b] = task[i], agent_pos[i], agent_dir[i], 0
        grid[b] = EMPTY
        grid[b, 0, :] = WALL
        grid[b, size - 1, :] = WALL
        grid[b, :, 0] = WALL
        grid[b, :, size - 1] = WALL
        for k in range(objects.shape[1]):  # later objects overwrite earlier ones, as Minigrid's put_obj does
            grid[b, object_pos[i, k, 1], object_pos[i, k, 0]] = OBJECT_CODE + objects[i, k]
        codes[b] = grid[b]
        codes[b, agent_pos[i, 1], agent_pos[i, 0]] = AGENT_CODE + agent_dir[i]
        if image.shape[0]:                                  # row by row: the frame written in order
            t, row = tiles.shape[1], tiles.shape[2]
            for py in range(size * t):
                for x in range(size):
                    tile = tiles[codes[b, py // t, x], py % t]
                    for k in range(row):
                        image[b, py, x * row + k] = tile[k]


class PickUpVectorEnv(VectorEnv):
    """``num_envs`` PickUpObject rooms as one ``gymnasium.vector.VectorEnv``.

    Observations are ``{"image": (B, 56, 56, 3) uint8, "direction": (B,) int64,
    "mission": tuple of B str}``; with ``obs_mode="symbolic"``, ``"codes": (B, 7, 7)
    uint8`` cell codes (see :mod:`cerlla.env.render`; exactly ``FrameCodec().encode``
    of the frames) instead of ``"image"``, and no pixels are drawn at all.  With
    ``copy=False`` (Gymnasium's flag of the same name) the arrays handed out (observations,
    rewards, flags, ``picked`` and ``success``, final observations) are the environment's own buffers,
    valid until the next step.  ``info`` always holds,
    for every env: ``"task"`` ``(B,)`` the task index (of the episode that was
    stepped), ``"picked"`` ``(B,)`` the picked object index or -1, ``"success"``
    ``(B,)`` bool.

    Reset options: ``{"task": (B,) int}`` pins each env slot to a task index
    (autoresets keep it); ``{"mission": str or B str, "goals": goals or B goals}``
    (goals as ``[[colour, type], ...]`` or an 18-bit mask) pins each slot to any
    instruction and goal set, added to ``tasks`` if new; ``{"layouts": Layouts}``
    starts every slot from an exact layout (a batch of ``B``).  Without these,
    every episode draws its task uniformly from ``tasks``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"]}

    def __init__(self, num_envs: int, tasks: Sequence[Task] = TASKS, max_steps: int = MAX_STEPS,
                 render_mode: str | None = None, obs_mode: str = "rgb", copy: bool = True):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {', '.join(OBS_MODES)}, got {obs_mode!r}")
        self.num_envs = num_envs
        self.tasks = tuple(tasks)
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.obs_mode = obs_mode
        self.copy = copy
        self._set_tasks(self.tasks)
        self._tiles = tile_table(TILE_SIZE).reshape(NUM_CODES, TILE_SIZE, TILE_SIZE * 3)
        b = num_envs
        self.grid = np.full((b, GRID_SIZE, GRID_SIZE), EMPTY, dtype=np.uint8)
        self.codes = np.zeros((b, GRID_SIZE, GRID_SIZE), dtype=np.uint8)
        """What each cell shows, the agent drawn in: the symbolic observation."""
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
        self._started_layouts = (self.layouts.objects, self.layouts.object_pos, self.layouts.agent_pos,
                                 self.layouts.agent_dir)
        self._room = (self.task, self.agent_pos, self.agent_dir, self.step_count)
        """:func:`start_rooms`'s views of the layouts and of the rooms' state."""
        pixels = GRID_SIZE * TILE_SIZE
        self.image = np.zeros((b if obs_mode == "rgb" else 0, pixels, pixels, 3), dtype=np.uint8)
        """The frames (RGB mode; no rooms in symbolic mode)."""
        self._rows = self.image.reshape(len(self.image), pixels, pixels * 3)   # a view: the kernels' layout
        self._missions: tuple[str, ...] = ()
        self._mission_list: list[str] = [""] * b
        self._final = None if copy else np.zeros_like(self.codes if obs_mode == "symbolic" else self.image)
        self._outputs = {"picked": np.int64, "success": np.bool_, "terminated": np.bool_,
                         "truncated": np.bool_, "rewards": np.float64}
        self._arange = np.arange(b)
        self._changed = np.full((b, 2), -1, dtype=np.int64)
        self._done = np.zeros(b, dtype=np.int64)
        self._ended = np.zeros(b, dtype=np.bool_)
        """:func:`step_rooms`'s cells to redraw, the indices of the rooms whose episode ended, and
        (handed out as ``info["_final_obs"]`` with ``copy=False``) the mask of them."""
        self._out: dict[str, np.ndarray] | None = \
            None if copy else {name: np.empty(b, dtype) for name, dtype in self._outputs.items()}
        """With ``copy=False``, the step's outputs are buffers too."""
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
        space = self._reference.observation_space
        if self.obs_mode == "rgb":
            return space
        codes = spaces.Box(0, NUM_CODES - 1, (GRID_SIZE, GRID_SIZE), np.uint8)
        return spaces.Dict({"codes": codes, "direction": space["direction"], "mission": space["mission"]})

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

    def _set_tasks(self, tasks: tuple[Task, ...]) -> None:
        self.tasks = tasks
        self.goal_table = goal_table(tasks)
        self.goal_cumulative = goal_cumulative(self.goal_table)
        self.instructions = np.array([t.instruction for t in tasks], dtype=object)

    def _draw_tasks(self, envs: np.ndarray) -> np.ndarray:
        if self.pinned_task is not None:
            return self.pinned_task[envs]
        return self.np_random.integers(len(self.tasks), size=len(envs))

    def _start(self, envs: np.ndarray, layouts: Layouts) -> None:
        """Start episodes in env slots ``envs`` from ``layouts`` and draw them."""
        start_rooms(envs, (layouts.task, layouts.objects, layouts.object_pos, layouts.agent_pos, layouts.agent_dir),
                    self._started_layouts, self._room, self.grid, self.codes, self._rows, self._tiles)
        for env, instruction in zip(envs.tolist(), self.instructions[layouts.task].tolist()):
            self._mission_list[env] = instruction
        self._missions = tuple(self._mission_list)

    @property
    def _pixels(self) -> tuple[str, np.ndarray]:
        """The observation's key and buffer: ``"image"`` or ``"codes"``."""
        return ("image", self.image) if self.obs_mode == "rgb" else ("codes", self.codes)

    def _observe(self) -> dict[str, Any]:
        key, pixels = self._pixels
        if not self.copy:
            return {key: pixels, "direction": self.agent_dir, "mission": self._missions}
        return {key: pixels.copy(), "direction": self.agent_dir.copy(), "mission": self._missions}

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
            layouts = sample_layouts(self.np_random, self._draw_tasks(self._arange), self.goal_cumulative)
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
        self._set_tasks(self.tasks)
        return np.array(slots, dtype=np.int64)

    # ------------------------------------------------------------ dynamics

    def actions_of(self, actions) -> np.ndarray:
        """``(B,) int64`` actions, or the ValueError Minigrid gives for one that is not a whole
        number (or NaN), or one naming a batch of the wrong shape; :meth:`step` checks the range."""
        if type(actions) is np.ndarray and actions.dtype == np.int64 and actions.shape == (self.num_envs,):
            return actions
        raw = np.asarray(actions)
        if raw.shape not in ((self.num_envs,), (self.num_envs, 1)):
            raise ValueError(f"expected {self.num_envs} actions (shape ({self.num_envs},)), got shape {raw.shape}")
        raw = raw.reshape(self.num_envs)
        if raw.dtype.kind not in "iub":
            whole = np.isfinite(raw) & (raw == np.round(raw)) if raw.dtype.kind == "f" else np.zeros(raw.shape, bool)
            if not whole.all():
                raise ValueError(f"Unknown action: {raw[np.flatnonzero(~whole)[0]]}")
        return raw.astype(np.int64)

    def step(self, actions):
        if not self._started:
            raise ResetNeeded("step() called before reset(); call reset()")
        actions = self.actions_of(actions)
        out = self._out if self._out is not None else \
            {name: np.empty(self.num_envs, dtype) for name, dtype in self._outputs.items()}
        ended = np.empty(self.num_envs, np.bool_) if self.copy else self._ended
        bad, count = step_rooms(actions, self.grid, self.codes, self._changed, self.agent_pos, self.agent_dir,
                                self.task, self.step_count, self.goal_table, self.max_steps, out["picked"],
                                out["success"], out["terminated"], out["truncated"], out["rewards"], ended, self._done)
        if bad >= 0:
            raise ValueError(f"Unknown action: {actions[bad]}")
        if self.obs_mode == "rgb":
            draw_tiles(self._changed, self.codes, self._rows, self._tiles)
        terminated, truncated = out["terminated"], out["truncated"]
        info: dict[str, Any] = {"task": self.task.copy(), "picked": out["picked"], "success": out["success"]}
        if count:
            done = self._done[:count]
            key, pixels = self._pixels
            last = np.zeros(pixels.shape, pixels.dtype) if self._final is None else self._final
            last[done] = pixels[done]
            info["final_obs"] = {key: last, "direction": self.agent_dir.copy(), "mission": self._missions}
            info["_final_obs"] = ended
            layouts = sample_layouts(self.np_random, self._draw_tasks(done), self.goal_cumulative)
            self._start(done, layouts)
        return self._observe(), out["rewards"], terminated, truncated, info

    def render(self):
        """``(B, 56, 56, 3) uint8``: the frames (drawn from the codes in symbolic mode)."""
        return self.image.copy() if self.obs_mode == "rgb" else render_codes(self.codes.astype(np.int64), TILE_SIZE)

    # ------------------------------------------------------------ checkpointing

    _STATE = ("grid", "agent_pos", "agent_dir", "task", "step_count")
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
        self.codes[...] = self.grid
        self.codes[self._arange, self.agent_pos[:, 1], self.agent_pos[:, 0]] = AGENT_CODE + self.agent_dir
        if self.obs_mode == "rgb":
            self.image[...] = render_codes(self.codes.astype(np.int64), TILE_SIZE)
        self._mission_list = self.instructions[self.task].tolist()
        self._missions = tuple(self._mission_list)
        self._started = True
