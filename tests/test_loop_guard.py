"""The loop guard: greedy acting that leaves cycles, and changes nothing else."""

import numpy as np
import torch

from cerlla.domain.expression import Var
from cerlla.domain.tasks import TASKS
from cerlla.env.loop_guard import LoopGuard, frame_hashes
from cerlla.env.vector import PICKUP, PickUpVectorEnv
from cerlla.wvf.compose import action_values, compose


def play(values, task, episodes: int, seed: int, enabled: bool):
    """One episode per env slot; returns ``(won, steps, pairs)``: per episode, whether it
    was won, its length, and the (frame hash, action) pairs it went through."""
    vec = PickUpVectorEnv(episodes, tasks=[task])
    obs, _ = vec.reset(seed=seed)
    guard = LoopGuard(episodes, enabled=enabled)
    running = np.ones(episodes, dtype=bool)
    won, steps = np.zeros(episodes, dtype=bool), np.zeros(episodes, dtype=int)
    pairs = [[] for _ in range(episodes)]
    actions = np.zeros(episodes, dtype=np.int64)
    while running.any():
        envs = np.flatnonzero(running)
        frames = obs["image"][envs]
        actions[envs] = guard.act(envs, frames, values(frames))
        for env, h, a in zip(envs, frame_hashes(frames), actions[envs]):
            pairs[env].append((int(h), int(a)))
        obs, _, terminated, truncated, info = vec.step(actions)
        steps[envs] += 1
        ended = running & (terminated | truncated)
        won[ended] = info["success"][ended]
        running &= ~ended
    return won, steps, pairs


def test_frame_hashes_tell_frames_apart_and_match_equal_ones():
    vec = PickUpVectorEnv(64)
    frames = vec.reset(seed=0)[0]["image"]
    hashes = frame_hashes(frames)
    assert len(set(hashes.tolist())) == len(np.unique(frames.reshape(64, -1), axis=0))
    assert np.array_equal(frame_hashes(frames[::-1].copy()), hashes[::-1])


def test_a_policy_stuck_turning_left_times_out_plainly_and_escapes_with_the_guard():
    task = TASKS[0]
    prefer_left = lambda frames: torch.arange(7, 0, -1, dtype=torch.float32).expand(len(frames), 7)  # noqa: E731
    _, plain_steps, plain_pairs = play(prefer_left, task, 32, seed=1, enabled=False)
    assert (plain_steps == 100).all()                      # it turns in place until the step limit
    _, _, pairs = play(prefer_left, task, 32, seed=1, enabled=True)
    frames_met = [len({frame for frame, _ in episode}) for episode in pairs]
    assert min(frames_met) > max(len({frame for frame, _ in e}) for e in plain_pairs)   # it leaves the cycle
    for episode in pairs:                                  # in a frame met before, a move tried fewest times there
        taken: dict[int, list] = {}
        for frame, action in episode:
            if frame in taken:
                counts = [taken[frame].count(a) for a in range(7) if a != PICKUP]
                assert action != PICKUP and taken[frame].count(action) == min(counts)
            taken.setdefault(frame, []).append(action)


def test_an_escape_never_picks_up():
    """Values that rank picking up second: plain greedy turns left for ever; the guard's escapes
    are the moves, so a pickup comes only as the greedy action of a frame met for the first
    time (here: never, left is greedy everywhere)."""
    task = TASKS[0]
    ranks = torch.tensor([7.0, 5, 4, 6, 3, 2, 1])           # left, then pickup, then right, forward
    _, _, pairs = play(lambda frames: ranks.expand(len(frames), 7), task, 32, seed=1, enabled=True)
    assert not any(action == PICKUP for episode in pairs for _, action in episode)
    assert any(action == 1 for episode in pairs for _, action in episode)       # right: an escape


def test_guarded_and_plain_greedy_play_every_episode_plain_wins_identically():
    from cerlla.wvf.checkpoint import load_wvf

    wvf = load_wvf()
    task = next(t for t in TASKS if t.expression == "blue")

    def values(frames):
        q_min, q_max = wvf.q_values(frames)
        return action_values(compose(Var("blue"), q_min, q_max))

    plain_won, plain_steps, plain_pairs = play(values, task, 300, seed=0, enabled=False)
    won, steps, pairs = play(values, task, 300, seed=0, enabled=True)
    assert won[plain_won].all() and np.array_equal(steps[plain_won], plain_steps[plain_won])
    assert all(pairs[i] == plain_pairs[i] for i in np.flatnonzero(plain_won))
    assert won.sum() > plain_won.sum()                     # the shipped WVFs do cycle in a few layouts
    assert steps.sum() < plain_steps.sum()
