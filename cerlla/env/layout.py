"""Episode layouts and the one sampler both environments draw them from.

A layout is everything an episode starts from: its task, five objects on
distinct free cells (the first from the task's goal set, four distractors
uniform over the 18 objects), and the agent's cell and direction.  Positions
are Minigrid ``(x, y)`` grid coordinates; the free cells of the 7x7 room are
``1..5`` in each coordinate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from cerlla.domain.attributes import NUM_OBJECTS

GRID_SIZE = 7
"""Cells per side, walls included."""
NUM_FREE_CELLS = (GRID_SIZE - 2) ** 2
NUM_PLACED_OBJECTS = 5
"""One goal object and four distractors."""
NUM_DISTRACTORS = NUM_PLACED_OBJECTS - 1
MAX_STEPS = 100
STEP_REWARD = -0.1
"""r_0: the reward of every step."""
GOAL_REWARD = 2.0
"""r_tau: added when the picked object satisfies the task."""
WRONG_REWARD = 0.0
"""Added when the picked object does not satisfy it (none): the environment's lower bound r_MIN."""


@dataclass
class Layouts:
    """A batch of ``B`` episode layouts.

    Attributes:
        task: ``(B,) int64``, index into the task list of the environment.
        objects: ``(B, 5) int64``, object indices (see ``OBJECTS``); column 0 is the goal draw.
        object_pos: ``(B, 5, 2) int64``, ``(x, y)`` of each object.
        agent_pos: ``(B, 2) int64``, ``(x, y)`` of the agent.
        agent_dir: ``(B,) int64``, Minigrid direction (0 right, 1 down, 2 left, 3 up).
    """

    task: np.ndarray
    objects: np.ndarray
    object_pos: np.ndarray
    agent_pos: np.ndarray
    agent_dir: np.ndarray

    def __len__(self) -> int:
        return len(self.task)

    def __getitem__(self, index) -> Layouts:
        """The sub-batch at ``index`` (an int keeps a batch of one)."""
        index = np.atleast_1d(np.arange(len(self))[index])
        return Layouts(self.task[index], self.objects[index], self.object_pos[index],
                       self.agent_pos[index], self.agent_dir[index])

    @staticmethod
    def join(parts: list[Layouts]) -> Layouts:
        """The batches of ``parts``, one after another."""
        return Layouts(*(np.concatenate([getattr(p, name) for p in parts])
                         for name in ("task", "objects", "object_pos", "agent_pos", "agent_dir")))


def goal_cumulative(goal_table: np.ndarray) -> np.ndarray:
    """``(T, 18) float64``: each task's cumulative distribution of its goal draw, uniform over
    its goal set (``goal_table`` ``(T, 18) bool``, every row non-empty)."""
    goals = goal_table.astype(np.float64)
    return np.cumsum(goals / goals.sum(axis=1, keepdims=True), axis=1)


def sample_layouts(rng: np.random.Generator, task: np.ndarray, cumulative: np.ndarray) -> Layouts:
    """Draw one layout per entry of ``task``.

    Args:
        rng: the random source (an environment's ``np_random``).
        task: ``(B,) int``, the task of each layout.
        cumulative: ``(T, 18)``, each task's goal distribution, :func:`goal_cumulative` of the
            tasks' goal table (computed once by whoever draws).

    The draws, in this order: ``(B,)`` uniforms for the goals, ``(B, 4)`` distractors, ``(B, 25)``
    uniforms whose ranks order the free cells (the first five hold the objects, the sixth the
    agent), ``(B,)`` directions; :func:`place` turns them into the layout.
    """
    task = np.asarray(task, dtype=np.int64)
    n = len(task)
    goal_draw = rng.random(n)
    distractors = rng.integers(0, NUM_OBJECTS, size=(n, NUM_DISTRACTORS))
    cell_draw = rng.random((n, NUM_FREE_CELLS))
    objects = np.empty((n, NUM_PLACED_OBJECTS), dtype=np.int64)
    object_pos = np.empty((n, NUM_PLACED_OBJECTS, 2), dtype=np.int64)
    agent_pos = np.empty((n, 2), dtype=np.int64)
    place(goal_draw, np.ascontiguousarray(cumulative, dtype=np.float64), task, distractors, cell_draw,
          objects, object_pos, agent_pos)
    return Layouts(task=task, objects=objects, object_pos=object_pos, agent_pos=agent_pos,
                   agent_dir=rng.integers(0, 4, size=n))


@njit(cache=True, nogil=True)
def place(goal_draw, cumulative, task, distractors, cell_draw, objects, object_pos, agent_pos):
    """:func:`sample_layouts`'s draws made layouts, in place: the goal is the first object whose
    cumulative probability the draw does not exceed (inverse CDF); the objects and then the
    agent take the free cells of lowest ``cell_draw``, in order (``(x, y)`` from the cell's
    row-major index over the 5x5 free cells; the draws are distinct floats, so the order is the
    one ``argsort`` gives)."""
    side = GRID_SIZE - 2
    for i in range(task.shape[0]):
        goal = 0
        for k in range(cumulative.shape[1]):
            goal += goal_draw[i] > cumulative[task[i], k]
        objects[i, 0] = min(goal, NUM_OBJECTS - 1)
        objects[i, 1:] = distractors[i]
        last = -1.0                      # the k-th lowest draw is the lowest above the (k-1)-th
        for k in range(NUM_PLACED_OBJECTS + 1):
            cell, lowest = 0, 2.0
            for c in range(cell_draw.shape[1]):
                if last < cell_draw[i, c] < lowest:
                    cell, lowest = c, cell_draw[i, c]
            last = lowest
            x, y = cell % side + 1, cell // side + 1
            if k < NUM_PLACED_OBJECTS:
                object_pos[i, k, 0], object_pos[i, k, 1] = x, y
            else:
                agent_pos[i, 0], agent_pos[i, 1] = x, y
