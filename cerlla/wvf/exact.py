"""Exact world value functions by value iteration on the grid decoded from a frame.

A reference ceiling for the learned ones (``cerlla evaluate --exact``) and for
testing composition and evaluation: it reads the frame's cell codes (as the
learner could), so it is an honest Q function of frames.  Toggling is treated
as a no-op (the optimal policy never needs it), so a goal walled in by other
objects stays out of reach: those episodes are lost by any agent.  Slow: tens
of milliseconds a frame, one frame at a time.
"""

import numpy as np
import torch

from cerlla.domain.attributes import NUM_OBJECTS
from cerlla.env.layout import GOAL_REWARD, STEP_REWARD, WRONG_REWARD
from cerlla.env.render import AGENT_CODE, EMPTY, OBJECT_CODE, FrameCodec
from cerlla.env.vector import DIR_TO_VEC

CODEC = FrameCodec()


def optimal_q(frames: np.ndarray, gamma: float = 0.95, penalty: float = -10.0, sweeps: int = 60,
              min_reward: float = WRONG_REWARD):
    """``(B, 56, 56, 3) uint8`` -> ``(Q_min, Q_max)``, each ``(B, 18, 7)``: the exact WVFs of the
    min and max tasks at discount ``gamma``, ``penalty`` (r-bar_MIN) for a wrong goal and
    ``min_reward`` (r_MIN) for the min task's pickups."""
    out_min, out_max = [], []
    for codes in CODEC.encode(frames).astype(np.int64):
        agent = np.argwhere(codes >= AGENT_CODE)[0]
        ay, ax, adir = agent[0], agent[1], codes[agent[0], agent[1]] - AGENT_CODE
        grid = codes.copy()
        grid[ay, ax] = EMPTY
        cells = [(y, x) for y in range(7) for x in range(7)]
        index = {c: i for i, c in enumerate(cells)}
        n = len(cells) * 4
        nxt = np.tile(np.arange(n)[:, None], (1, 7))
        picked = np.full((n, 7), -1)
        for (y, x) in cells:
            for d in range(4):
                s = index[(y, x)] * 4 + d
                nxt[s, 0], nxt[s, 1] = index[(y, x)] * 4 + (d - 1) % 4, index[(y, x)] * 4 + (d + 1) % 4
                fx, fy = x + DIR_TO_VEC[d][0], y + DIR_TO_VEC[d][1]
                if 0 <= fx < 7 and 0 <= fy < 7:
                    if grid[fy, fx] == EMPTY:
                        nxt[s, 2] = index[(fy, fx)] * 4 + d
                    elif OBJECT_CODE <= grid[fy, fx] < AGENT_CODE:
                        picked[s, 3] = grid[fy, fx] - OBJECT_CODE
        goal_reward = np.array([STEP_REWARD + min_reward, STEP_REWARD + GOAL_REWARD])[:, None, None, None]
        hit = picked[None] == np.arange(NUM_OBJECTS)[:, None, None]          # (18, n, 7)
        terminal = np.where(hit[None], goal_reward, penalty)                   # (2, 18, n, 7)
        ends = picked >= 0
        v = np.zeros((2, NUM_OBJECTS, n))
        for _ in range(sweeps):
            q = np.where(ends, terminal, STEP_REWARD + gamma * v[:, :, nxt])
            v = q.max(axis=-1)
        s = index[(ay, ax)] * 4 + adir
        out_min.append(q[0, :, s])
        out_max.append(q[1, :, s])
    return torch.tensor(np.array(out_min), dtype=torch.float32), torch.tensor(np.array(out_max), dtype=torch.float32)
