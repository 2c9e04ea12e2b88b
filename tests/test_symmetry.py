"""The room's symmetries map states to states of equal value, checked by exact value iteration."""

import numpy as np
import pytest
import torch

from cerlla.env.symmetry import NUM_SYMMETRIES, transform_actions, transform_codes
from cerlla.env.vector import LEFT, RIGHT, PickUpVectorEnv
from cerlla.wvf.exact import CODEC, optimal_q


@pytest.fixture(scope="module")
def states():
    obs, _ = PickUpVectorEnv(6).reset(seed=1)
    codes = CODEC.encode(obs["image"])
    return codes, optimal_q(obs["image"], gamma=0.9, penalty=-2.0, sweeps=30)


@pytest.mark.parametrize("symmetry", range(NUM_SYMMETRIES))
def test_values_are_invariant(states, symmetry):
    codes, (q_min, q_max) = states
    moved = transform_codes(codes, symmetry)
    m_min, m_max = optimal_q(CODEC.decode(moved), gamma=0.9, penalty=-2.0, sweeps=30)
    same_action = transform_actions(np.arange(7), symmetry)
    assert torch.allclose(m_max[..., same_action], q_max, atol=1e-5)
    assert torch.allclose(m_min[..., same_action], q_min, atol=1e-5)


def test_mirror_swaps_turns_and_rotation_keeps_them():
    actions = np.array([LEFT, RIGHT, 2, 3])
    assert transform_actions(actions, 1).tolist() == actions.tolist()
    assert transform_actions(actions, 4).tolist() == [RIGHT, LEFT, 2, 3]


def test_four_quarter_turns_are_the_identity(states):
    codes = states[0]
    turned = codes
    for _ in range(4):
        turned = transform_codes(turned, 1)
    assert np.array_equal(turned, codes)
    assert not np.array_equal(transform_codes(codes, 1), codes)


@pytest.mark.parametrize("symmetry", range(NUM_SYMMETRIES))
def test_directions_transform_like_the_agent_in_the_codes(states, symmetry):
    from cerlla.env.render import AGENT_CODE
    from cerlla.env.symmetry import transform_directions

    codes = states[0]
    moved = transform_codes(codes, symmetry)
    assert np.array_equal(transform_directions(codes[codes >= AGENT_CODE] - AGENT_CODE, symmetry),
                          moved[moved >= AGENT_CODE] - AGENT_CODE)
