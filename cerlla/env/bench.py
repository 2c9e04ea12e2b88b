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


def copy_bound(num_envs: int, seconds: float) -> float:
    """Frames per second this machine can copy, ``num_envs`` 56x56x3 uint8 frames at a time
    into a preallocated buffer: the memory-bandwidth bound of any environment that hands out a
    fresh RGB observation per step (one frame written, 9,408 bytes)."""
    frames = np.random.default_rng(0).integers(0, 256, size=(num_envs, 56, 56, 3), dtype=np.uint8)
    out = np.empty_like(frames)
    return _steps_per_second(lambda: np.copyto(out, frames), num_envs, seconds)


def bench_env(num_envs: int = 256, seconds: float = 3.0, seed: int = 0) -> dict:
    """Environment steps per second of both implementations, RGB observations on, and the
    memory-bandwidth bound measured in the same run (:func:`copy_bound`), each as a ratio of it.

    Returns ``{"minigrid_steps_per_s", "vector_steps_per_s", "copy_bound_frames_per_s",
    "minigrid_of_bound", "vector_of_bound", "num_envs"}``.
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

    minigrid = _steps_per_second(minigrid_step, 1, seconds)
    vector = _steps_per_second(vector_step, num_envs, seconds)
    bound = copy_bound(num_envs, seconds)
    return {"minigrid_steps_per_s": round(minigrid, 1), "vector_steps_per_s": round(vector, 1),
            "copy_bound_frames_per_s": round(bound, 1), "minigrid_of_bound": round(minigrid / bound, 4),
            "vector_of_bound": round(vector / bound, 4), "num_envs": num_envs}
