"""The room's eight symmetries (rotations and reflections), on cell codes and actions.

The room is a square with walls all round, so rotating or mirroring a state
gives a state of the same MDP: the same objects reachable in the same number
of steps.  Rotating leaves actions as they are; mirroring swaps the left and
right turns.  Values are invariant: ``Q(T s, g, T a) = Q(s, g, a)``.  The
WVF learner uses them to see eight layouts for every one it stored.
"""

from __future__ import annotations

import numpy as np

from cerlla.env.render import AGENT_CODE
from cerlla.env.vector import LEFT, RIGHT

NUM_SYMMETRIES = 8
"""Four rotations, each with and without a mirror: symmetry ``k`` rotates ``k % 4`` quarter turns, mirrors if ``k >= 4``."""


def transform_codes(codes: np.ndarray, symmetry: int) -> np.ndarray:
    """``(B, 7, 7)`` cell codes (``[y, x]``) of states -> the same under ``symmetry``.

    A quarter turn (``np.rot90``) maps ``(x, y)`` to ``(y, 6 - x)``, so a
    Minigrid direction ``d`` becomes ``d - 1``; the mirror maps ``x`` to
    ``6 - x`` and ``d`` to ``2 - d`` (mod 4).
    """
    rotations, mirror = symmetry % 4, symmetry >= 4
    out = np.rot90(codes, rotations, axes=(1, 2))
    if mirror:
        out = out[:, :, ::-1]
    out = np.ascontiguousarray(out)
    agent = out >= AGENT_CODE
    out[agent] = (AGENT_CODE + transform_directions(out[agent].astype(np.int64) - AGENT_CODE, symmetry)).astype(out.dtype)
    return out


def transform_directions(directions: np.ndarray, symmetry: int) -> np.ndarray:
    """Minigrid directions under ``symmetry``: ``d - rotations``, then ``2 - d`` if mirrored (mod 4)."""
    out = (np.asarray(directions) - symmetry % 4) % 4
    return (2 - out) % 4 if symmetry >= 4 else out


def transform_actions(actions: np.ndarray, symmetry: int) -> np.ndarray:
    """The actions that do under ``symmetry`` what ``actions`` did: the mirror swaps the turns."""
    if symmetry < 4:
        return actions
    return np.where(actions == LEFT, RIGHT, np.where(actions == RIGHT, LEFT, actions))
