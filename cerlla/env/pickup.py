"""The Minigrid environment of the paper: pick up an object that the instruction allows."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.minigrid_env import MiniGridEnv

from cerlla.domain.attributes import OBJECT_INDEX, OBJECTS
from cerlla.domain.families import goal_mask_of
from cerlla.domain.tasks import TASKS, Task, task_by_instruction
from cerlla.env.layout import GOAL_REWARD, GRID_SIZE, MAX_STEPS, STEP_REWARD, Layouts, goal_cumulative, sample_layouts
from cerlla.env.render import TILE_SIZE, make_object


def goal_table(tasks: Sequence[Task]) -> np.ndarray:
    """``(T, 18) bool``: the goal set of each task, as rows over the objects."""
    return np.array([[t.goal_mask >> i & 1 for i in range(len(OBJECTS))] for t in tasks], dtype=bool)


def _instruction(instruction: str) -> str:
    return instruction


def task_of(mission: str, goals) -> Task:
    """A task from a mission string and its goals: ``[[colour, type], ...]`` or an 18-bit mask."""
    if not isinstance(mission, str) or not mission.strip():
        raise ValueError(f"the mission must be a non-empty string, got {mission!r}")
    mask = goals if isinstance(goals, (int, np.integer)) else goal_mask_of(goals, f"the goals of {mission!r}")
    return Task(mission, mask=int(mask))


class PickUpObjectEnv(MiniGridEnv):
    """
    ## Description

    The room of Cohen, Nangue Tasse et al. (TMLR 2024): a 7x7 grid (walls
    included, so 5x5 free cells) holding five objects.  The mission is one of
    the paper's 162 Boolean instructions, such as "pick up a box that is not
    yellow"; the agent must pick up an object that satisfies it.  Each episode
    draws a task (the one given, or uniformly from the task list), then one
    object from the task's goal set and four distractors uniformly from the 18
    objects, all on distinct free cells, and the agent on a free cell with a
    random direction.

    ## Mission Space

    "pick up a {colour} {type}", "pick up a {type} that is not {colour}", ...:
    the instructions of :data:`cerlla.domain.tasks.TASKS` (the ``tasks`` argument).
    Colours: red, green, blue, purple, yellow, grey.  Types: key, ball, box.

    ## Action Space

    | Num | Name         | Action                               |
    |-----|--------------|--------------------------------------|
    | 0   | left         | Turn left                            |
    | 1   | right        | Turn right                           |
    | 2   | forward      | Move forward                         |
    | 3   | pickup       | Pick up the object in front          |
    | 4   | drop         | Unused (nothing is ever carried)     |
    | 5   | toggle       | Minigrid's toggle (a box is emptied: it disappears) |
    | 6   | done         | Unused                               |

    ## Observation Encoding

    Fully observable: ``obs["image"]`` is the top-down RGB view of the whole
    room, 56x56x3 uint8 (tile size 8, no view-cone highlight);
    ``obs["direction"]`` the agent's direction; ``obs["mission"]`` the instruction.

    ## Rewards

    -0.1 every step; picking up an object that satisfies the task adds +2
    (1.9 on that step).

    ## Termination

    The episode ends when the agent picks up any object (``info["success"]``
    says whether it was a right one, ``info["picked"]`` which object, by index,
    ``info["picked_object"]`` as ``(colour, type)``); it is truncated after
    ``max_steps`` steps (default 100).

    ## Registered Configurations

    - ``cerlla/PickUpObject-v0``

    ## Reset options

    ``options={"task": instruction or Task}`` fixes the episode's task;
    ``options={"mission": str, "goals": [[colour, type], ...]}`` plays any
    instruction with any non-empty goal set, in the task list or not;
    ``options={"layout": Layouts}`` (a batch of one, its task an index into the
    task list) replays an exact layout.

    ``gymnasium.make("cerlla/PickUpObject-v0", mission=..., goals=...)`` makes
    an environment of that one task.
    """

    def __init__(self, tasks: Sequence[Task] = TASKS, task: Task | str | None = None,
                 max_steps: int = MAX_STEPS, render_mode: str | None = None, mission: str | None = None,
                 goals=None, **kwargs: Any):
        if (mission is None) != (goals is None):
            raise ValueError("give both mission and goals, or neither")
        if mission is not None:
            task = task_of(mission, goals)
            tasks = (task,)
        self.tasks = tuple(tasks)
        if not self.tasks:
            raise ValueError("the task list is empty")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.goal_table = goal_table(self.tasks)
        self.fixed_task = self._as_task(task) if task is not None else None
        self.task: Task = self.fixed_task or self.tasks[0]
        mission_space = MissionSpace(mission_func=_instruction,
                                     ordered_placeholders=[[t.instruction for t in self.tasks]])
        super().__init__(mission_space=mission_space, grid_size=GRID_SIZE, max_steps=max_steps,
                         see_through_walls=True, render_mode=render_mode, highlight=False,
                         tile_size=TILE_SIZE, **kwargs)
        side = GRID_SIZE * TILE_SIZE
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (side, side, 3), dtype=np.uint8),
            "direction": spaces.Discrete(4),
            "mission": mission_space,
        })
        self._layout: Layouts | None = None
        self._ended = True
        """Whether the episode has ended (or none has begun): ``step`` then needs a ``reset``."""

    def _as_task(self, task: Task | str) -> Task:
        if isinstance(task, Task):
            return task                                    # any task, in the list or not
        task = task_by_instruction(task)
        if task not in self.tasks:
            raise ValueError(f"task {task.instruction!r} is not in this environment's task list")
        return task

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = options or {}
        self._layout = options.get("layout")
        self._option_task = self._as_task(options["task"]) if "task" in options else None
        if "mission" in options or "goals" in options:
            if "mission" not in options or "goals" not in options:
                raise ValueError('reset options need both "mission" and "goals"')
            self._option_task = task_of(options["mission"], options["goals"])
        self._ended = False
        return super().reset(seed=seed)

    def _gen_grid(self, width: int, height: int) -> None:
        layout = self._layout
        if layout is None:
            task = self._option_task or self.fixed_task
            if task is None:
                task = self.tasks[int(self.np_random.integers(len(self.tasks)))]
            # One row of goals draws the same layout as the task's row of the whole table.
            layout = sample_layouts(self.np_random, np.array([0]), goal_cumulative(goal_table([task])))
            self.task = task
        else:
            self.task = self.tasks[int(layout.task[0])]
        self.mission = self.task.instruction
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        for obj, (x, y) in zip(layout.objects[0], layout.object_pos[0]):
            self.put_obj(make_object(int(obj)), int(x), int(y))
        x, y = layout.agent_pos[0]
        self.agent_pos = (int(x), int(y))
        self.agent_dir = int(layout.agent_dir[0])

    def gen_obs(self) -> dict[str, Any]:
        return {"image": self.get_frame(highlight=False, tile_size=TILE_SIZE),
                "direction": self.agent_dir, "mission": self.mission}

    def step(self, action):
        if self._ended:
            raise ResetNeeded("step() called before reset() or after the episode ended; call reset()")
        if np.ndim(action) and np.size(action) != 1:       # Minigrid's `action == ...` would be numpy's 'ambiguous'
            raise ValueError(f"expected one action, got an array of shape {np.shape(action)}")
        obs, _, _, truncated, _ = super().step(action)
        picked = self.carrying
        info: dict[str, Any] = {"picked": -1, "picked_object": None, "success": False}
        if picked is not None:
            info["picked_object"] = (picked.color, picked.type)
            info["picked"] = OBJECT_INDEX[info["picked_object"]]
            info["success"] = bool(self.task.goal_mask >> info["picked"] & 1)
        reward = STEP_REWARD + GOAL_REWARD * info["success"]
        self._ended = picked is not None or truncated
        return obs, reward, picked is not None, truncated, info
