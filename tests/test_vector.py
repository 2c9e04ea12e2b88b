"""The batched twin equals the Minigrid environment, frame for frame."""

import numpy as np
import pytest

from cerlla.domain.tasks import TASKS
from cerlla.env.pickup import PickUpObjectEnv
from cerlla.env.vector import PickUpVectorEnv

ACTION_PROBS = np.array([0.15, 0.15, 0.4, 0.2, 0.025, 0.05, 0.025])  # favour moves and pickups


def replay_against_minigrid(num_envs, steps, seed, pinned=None, probs=ACTION_PROBS, options=None):
    """Step the twin with auto-reset; a Minigrid env per slot replays every episode's layout."""
    vec = PickUpVectorEnv(num_envs)
    obs, _ = vec.reset(seed=seed, options=options or (None if pinned is None else {"task": pinned}))
    refs = [PickUpObjectEnv(tasks=vec.tasks) for _ in range(num_envs)]
    for i, ref in enumerate(refs):
        ref_obs, _ = ref.reset(options={"layout": vec.layouts[i]})
        assert np.array_equal(ref_obs["image"], obs["image"][i])
        assert ref_obs["mission"] == obs["mission"][i]
    rng = np.random.default_rng(seed)
    compared, pickups, successes = 0, 0, 0
    for _ in range(steps):
        actions = rng.choice(7, size=num_envs, p=probs)
        obs, rewards, terminated, truncated, info = vec.step(actions)
        for i, ref in enumerate(refs):
            ref_obs, ref_reward, ref_term, ref_trunc, ref_info = ref.step(int(actions[i]))
            last = info["final_obs"]["image"][i] if terminated[i] or truncated[i] else obs["image"][i]
            assert np.array_equal(ref_obs["image"], last), f"frame differs in env {i}"
            assert ref_obs["direction"] == (info["final_obs"] if "final_obs" in info else obs)["direction"][i]
            assert ref_reward == rewards[i]
            assert (ref_term, ref_trunc) == (terminated[i], truncated[i])
            assert ref_info["picked"] == info["picked"][i] and ref_info["success"] == info["success"][i]
            compared += 1
            pickups += ref_term
            successes += ref_info["success"]
            if ref_term or ref_trunc:
                ref_obs, _ = ref.reset(options={"layout": vec.layouts[i]})
                assert np.array_equal(ref_obs["image"], obs["image"][i])
    return compared, pickups, successes


@pytest.mark.slow
def test_every_task_frame_for_frame():
    compared, pickups, successes = replay_against_minigrid(len(TASKS), 30, seed=0, pinned=np.arange(len(TASKS)))
    assert compared == 162 * 30
    assert pickups > 100 and 0 < successes < pickups  # both right and wrong pickups were compared


@pytest.mark.slow
def test_any_goal_set_frame_for_frame():
    """Slots pinned by reset options to instructions and goal sets outside the paper's 162 (the
    extended family's) step exactly as Minigrid does with the same tasks."""
    from cerlla.domain.extended import generate

    tasks = [g.task for g in generate()][::12][:64]
    options = {"mission": [t.instruction for t in tasks], "goals": [[list(g) for g in t.goals] for t in tasks]}
    compared, pickups, successes = replay_against_minigrid(len(tasks), 30, seed=1, options=options)
    assert compared == len(tasks) * 30
    assert pickups > 30 and 0 < successes < pickups


def test_autoreset_and_truncation_frame_for_frame():
    # Without pickups every episode runs to max_steps=100: two truncations per slot, toggles included.
    no_pickup = np.array([0.2, 0.2, 0.4, 0.0, 0.05, 0.1, 0.05])
    compared, pickups, _ = replay_against_minigrid(8, 210, seed=1, probs=no_pickup)
    assert compared == 8 * 210 and pickups == 0
    mixed, pickups, _ = replay_against_minigrid(8, 150, seed=2)
    assert pickups > 0


def test_pinned_tasks_survive_autoreset():
    vec = PickUpVectorEnv(4)
    vec.reset(seed=0, options={"task": [5, 6, 7, 8]})
    for _ in range(150):
        vec.step(np.full(4, 3))
    assert list(vec.task) == [5, 6, 7, 8]


def test_same_seed_same_rollout():
    a, b = PickUpVectorEnv(16), PickUpVectorEnv(16)
    oa, _ = a.reset(seed=4)
    ob, _ = b.reset(seed=4)
    assert np.array_equal(oa["image"], ob["image"])
    rng = np.random.default_rng(0)
    for _ in range(120):
        act = rng.integers(0, 7, 16)
        ra, rb = a.step(act), b.step(act)
        assert np.array_equal(ra[0]["image"], rb[0]["image"]) and np.array_equal(ra[1], rb[1])


def test_observation_space_contains_observations():
    vec = PickUpVectorEnv(3)
    obs, _ = vec.reset(seed=0)
    assert vec.observation_space["image"].contains(obs["image"])
    assert obs["image"].shape == (3, 56, 56, 3)


def test_bad_actions_and_options_are_clear_errors():
    vec = PickUpVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="Unknown action: 9"):
        vec.step([0, 9])
    with pytest.raises(ValueError, match="task indices"):
        vec.reset(options={"task": [0, 500]})
