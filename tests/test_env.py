"""The Minigrid environment: Minigrid's own battery, plus the task's rules."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence

import cerlla
from cerlla.domain.tasks import TASKS, task_by_instruction
from cerlla.env.layout import Layouts
from cerlla.env.pickup import PickUpObjectEnv


def test_registered_on_import_and_observations_have_the_right_shape():
    env = gym.make(cerlla.ENV_ID)
    obs, _ = env.reset(seed=1)
    assert obs["image"].shape == (56, 56, 3) and obs["image"].dtype == np.uint8
    assert obs["mission"] in {t.instruction for t in TASKS}
    assert env.action_space.n == 7


def test_check_env():
    check_env(PickUpObjectEnv(), skip_render_check=True)


def test_env_determinism_rollout():
    env_1, env_2 = PickUpObjectEnv(), PickUpObjectEnv()
    obs_1, _ = env_1.reset(seed=7)
    obs_2, _ = env_2.reset(seed=7)
    assert data_equivalence(obs_1, obs_2)
    env_1.action_space.seed(7)
    for _ in range(200):
        action = env_1.action_space.sample()
        step_1, step_2 = env_1.step(action), env_2.step(action)
        assert data_equivalence(step_1, step_2)
        if step_1[2] or step_1[3]:
            assert data_equivalence(env_1.reset(seed=8), env_2.reset(seed=8))


def test_pickling_keeps_the_state():
    env = PickUpObjectEnv()
    env.reset(seed=3)
    clone = pickle.loads(pickle.dumps(env))
    assert data_equivalence(env.step(1), clone.step(1))


def test_max_steps_truncates():
    env = PickUpObjectEnv(max_steps=5)
    env.reset(seed=0)
    flags = [env.step(0)[2:4] for _ in range(5)]  # turning never ends an episode
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_render_is_the_observation():
    env = PickUpObjectEnv(render_mode="rgb_array")
    obs, _ = env.reset(seed=2)
    assert np.array_equal(env.render(), obs["image"])


def one_layout(task_index, objects, agent_pos=(1, 1), agent_dir=0):
    xs = [(3, 1), (5, 5), (1, 5), (5, 1), (3, 3)]
    return Layouts(task=np.array([task_index]), objects=np.array([objects]), object_pos=np.array([xs]),
                   agent_pos=np.array([agent_pos]), agent_dir=np.array([agent_dir]))


@pytest.mark.parametrize("target, success", [(("red", "key"), True), (("blue", "key"), False)])
def test_pickup_reward_termination_and_info(target, success):
    from cerlla.domain.attributes import OBJECT_INDEX
    task = TASKS.index(task_by_instruction("pick up a red key"))
    env = PickUpObjectEnv()
    env.reset(options={"layout": one_layout(task, [OBJECT_INDEX[target]] + [OBJECT_INDEX[("grey", "box")]] * 4)})
    assert env.step(2)[1:4] == (pytest.approx(-0.1), False, False)  # (1,1) -> (2,1), facing the object at (3,1)
    _, reward, terminated, truncated, info = env.step(3)
    assert terminated and not truncated
    assert reward == pytest.approx(1.9 if success else -0.1)
    assert info["picked_object"] == target and info["success"] is success


def test_goal_object_is_drawn_from_the_goal_set():
    env = PickUpObjectEnv(task="pick up a yellow box")
    for seed in range(20):
        env.reset(seed=seed)
        placed = {(o.color, o.type) for o in env.grid.grid if o is not None and o.type != "wall"}
        assert ("yellow", "box") in placed
        assert sum(o is not None and o.type != "wall" for o in env.grid.grid) == 5


def test_unknown_task_is_a_clear_error():
    with pytest.raises(KeyError, match="cerlla tasks"):
        PickUpObjectEnv(task="pick up a unicorn")


def test_any_mission_and_goal_set_through_make_and_reset_options():
    """gymnasium.make takes any instruction with any non-empty goal set, reset options too, and
    success follows the given goals, not the paper's task list."""
    goals = [["red", "key"], ["blue", "key"]]
    env = gym.make(cerlla.ENV_ID, mission="grab a red or blue key", goals=goals)
    obs, _ = env.reset(seed=3)
    assert obs["mission"] == "grab a red or blue key"
    base = env.unwrapped
    assert base.task.goals == [("red", "key"), ("blue", "key")]
    check_env(base, skip_render_check=True)
    for seed in range(20):                                 # every room holds one of the goals
        base.reset(seed=seed)
        held = {(o.color, o.type) for o in base.grid.grid if o is not None and o.type != "wall"}
        assert held & {("red", "key"), ("blue", "key")}
    obs, _ = base.reset(seed=4, options={"mission": "anything but a ball", "goals": [
        [c, t] for c in ("red", "green", "blue", "purple", "yellow", "grey") for t in ("key", "box")]})
    assert obs["mission"] == "anything but a ball" and len(base.task.goals) == 12
    with pytest.raises(ValueError, match="unknown colour 'pink'"):
        base.reset(options={"mission": "a pink key", "goals": [["pink", "key"]]})
    with pytest.raises(ValueError, match="non-empty list"):
        gym.make(cerlla.ENV_ID, mission="nothing", goals=[])
    with pytest.raises(ValueError, match="both mission and goals"):
        PickUpObjectEnv(mission="a red key")


@pytest.mark.parametrize("action", [7, -1, 3.9, float("nan")])
def test_invalid_actions_get_minigrids_error_in_both_environments(action):
    from cerlla.env.vector import PickUpVectorEnv

    env = PickUpObjectEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Unknown action") as minigrid:
        env.step(action)
    vec = PickUpVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="Unknown action") as twin:
        vec.step(np.array([0, action]))
    assert str(twin.value).split(":")[0] == str(minigrid.value).split(":")[0]


def test_stepping_without_a_live_episode_or_with_a_wrong_batch_is_refused():
    from gymnasium.error import ResetNeeded

    from cerlla.env.vector import PickUpVectorEnv

    env = PickUpObjectEnv(task="pick up a red object")
    with pytest.raises(ResetNeeded):
        env.step(0)
    env.reset(seed=0)
    for _ in range(100):                               # turning in place: truncated at max_steps
        *_, terminated, truncated, _ = env.step(0)
    assert truncated
    with pytest.raises(ResetNeeded, match="after the episode ended"):
        env.step(0)                                    # no reward after the end
    vec = PickUpVectorEnv(3)
    with pytest.raises(ResetNeeded):
        vec.step(np.zeros(3, dtype=np.int64))
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected 3 actions .* got shape \(2,\)"):
        vec.step(np.zeros(2, dtype=np.int64))
    vec.step(np.array([3.0, 2.0, 0.0]))                # whole numbers as floats are actions, as in Minigrid
    with pytest.raises(ValueError, match="max_steps must be at least 1"):
        PickUpVectorEnv(2, max_steps=0)
    with pytest.raises(ValueError, match="max_steps must be at least 1"):
        PickUpObjectEnv(max_steps=-3)
