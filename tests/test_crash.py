"""Crash safety of the four long commands: SIGKILL at named moments (during rollouts, during
fine-tuning, halfway through an append, during each kind of save), then ``--resume``; the
checks are :func:`tests.crash.check_lives` (nothing verified lost, the step counter continues
exactly, the result equals an uninterrupted run's where the process is deterministic)."""

import pytest

from tests.crash import campaign, run_life

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """Uninterrupted runs of the deterministic commands, made once: ``{command: run directory}``."""
    made = {}

    def run(command):
        if command not in made:
            out = tmp_path_factory.mktemp(command) / "straight"
            life = run_life(command, out, resume=False)
            assert life.returncode == 0, life.output[-2000:]
            made[command] = out
        return made[command]

    return run


@pytest.mark.parametrize("command, kills", [
    ("pretrain", ["atomic-save:4", "atomic-write:1"]),   # between a checkpoint's WVF and its state; in the log's rewrite
    ("train-baseline", ["atomic-save:2"]),               # during the second checkpoint's write
    ("experiment", [6.0]),                               # the experiment and its trial, mid-trial
])
def test_a_killed_trainer_resumes_to_the_uninterrupted_result(tmp_path, straight, command, kills):
    lives, problems = campaign(command, tmp_path, kills, straight(command))
    assert problems == []
    assert [life.killed_at for life in lives] == [str(k) if isinstance(k, str) else f"{k:.1f} s" for k in kills] + [None]


def test_a_killed_learning_run_keeps_every_verified_example_and_its_steps(tmp_path):
    kills = ["rollouts:2", "append:2", "fine-tuning:1", "parser-save:1", "atomic-write:2"]   # rollouts first: goal
    lives, problems = campaign("learn", tmp_path, kills)                                   # verification ends soon
    assert problems == []
    assert "a torn last line (an append cut short) was dropped" in lives[2].output
    assert lives[-1].returncode == 0 and len(lives[-1].record["examples"]) == 5
