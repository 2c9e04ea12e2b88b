"""The batched twin equals the Minigrid environment, frame for frame."""

import numpy as np
import pytest

from cerlla.domain.tasks import TASKS
from cerlla.env.pickup import PickUpObjectEnv
from cerlla.env.render import FrameCodec
from cerlla.env.vector import PickUpVectorEnv

ACTION_PROBS = np.array([0.15, 0.15, 0.4, 0.2, 0.025, 0.05, 0.025])  # favour moves and pickups


def replay_against_minigrid(num_envs, steps, seed, pinned=None, probs=ACTION_PROBS, options=None,
                            obs_mode="rgb", copy=True):
    """Step the twin with auto-reset; a Minigrid env per slot replays every episode's layout.
    In symbolic mode the twin's cell codes are compared with the codes of Minigrid's frames."""
    vec = PickUpVectorEnv(num_envs, obs_mode=obs_mode, copy=copy)
    key = "image" if obs_mode == "rgb" else "codes"
    codec = FrameCodec()

    def seen(ref_obs):
        return ref_obs["image"] if obs_mode == "rgb" else codec.encode(ref_obs["image"][None])[0]

    obs, _ = vec.reset(seed=seed, options=options or (None if pinned is None else {"task": pinned}))
    refs = [PickUpObjectEnv(tasks=vec.tasks) for _ in range(num_envs)]
    for i, ref in enumerate(refs):
        ref_obs, _ = ref.reset(options={"layout": vec.layouts[i]})
        assert np.array_equal(seen(ref_obs), obs[key][i])
        assert ref_obs["mission"] == obs["mission"][i]
    rng = np.random.default_rng(seed)
    compared, pickups, successes = 0, 0, 0
    for _ in range(steps):
        actions = rng.choice(7, size=num_envs, p=probs)
        obs, rewards, terminated, truncated, info = vec.step(actions)
        for i, ref in enumerate(refs):
            ref_obs, ref_reward, ref_term, ref_trunc, ref_info = ref.step(int(actions[i]))
            last = info["final_obs"][key][i] if terminated[i] or truncated[i] else obs[key][i]
            assert np.array_equal(seen(ref_obs), last), f"frame differs in env {i}"
            assert ref_obs["direction"] == (info["final_obs"] if "final_obs" in info else obs)["direction"][i]
            assert ref_reward == rewards[i]
            assert (ref_term, ref_trunc) == (terminated[i], truncated[i])
            assert ref_info["picked"] == info["picked"][i] and ref_info["success"] == info["success"][i]
            compared += 1
            pickups += ref_term
            successes += ref_info["success"]
            if ref_term or ref_trunc:
                ref_obs, _ = ref.reset(options={"layout": vec.layouts[i]})
                assert np.array_equal(seen(ref_obs), obs[key][i])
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


@pytest.mark.parametrize("obs_mode, copy", [("symbolic", True), ("rgb", False), ("symbolic", False)])
def test_symbolic_mode_and_own_buffers_step_as_minigrid(obs_mode, copy):
    """Symbolic observations are the codes of Minigrid's frames; ``copy=False`` hands out the
    env's buffers, which hold the same values as the copies until the next step."""
    compared, pickups, successes = replay_against_minigrid(8, 150, seed=3, obs_mode=obs_mode, copy=copy)
    assert compared == 8 * 150 and pickups > 0


def test_symbolic_and_rgb_twins_agree_and_render_alike():
    rgb, symbolic = PickUpVectorEnv(32), PickUpVectorEnv(32, obs_mode="symbolic")
    a, _ = rgb.reset(seed=5)
    b, _ = symbolic.reset(seed=5)
    assert "image" not in b and symbolic.observation_space["codes"].contains(b["codes"])
    rng = np.random.default_rng(5)
    for _ in range(120):
        act = rng.choice(7, size=32, p=ACTION_PROBS)
        (a, ra, *_), (b, rb, *_) = rgb.step(act), symbolic.step(act)
        assert np.array_equal(FrameCodec().encode(a["image"]), b["codes"]) and np.array_equal(ra, rb)
    assert np.array_equal(rgb.render(), symbolic.render())


def test_state_dict_restores_frames_and_codes():
    vec = PickUpVectorEnv(6)
    vec.reset(seed=2)
    rng = np.random.default_rng(2)
    for _ in range(40):
        vec.step(rng.integers(0, 7, 6))
    arrays, extra = vec.state_dict()
    again = PickUpVectorEnv(6)
    again.load_state_dict(arrays, extra)
    assert np.array_equal(again.image, vec.image) and np.array_equal(again.codes, vec.codes)
    act = rng.integers(0, 7, 6)
    assert np.array_equal(again.step(act)[0]["image"], vec.step(act)[0]["image"])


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
    with pytest.raises(ValueError, match="obs_mode must be one of rgb, symbolic"):
        PickUpVectorEnv(2, obs_mode="pixels")


def test_layouts_are_the_inverse_cdf_goal_and_the_lowest_drawn_cells():
    """``sample_layouts`` against a plain NumPy reading of the same draws: the goal by inverse
    CDF over the task's goal set, the objects then the agent on the free cells in order of
    their draws, distinct cells every time."""
    from cerlla.env.layout import goal_cumulative, sample_layouts
    from cerlla.env.pickup import goal_table

    cumulative = goal_cumulative(goal_table(TASKS))
    for seed in range(5):
        task = np.random.default_rng(seed).integers(len(TASKS), size=300)
        got = sample_layouts(np.random.default_rng(seed), task, cumulative)
        rng = np.random.default_rng(seed)
        goal = (rng.random((300, 1)) > cumulative[task]).sum(axis=1).clip(max=17)
        distractors = rng.integers(0, 18, size=(300, 4))
        cells = rng.random((300, 25)).argsort(axis=1)[:, :6]
        xy = np.stack([cells % 5 + 1, cells // 5 + 1], axis=-1)
        assert np.array_equal(got.objects, np.concatenate([goal[:, None], distractors], axis=1))
        assert np.array_equal(got.object_pos, xy[:, :5]) and np.array_equal(got.agent_pos, xy[:, 5])
        assert np.array_equal(got.agent_dir, rng.integers(0, 4, size=300))
        assert goal_table(TASKS)[task, got.objects[:, 0]].all()          # the goal is in the task's set
        placed = np.concatenate([got.object_pos, got.agent_pos[:, None]], axis=1)   # (300, 6, 2)
        assert all(len({tuple(cell) for cell in room}) == 6 for room in placed)


@pytest.mark.parametrize("obs_mode", ["rgb", "symbolic"])
def test_a_bad_action_steps_no_room(obs_mode):
    """The range check comes before any room moves: a batch with one unknown action changes nothing."""
    vec = PickUpVectorEnv(4, obs_mode=obs_mode)
    vec.reset(seed=1)
    before = {name: getattr(vec, name).copy() for name in ("grid", "codes", "image", "agent_pos", "agent_dir",
                                                           "step_count")}
    for bad in ([2, 2, 7, 2], np.array([2, 2, 2, -1]), np.array([3, 3, 3, 200], dtype=np.uint8)):
        with pytest.raises(ValueError, match="Unknown action"):
            vec.step(bad)
        for name, array in before.items():
            assert np.array_equal(getattr(vec, name), array), name


def test_own_buffers_are_reused_fresh_arrays_are_not():
    """``copy=False`` hands out the same reward buffer every step; ``copy=True`` a new one."""
    for copy in (False, True):
        vec = PickUpVectorEnv(3, obs_mode="symbolic", copy=copy)
        vec.reset(seed=0)
        first = vec.step([2, 2, 2])[1]
        second = vec.step([2, 2, 2])[1]
        assert (first is second) == (not copy)
