"""The baseline agents: encoders, the BabyAI network, training end to end, resume."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cerlla.baseline.encoders import MPNET_DIM, GRUEncoder, MPNetEncoder, make_encoder, vocabulary
from cerlla.baseline.model import EGOCENTRIC_SIZE, BabyAIQNetwork, egocentric
from cerlla.baseline.train import LOG_FIELDS, LOG_FILE, STATE_FILE, BaselineConfig, BaselineTrainer
from cerlla.domain.tasks import TASKS
from cerlla.env.vector import PickUpVectorEnv
from cerlla.io import CheckpointError

INSTRUCTIONS = [t.instruction for t in TASKS]


def test_gru_encoder_shapes_and_word_order_matter():
    encoder = GRUEncoder(INSTRUCTIONS, dim=32)
    task = torch.tensor([0, 5, 5, 161])
    out = encoder(task)
    assert out.shape == (4, 32)
    assert torch.allclose(out[1], out[2])
    assert not torch.allclose(out[0], out[3])
    assert vocabulary(["pick up a key", "pick up a red ball"]) == {"a": 1, "ball": 2, "key": 3, "pick": 4, "red": 5, "up": 6}


@pytest.mark.slow
def test_mpnet_encoder_gives_unit_sentence_embeddings_that_know_similar_sentences():
    encoder = MPNetEncoder(INSTRUCTIONS)
    assert encoder.table.shape == (len(TASKS), MPNET_DIM)
    assert torch.allclose(encoder.table.norm(dim=1), torch.ones(len(TASKS)), atol=1e-5)
    index = {i: k for k, i in enumerate(INSTRUCTIONS)}
    red_ball, red_key, not_green = (encoder.table[index[i]] for i in (
        "pick up a red ball", "pick up a red key", "pick up an object that is not green or not a key"))
    assert red_ball @ red_key > red_ball @ not_green
    assert encoder(torch.tensor([3, 3])).shape == (2, MPNET_DIM)
    again = make_encoder("mpnet", INSTRUCTIONS, encoder.table)           # from a checkpoint: no model load
    assert torch.equal(again.table, encoder.table)
    with pytest.raises(ValueError, match="unknown encoder"):
        make_encoder("bert", INSTRUCTIONS)


@pytest.mark.slow
def test_two_trials_that_start_at_once_both_get_the_mpnet_folder_assembled_once(tmp_path):
    """Two processes assemble all-mpnet-base-v2 from its part packages into an empty cache at the
    same moment (two ``lm-baseline`` trials starting together): both get the whole folder."""
    code = ("import sys; from cerlla.baseline.encoders import mpnet_dir; "
            "sys.stdin.read(1); print(mpnet_dir())")
    env = {**os.environ, "CERLLA_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for p in procs:                                                 # both imported: release them together
        assert p.stdin is not None
        p.stdin.write("g")
        p.stdin.flush()
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err for _, err in outs]
    (first, _), (second, _) = outs
    assert first == second and (Path(first.strip()) / "config.json").is_file()
    assert len([p for p in tmp_path.iterdir() if p.is_dir()]) == 1


@pytest.mark.parametrize("encoder", ["gru", pytest.param("mpnet", marks=pytest.mark.slow)])
def test_babyai_network_gives_one_value_per_action(encoder):
    net = BabyAIQNetwork(make_encoder(encoder, INSTRUCTIONS), channels=16)
    obs, info = PickUpVectorEnv(5).reset(seed=0)
    q = net(torch.from_numpy(obs["image"]), torch.from_numpy(info["task"]))
    assert q.shape == (5, 7) and torch.isfinite(q).all()


def test_the_learners_cell_code_path_gives_the_values_of_the_pixels():
    """What the replayed update computes from cell codes equals the network on the rendered
    frames, in training and in evaluation mode (every tile kind: walls, floor, objects, agent)."""
    from cerlla.env.render import FrameCodec

    torch.manual_seed(0)
    net = BabyAIQNetwork(make_encoder("gru", INSTRUCTIONS), channels=16)
    obs, info = PickUpVectorEnv(64).reset(seed=3)
    frames, task = torch.from_numpy(obs["image"]), torch.from_numpy(info["task"])
    codes = torch.from_numpy(FrameCodec().encode(obs["image"]))
    assert len(codes.unique()) > 10
    for mode in (net.train, net.eval):
        mode()
        assert torch.allclose(net.from_codes(codes, net.encoder(task)), net(frames, task), atol=1e-5)


def test_the_egocentric_view_puts_the_agent_in_the_centre_facing_up():
    from cerlla.env.render import AGENT_CODE, EMPTY, OBJECT_CODE, WALL, FrameCodec

    room = torch.full((1, 7, 7), EMPTY)
    room[0, 0, :] = room[0, -1, :] = room[0, :, 0] = room[0, :, -1] = WALL
    room[0, 3, 2] = AGENT_CODE + 0                       # x 2, y 3, facing right (+x)
    room[0, 3, 4] = OBJECT_CODE + 5                      # two cells ahead
    room[0, 4, 2] = OBJECT_CODE + 7                      # one cell to its right (+y when facing +x)
    view = egocentric(room)[0]
    assert view.shape == (EGOCENTRIC_SIZE, EGOCENTRIC_SIZE) == (9, 9)
    assert view[4, 4] == AGENT_CODE + 3 and view[2, 4] == OBJECT_CODE + 5 and view[4, 5] == OBJECT_CODE + 7
    assert view[5, 4] == EMPTY and view[6, 4] == WALL and (view[7:] == WALL).all()    # behind: x 1, then walls
    assert view[4, 3] == view[4, 2] == EMPTY and view[4, 1] == WALL                  # left: y 2, 1, the wall
    for turns in (1, 2, 3):                              # turning the room turns the agent: the same view
        turned = torch.rot90(room, turns, dims=(1, 2)).clone()
        at = turned >= AGENT_CODE
        turned[at] = AGENT_CODE + (0 - turns) % 4        # rot90 is counter-clockwise on screen
        assert torch.equal(egocentric(turned)[0], view)
    with pytest.raises(ValueError, match="frame 1 of the batch shows no agent"):
        egocentric(torch.stack([room[0], torch.full((7, 7), EMPTY)]))
    obs, _ = PickUpVectorEnv(32).reset(seed=1)           # real rooms: every tile inside the walls is seen
    codes = torch.from_numpy(FrameCodec().encode(obs["image"]))
    views = egocentric(codes)
    assert (views[:, 4, 4] >= AGENT_CODE).all()
    for room_codes, seen in zip(codes, views):
        inner = room_codes[1:-1, 1:-1]
        objects_and_floor = seen[(seen != WALL) & (seen < AGENT_CODE)]
        assert sorted(inner[inner < AGENT_CODE].tolist()) == sorted(objects_and_floor.tolist())


def tiny(out, steps, encoder="gru", tasks="all", resume=False, view="room"):
    return BaselineConfig(encoder=encoder, tasks=tasks, steps=steps, out=str(out), view=view, channels=8, num_envs=8,
                          steps_per_update=8, batch_size=16, buffer_size=2_000, learning_starts=64,
                          eval_every=10**9, checkpoint_every=128, eval_episodes=1, resume=resume)


@pytest.mark.slow
@pytest.mark.parametrize("view", ["room", "egocentric"])
def test_training_runs_end_to_end_and_resume_continues_exactly(tmp_path, view):
    straight = BaselineTrainer(tiny(tmp_path / "a", 256, view=view))
    summary = straight.run(progress=lambda _: None)
    assert summary["env_steps"] == 256 and 0.0 <= summary["train_mean"] <= 1.0
    BaselineTrainer(tiny(tmp_path / "b", 128, view=view)).run(progress=lambda _: None)
    log = tmp_path / "b" / LOG_FILE
    log.write_text(log.read_text() + log.read_text().splitlines()[-1].replace("128,", "256,", 1) + "\n")
    # ^ as if a longer run had logged its 256-step evaluation and been killed before checkpointing it
    other = "room" if view == "egocentric" else "egocentric"
    with pytest.raises(CheckpointError, match="view"):
        BaselineTrainer(tiny(tmp_path / "b", 256, resume=True, view=other)).run(progress=lambda _: None)
    resumed = BaselineTrainer(tiny(tmp_path / "b", 256, resume=True, view=view))
    resumed.run(progress=lambda _: None)
    assert resumed.counter["train"] == 256 and resumed.updates == straight.updates
    for (name, p), q in zip(straight.online.state_dict().items(), resumed.online.state_dict().values()):
        assert torch.equal(p, q), name
    assert (tmp_path / "b" / STATE_FILE).exists() and (tmp_path / "b" / "curve.png").exists()
    assert len((tmp_path / "b" / LOG_FILE).read_text().splitlines()) == 3         # header, 128, 256


@pytest.mark.slow
def test_progress_shows_between_evaluations_every_progress_every_seconds(tmp_path):
    cfg = tiny(tmp_path / "a", 128)
    cfg.eval_every, cfg.progress_every = 64, 0.0              # a line after every batched step
    lines = []
    BaselineTrainer(cfg).run(progress=lines.append)
    between = [line for line in lines if "last evaluation" in line]
    assert lines[0].startswith(f"started {cfg.out}: 128 steps, 8 rooms")  # at once, before any step
    assert len(lines) == 1 + 128 // 8 and len(between) == 128 // 8 - 2  # 8 envs; evaluations at 64, 128
    assert between[0].startswith("steps 8/128 ") and "last evaluation: not evaluated yet" in between[0]
    assert "last evaluation: success" in between[-1] and "ETA" in between[-1] and "steps/s" in between[-1]
    logged = (tmp_path / "a" / LOG_FILE).read_text().splitlines()[-1].split(",")   # the 128-step evaluation
    longer = tiny(tmp_path / "a", 192, resume=True)
    longer.eval_every, longer.progress_every = 64, 0.0
    resumed: list[str] = []
    BaselineTrainer(longer).run(progress=resumed.append)     # the line before its first evaluation: the log's last
    success = float(logged[LOG_FIELDS.index("train_mean")])
    assert f"last evaluation: success {success:.1%} at 128 steps" in next(x for x in resumed if "last evaluation" in x)
    quiet, cfg = [], tiny(tmp_path / "b", 128)
    cfg.progress_every = 3600.0                                   # none between: the last step's line only
    BaselineTrainer(cfg).run(progress=quiet.append)
    assert len(quiet) == 2 and quiet[1].startswith("steps 128/128 ") and "last evaluation" not in quiet[1]


@pytest.mark.slow
def test_a_run_saved_before_a_setting_existed_resumes_with_that_settings_default(tmp_path):
    import json

    from cerlla.io import atomic_save, read_safetensors

    BaselineTrainer(tiny(tmp_path, 128)).run(progress=lambda _: None)
    tensors, meta = read_safetensors(tmp_path / STATE_FILE)
    saved = json.loads(meta["config"])
    del saved["view"], saved["task_ids"]                 # as a checkpoint of the code before them
    atomic_save(tensors, tmp_path / STATE_FILE, {**meta, "config": json.dumps(saved)})
    with pytest.raises(CheckpointError, match="view"):
        BaselineTrainer(tiny(tmp_path, 256, resume=True, view="egocentric")).run(progress=lambda _: None)
    resumed = BaselineTrainer(tiny(tmp_path, 256, resume=True))
    resumed.run(progress=lambda _: None)
    assert resumed.counter["train"] == 256


@pytest.mark.slow
def test_held_out_run_trains_on_one_half_and_evaluates_both(tmp_path):
    trainer = BaselineTrainer(tiny(tmp_path, 128, encoder="mpnet", tasks="half"))
    trained = {TASKS[i].instruction for i in np.unique(trainer.task)}
    assert trained <= {t.instruction for t in trainer.train_tasks}
    summary = trainer.run(progress=lambda _: None)
    assert set(summary) >= {"train_mean", "held_out_mean"}
    cfg = tiny(tmp_path, 256, encoder="gru", tasks="half", resume=True)
    with pytest.raises(CheckpointError, match="encoder"):
        BaselineTrainer(cfg).run(progress=lambda _: None)


@pytest.mark.slow
def test_a_run_on_listed_tasks_trains_and_evaluates_on_those_alone(tmp_path):
    cfg = tiny(tmp_path, 128)
    cfg.task_ids = "150,0"
    trainer = BaselineTrainer(cfg)
    assert trainer.train_tasks == [TASKS[150], TASKS[0]] and trainer.held_out == []
    assert set(np.unique(trainer.task)) <= {150, 0}
    summary = trainer.run(progress=lambda _: None)
    assert set(trainer.last_eval["train"]["success"]) == {TASKS[150].instruction, TASKS[0].instruction}
    assert "held_out_mean" not in summary
    resumed = tiny(tmp_path, 256, resume=True)
    resumed.task_ids = "150"
    with pytest.raises(CheckpointError, match="task_ids"):
        BaselineTrainer(resumed).run(progress=lambda _: None)


@pytest.mark.slow
def test_a_run_on_a_relative_task_file_records_it_absolute_and_is_read_from_any_directory(tmp_path, monkeypatch):
    """``--family mine.json`` is recorded as the file's absolute path, so ``baseline_agent`` loads the
    run from another directory with its own tasks; a checkpoint that recorded it relative (before
    2026-12-25) still resumes from the directory it was started in; moved with its task file, the
    run loads and resumes there."""
    import json

    from cerlla.agents import baseline_agent
    from cerlla.io import atomic_save, read_safetensors

    mine = [{"instruction": "fetch a crimson key", "goals": [["red", "key"]]},
            {"instruction": "grab anything that is not a ball", "expression": "~ball"}]
    (tmp_path / "mine.json").write_text(json.dumps(mine))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path)
    cfg = tiny("run", 128)
    cfg.family = "mine.json"
    BaselineTrainer(cfg).run(progress=lambda _: None)
    tensors, meta = read_safetensors(tmp_path / "run" / STATE_FILE)
    saved = json.loads(meta["config"])
    assert saved["family"] == str(tmp_path / "mine.json")
    atomic_save(tensors, tmp_path / "run" / STATE_FILE, {**meta, "config": json.dumps({**saved, "family": "mine.json"})})
    longer = tiny("run", 256, resume=True)
    longer.family = "mine.json"
    resumed = BaselineTrainer(longer)
    resumed.run(progress=lambda _: None)
    assert resumed.counter["train"] == 256
    monkeypatch.chdir(tmp_path / "elsewhere")
    agent = baseline_agent(tmp_path / "run")
    assert [t.instruction for t in agent.trainer.train_tasks] == [entry["instruction"] for entry in mine]
    moved = tmp_path / "moved"                         # the run and its task file moved together
    shutil.copytree(tmp_path / "run", moved / "run")
    shutil.move(tmp_path / "mine.json", moved / "mine.json")
    agent = baseline_agent(moved / "run")
    assert [t.instruction for t in agent.trainer.train_tasks] == [entry["instruction"] for entry in mine]
    monkeypatch.chdir(moved)
    again = tiny("run", 384, resume=True)
    again.family = "mine.json"
    trainer = BaselineTrainer(again)
    trainer.run(progress=lambda _: None)
    assert trainer.counter["train"] == 384


@pytest.mark.slow
def test_a_short_run_learns_measurably(tmp_path):
    """The TD loss on a fixed replay batch falls with training (the agent fits its targets)."""
    trainer = BaselineTrainer(tiny(tmp_path, 10**9))
    for _ in range(40):
        trainer.collect()
    rng_state = trainer.rng.bit_generator.state
    before = [trainer.update() for _ in range(5)]
    for _ in range(150):
        trainer.update()
    trainer.rng.bit_generator.state = rng_state
    after = [trainer.update() for _ in range(5)]
    assert np.mean(after) < 0.5 * np.mean(before)


def test_sb3_runs_the_same_network_on_the_same_rooms():
    """Under Stable-Baselines3 the Q-network is the baseline's own: with the trainer's weights
    copied in, SB3's values of a rendered room (pixels, through its preprocessing) are the
    trainer's values of the same room (cell codes)."""
    from cerlla.baseline.sb3 import sb3_dqn

    cfg = BaselineConfig(encoder="gru", channels=8, seed=0, out="", num_envs=2, buffer_size=64, learning_starts=16)
    model = sb3_dqn(TASKS, cfg)
    extractor = model.q_net.features_extractor
    ours = BaselineTrainer(cfg)
    extractor.network.load_state_dict(ours.online.state_dict())
    obs = model.env.reset()                                               # (2, 3, 56, 56), channels first
    frames = np.ascontiguousarray(obs["image"].transpose(0, 2, 3, 1))
    model.q_net.set_training_mode(False)                                  # batch norm's running statistics
    with torch.no_grad():
        sb3_values = model.q_net(model.q_net.obs_to_tensor(obs)[0])
    ours_values = ours.action_values(frames, obs["task"].reshape(-1))
    assert sb3_values.shape == (2, 7)
    assert torch.allclose(sb3_values, ours_values, atol=1e-5)
    assert sum(p.numel() for p in model.q_net.parameters()) == sum(p.numel() for p in ours.online.parameters())


def test_bench_sb3_times_both_loops_over_the_same_updates():
    from cerlla.baseline.sb3 import bench_against_sb3

    r = bench_against_sb3("paper", channels=8, env_steps=64, learning_starts=64)
    assert r["cerlla"]["updates"] == r["sb3"]["updates"] == 64 // 4          # one update per 4 env steps
    for side in ("cerlla", "sb3"):
        assert r[side]["updates_per_s"] == pytest.approx(r[side]["updates"] / r[side]["seconds"], rel=0.05)
    assert r["ratio"]["updates_per_s"] == pytest.approx(r["cerlla"]["updates_per_s"] / r["sb3"]["updates_per_s"],
                                                        rel=0.05)
    assert r["network_floor_ms"] > 0
    assert r["ceiling"]["update_ms"] == pytest.approx(r["sb3"]["update_ms"] / r["network_floor_ms"], rel=0.05)
