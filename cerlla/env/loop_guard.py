"""Greedy acting that cannot be trapped in a cycle of the deterministic room.

The room is deterministic and fully observed: the frame is the whole state.
So a memoryless greedy policy that meets the same frame twice in an episode
is in a cycle it can never leave; it turns or bumps into a wall until the
step limit (100 steps, a certain failure).  The guard remembers, per env, a
hash of every frame it acted in and the actions it took there, and in a frame
seen before it takes, of the six moves (every action but picking up), the
highest-valued of those tried fewest times there: first each untried one, then
each again in turn.  An escape from a cycle is a move: picking up ends the
episode, on the object ahead, which only the values should choose (at
development seed 0, most basis episodes lost by a guard that could escape by a
pickup ended on such a pickup, by a scratch count); and a frame met again after
every move was tried there is a larger cycle, left by the next move in turn, not
by the greedy one that began it (with the greedy fallback, most of that seed's
lost episodes still timed out).
Up to the first repeated frame it acts exactly as plain greedy, so every
episode plain greedy wins is won the same way, in the same steps; it only
changes episodes plain greedy would lose by timeout.
"""

from __future__ import annotations

import numpy as np

from cerlla.env.layout import MAX_STEPS
from cerlla.env.vector import PICKUP

LOOP_GUARD_HELP = ("act greedily, but in a frame already seen this episode take the best of the moves tried "
                   "fewest times there, never a pickup (--no-loop-guard: plain greedy, the paper's rule, which "
                   "times out in any cycle)")
_FRAME_WORDS = 56 * 56 * 3 // 8
_HASH_WEIGHTS = np.random.default_rng(0).integers(1, 2**63, _FRAME_WORDS, dtype=np.uint64) | np.uint64(1)


def frame_hashes(frames: np.ndarray) -> np.ndarray:
    """``(n, 56, 56, 3) uint8`` -> ``(n,) uint64``: a 64-bit hash of each frame."""
    words = np.ascontiguousarray(frames).reshape(len(frames), -1).view(np.uint64)
    return (words * _HASH_WEIGHTS).sum(axis=1, dtype=np.uint64)


class LoopGuard:
    """Per-env memory of (frame, action) pairs for ``num_envs`` episodes at once.

    ``enabled=False`` gives plain greedy (``argmax_a``), the paper's rule.
    """

    def __init__(self, num_envs: int, enabled: bool = True, max_steps: int = MAX_STEPS):
        self.enabled = enabled
        self.frames = np.zeros((num_envs, max_steps + 1), dtype=np.uint64)
        self.actions = np.zeros((num_envs, max_steps + 1), dtype=np.int64)
        self.length = np.zeros(num_envs, dtype=np.int64)

    def reset(self, envs: np.ndarray | None = None) -> None:
        """Forget the episodes of ``envs`` (all envs by default): they start anew."""
        self.length[slice(None) if envs is None else envs] = 0

    def act(self, envs: np.ndarray, frames: np.ndarray, values) -> np.ndarray:
        """The action of each env in ``envs`` (``(n,) int``).

        ``frames``: ``(n, 56, 56, 3) uint8``, what each of them sees now;
        ``values``: ``(n, 7)`` action values (for WVFs, ``max_g Q(s, g, a)``).
        Returns ``(n,) int64`` actions, and records them.
        """
        values = np.asarray(values.detach() if hasattr(values, "detach") else values)   # a torch tensor too
        if not self.enabled:
            return values.argmax(axis=1)
        hashes = frame_hashes(frames)
        history = self.frames[envs]
        seen = (history == hashes[:, None]) & (np.arange(history.shape[1]) < self.length[envs][:, None])
        tries = np.zeros(values.shape, dtype=np.int64)      # (n, 7): times each action was taken in this frame
        rows, steps = np.nonzero(seen)
        np.add.at(tries, (rows, self.actions[envs[rows], steps]), 1)
        tries[seen.any(axis=1), PICKUP] = MAX_STEPS + 1     # an escape never picks up
        fewest = tries == tries.min(axis=1, keepdims=True)  # a new frame: every action, so plain greedy
        actions = np.where(fewest, values, -np.inf).argmax(axis=1)
        slot = np.minimum(self.length[envs], history.shape[1] - 1)
        self.frames[envs, slot] = hashes
        self.actions[envs, slot] = actions
        self.length[envs] = slot + 1
        return actions
