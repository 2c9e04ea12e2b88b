"""Throughput of the Minigrid environment and its batched twin on random actions."""

from __future__ import annotations

import time

import numpy as np

from cerlla.env.pickup import PickUpObjectEnv
from cerlla.env.vector import PickUpVectorEnv


def _steps_per_second(step, batch: int, seconds: float) -> float:
    steps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step()
        steps += batch
    return steps / elapsed


def bench_env(num_envs: int = 256, seconds: float = 3.0, seed: int = 0) -> dict:
    """Environment steps per second of both implementations, RGB observations on.

    Returns ``{"minigrid_steps_per_s", "vector_steps_per_s", "num_envs"}``.
    """
    rng = np.random.default_rng(seed)
    env = PickUpObjectEnv()
    env.reset(seed=seed)

    def minigrid_step():
        _, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
        if terminated or truncated:
            env.reset()

    vec = PickUpVectorEnv(num_envs)
    vec.reset(seed=seed)
    actions = rng.integers(0, 7, size=(1024, num_envs))
    counter = iter(range(1 << 62))

    def vector_step():
        vec.step(actions[next(counter) % len(actions)])

    return {"minigrid_steps_per_s": round(_steps_per_second(minigrid_step, 1, seconds), 1),
            "vector_steps_per_s": round(_steps_per_second(vector_step, num_envs, seconds), 1),
            "num_envs": num_envs}
