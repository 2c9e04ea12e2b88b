"""Agents: one interface; each agent acts as the evaluation that scores it does."""

import gymnasium as gym
import numpy as np
import pytest

import cerlla
from cerlla.agents import BaselineAgent, ComposedWVFAgent, oracle_agent, run_agent
from cerlla.domain.expression import parse
from cerlla.domain.tasks import task_by_instruction
from cerlla.steps import StepCounter
from cerlla.wvf.checkpoint import load_wvf
from cerlla.wvf.evaluate import rollout_success

INSTRUCTIONS = ("pick up a red key", "pick up a box that is not yellow", "pick up an object that is not grey or not a box")


@pytest.fixture(scope="module")
def wvf():
    return load_wvf()


@pytest.mark.parametrize("loop_guard", [True, False])
def test_the_oracle_agent_scores_what_the_oracle_evaluation_scores(wvf, loop_guard):
    tasks = [task_by_instruction(i) for i in INSTRUCTIONS]
    acted = run_agent(oracle_agent(wvf, loop_guard=loop_guard), tasks, episodes=20, seed=3)
    scored = rollout_success(wvf.q_values, tasks, [t.tree for t in tasks], 20, 3, StepCounter(), loop_guard=loop_guard)
    assert acted.tolist() == scored.tolist() and acted.min() >= 0.8


def test_an_agent_over_the_symbols_acts_as_the_oracle_when_its_expressions_mean_the_same(wvf):
    to_symbol = {a: s for s, a in wvf.symbol_map.items()}                 # evaluation only
    task = task_by_instruction("pick up a box that is not yellow")
    agent = ComposedWVFAgent(wvf, lambda instruction: parse(f"~{to_symbol['yellow']} & {to_symbol['box']}"))
    assert run_agent(agent, [task], 20, 5).tolist() == run_agent(oracle_agent(wvf), [task], 20, 5).tolist()
    lost = ComposedWVFAgent(wvf, lambda instruction: None)                # no expression: no preference
    assert run_agent(lost, [task], 5, 5).tolist() == [0.0]


def test_an_agent_acts_in_the_gymnasium_env_and_refuses_what_it_cannot_do(wvf):
    env = gym.make(cerlla.ENV_ID, mission="fetch a red or blue key", goals=[["red", "key"], ["blue", "key"]])
    agent = ComposedWVFAgent(wvf, lambda instruction: parse("(red | blue) & key"))
    obs, _ = env.reset(seed=0)
    agent.reset(1)
    done = False
    while not done:
        action = agent.act(obs["image"][None], [obs["mission"]])
        obs, _, terminated, truncated, info = env.step(int(action[0]))
        done = terminated or truncated
    assert info["success"] and info["picked_object"][1] == "key"
    with pytest.raises(ValueError, match="knows no task 'fetch a red or blue key'"):
        oracle_agent(wvf).act(obs["image"][None], ["fetch a red or blue key"])
    with pytest.raises(ValueError, match="call reset"):
        agent.act(obs["image"][None], [obs["mission"]], np.array([3]))


def test_the_baseline_agent_scores_what_its_trainer_scores(tmp_path):
    from cerlla.baseline.train import BaselineConfig, BaselineTrainer

    trainer = BaselineTrainer(BaselineConfig(encoder="gru", channels=8, num_envs=8, out=str(tmp_path), seed=1,
                                             eval_episodes=10))
    tasks = [task_by_instruction(i) for i in INSTRUCTIONS]
    assert run_agent(BaselineAgent(trainer), tasks, 10, 4).tolist() == trainer.success(tasks, 4).tolist()
    with pytest.raises(ValueError, match="knows no 'grab a key'"):
        BaselineAgent(trainer).act(np.zeros((1, 56, 56, 3), dtype=np.uint8), ["grab a key"])


@pytest.mark.slow
def test_a_baseline_run_loads_as_the_agent_its_training_left(tmp_path):
    """``baseline_agent(run_dir)``: the run's last checkpoint acts as the trainer that wrote it,
    with the run's own settings; the caller's torch random state is untouched; a folder with no
    checkpoint is named."""
    from dataclasses import replace

    import torch

    from cerlla.agents import baseline_agent
    from cerlla.baseline.train import BaselineConfig, BaselineTrainer

    trainer = BaselineTrainer(BaselineConfig(encoder="gru", channels=8, num_envs=8, out=str(tmp_path / "run"), seed=1,
                                             steps=64, learning_starts=16, batch_size=8, buffer_size=256,
                                             eval_every=64, checkpoint_every=64, eval_episodes=2))
    trainer.run(progress=lambda line: None)
    tasks = [task_by_instruction(i) for i in INSTRUCTIONS]
    before = torch.get_rng_state()
    loaded = baseline_agent(tmp_path / "run")
    assert torch.equal(torch.get_rng_state(), before)
    assert loaded.trainer.cfg.channels == 8 and loaded.trainer.updates == trainer.updates > 0
    weights, trained = loaded.trainer.online.state_dict(), trainer.online.state_dict()
    assert all(torch.equal(weights[k], trained[k]) for k in trained)
    untrained = BaselineTrainer(replace(trainer.cfg, out=str(tmp_path / "fresh"))).online.state_dict()
    assert not all(torch.equal(untrained[k], trained[k]) for k in trained)    # the check would see a load missed
    assert run_agent(loaded, tasks, 10, 4).tolist() == run_agent(BaselineAgent(trainer), tasks, 10, 4).tolist()
    with pytest.raises(FileNotFoundError, match="holds no baseline checkpoint"):
        baseline_agent(tmp_path)
