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
    """Environment steps per second on random actions: Minigrid's own env, and the batched twin
    handing out fresh RGB frames (``vector``), its own RGB buffers (``vector_view``, ``copy=False``)
    and cell codes (``symbolic``, ``copy=False``); with the memory-bandwidth bound measured in the
    same run (:func:`copy_bound`) and each rate as a ratio of it.

    Returns ``{"minigrid_steps_per_s", "vector_steps_per_s", "vector_view_steps_per_s",
    "symbolic_steps_per_s", "copy_bound_frames_per_s", "<each>_of_bound", "num_envs"}``.
    """
    rng = np.random.default_rng(seed)
    env = PickUpObjectEnv()
    env.reset(seed=seed)

    def minigrid_step():
        _, _, terminated, truncated, _ = env.step(int(rng.integers(7)))
        if terminated or truncated:
            env.reset()

    actions = rng.integers(0, 7, size=(1024, num_envs))

    def vector_rate(**kwargs) -> float:
        vec = PickUpVectorEnv(num_envs, **kwargs)
        vec.reset(seed=seed)
        vec.step(actions[0])  # compiled kernels loaded before the clock starts
        counter = iter(range(1 << 62))
        return _steps_per_second(lambda: vec.step(actions[next(counter) % len(actions)]), num_envs, seconds)

    rates = {"minigrid": _steps_per_second(minigrid_step, 1, seconds), "vector": vector_rate(),
             "vector_view": vector_rate(copy=False), "symbolic": vector_rate(obs_mode="symbolic", copy=False)}
    bound = copy_bound(num_envs, seconds)
    result: dict = {f"{name}_steps_per_s": round(rate, 1) for name, rate in rates.items()}
    result["copy_bound_frames_per_s"] = round(bound, 1)
    result.update({f"{name}_of_bound": round(rate / bound, 4) for name, rate in rates.items()})
    result["num_envs"] = num_envs
    return result
