"""World value functions: algebra laws, composition, checkpoints and resume."""

import json

import numpy as np
import pytest
import torch

from cerlla.domain.attributes import ATTRIBUTES, OBJECTS
from cerlla.domain.expression import SYMBOLS, parse
from cerlla.io import CheckpointError
from cerlla.wvf.checkpoint import load_wvf, random_symbol_map, save_wvf
from cerlla.wvf.compose import basis, compose, greedy_actions, symbol_basis
from cerlla.wvf.network import WVFNetwork
from cerlla.wvf.pretrain import STATE_FILE, PretrainConfig, Pretrainer, td_targets


@pytest.fixture
def values():
    """Random Q_min <= Q_max tensors, (B, 18, 7), as the max task dominates the min task."""
    g = torch.Generator().manual_seed(0)
    q_min = torch.randn(16, 18, 7, generator=g)
    q_max = q_min + torch.rand(16, 18, 7, generator=g) * 3
    return q_min, q_max


def c(text, values):
    return compose(parse(text), *values)


def close(a, b):
    return torch.allclose(a, b, atol=1e-5)  # equal up to float rounding of (max + min) - Q


def test_boolean_algebra_laws(values):
    laws = [
        ("~(red & key)", "~red | ~key"),               # De Morgan
        ("~(red | key)", "~red & ~key"),
        ("~~ball", "ball"),                            # double negation
        ("red & red", "red"), ("red | red", "red"),    # idempotence
        ("red & (red | key)", "red"), ("red | (red & key)", "red"),  # absorption
        ("red & (key | box)", "(red & key) | (red & box)"),         # distributivity
    ]
    for a, b in laws:
        assert close(c(a, values), c(b, values)), (a, b)


def test_identities_with_the_max_and_min_tasks(values):
    q_min, q_max = values
    assert close(c("red | ~red", values), q_max)
    assert close(c("red & ~red", values), q_min)
    q_red = basis(q_min, q_max, "red")
    assert torch.allclose(torch.maximum(q_red, q_max), q_max)
    assert torch.allclose(torch.minimum(q_red, q_min), q_min)


def test_basis_takes_max_exactly_at_goals_with_the_attribute(values):
    q_min, q_max = values
    q_key = basis(q_min, q_max, "key")
    for g, obj in enumerate(OBJECTS):
        assert torch.equal(q_key[:, g], (q_max if obj[1] == "key" else q_min)[:, g])


def test_equivalent_expressions_give_the_same_greedy_policy(values):
    smap = random_symbol_map(3)
    inverse = {a: s for s, a in smap.items()}
    a = f"~({inverse['red']} & {inverse['key']}) | {inverse['ball']}"
    b = f"{inverse['ball']} | ~{inverse['key']} | ~{inverse['red']}"
    qa = compose(parse(a), *values, symbol_basis(smap))
    qb = compose(parse(b), *values, symbol_basis(smap))
    assert torch.equal(greedy_actions(qa), greedy_actions(qb))


def test_symbol_map_is_a_seeded_permutation():
    assert random_symbol_map(0) == random_symbol_map(0)
    assert random_symbol_map(0) != random_symbol_map(1)
    assert sorted(random_symbol_map(5)) == sorted(SYMBOLS)
    assert sorted(random_symbol_map(5).values()) == sorted(ATTRIBUTES)


@pytest.mark.parametrize("min_reward", [0.0, -1.0])
def test_td_targets_give_hit_and_penalty_at_pickups(min_reward):
    net = WVFNetwork(channels=4, hidden=8)
    net.init_values(0.5)                           # above every min-task value: the clip shows
    frames = torch.zeros(2, 56, 56, 3, dtype=torch.uint8)
    y = td_targets(net, net, frames, torch.tensor([5, -1]), gamma=0.9, penalty=-7.0, min_reward=min_reward)
    assert y.shape == (2, 2, 18)
    assert y[0, 1, 5] == pytest.approx(1.9) and y[0, 0, 5] == pytest.approx(-0.1 + min_reward)
    others = [g for g in range(18) if g != 5]
    assert torch.all(y[0, :, others] == -7.0)
    with torch.no_grad():
        q = net(frames[1:])
    expected = -0.1 + 0.9 * q[0].max(dim=-1).values
    min_task_best = max(-0.1 + min_reward, -1.0)  # picking the goal now, or never ending (-0.1 / (1 - 0.9))
    expected[0] = expected[0].clamp(-7.0, min_task_best)   # no min-task value exceeds that ...
    expected[1] = expected[1].clamp(-7.0, 1.9)             # ... nor a max-task value 1.9
    assert torch.allclose(y[1], expected)


def test_achieved_return_lower_bounds_the_picked_goal_only():
    net = WVFNetwork(channels=4, hidden=8)
    frames = torch.zeros(1, 56, 56, 3, dtype=torch.uint8)
    plain = td_targets(net, net, frames, torch.tensor([-1]), gamma=0.9, penalty=-7.0)
    bounded = td_targets(net, net, frames, torch.tensor([-1]), gamma=0.9, penalty=-7.0,
                         end_goal=torch.tensor([3]), steps_to_end=torch.tensor([2]))
    path = -0.1 - 0.1 * 0.9
    assert bounded[0, 1, 3] == pytest.approx(max(plain[0, 1, 3].item(), path + 0.81 * 1.9), abs=1e-6)
    assert bounded[0, 0, 3] == pytest.approx(max(plain[0, 0, 3].item(), path + 0.81 * -0.1), abs=1e-6)
    others = [g for g in range(18) if g != 3]
    assert torch.equal(bounded[0, :, others], plain[0, :, others])
    plain_low = td_targets(net, net, frames, torch.tensor([-1]), gamma=0.9, penalty=-7.0, min_reward=-1.0)
    low = td_targets(net, net, frames, torch.tensor([-1]), gamma=0.9, penalty=-7.0, min_reward=-1.0,
                     end_goal=torch.tensor([3]), steps_to_end=torch.tensor([0]))   # the pickup comes next
    assert low[0, 0, 3] == pytest.approx(max(plain_low[0, 0, 3].item(), -1.1), abs=1e-6)
    assert low[0, 1, 3] == pytest.approx(1.9, abs=1e-6)


def test_checkpoint_round_trip(tmp_path):
    net = WVFNetwork(channels=4, hidden=8)
    save_wvf(tmp_path, net, random_symbol_map(2), pretrain_steps=123, seed=2)
    wvf = load_wvf(tmp_path)
    assert wvf.pretrain_steps == 123 and wvf.symbol_map == random_symbol_map(2)
    frames = np.zeros((3, 56, 56, 3), np.uint8)
    q_min, q_max = wvf.q_values(frames)
    with torch.no_grad():
        q = net(torch.from_numpy(frames))
    assert torch.equal(q_min, q[:, 0]) and torch.equal(q_max, q[:, 1])


def test_corrupted_and_mismatched_checkpoints_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_wvf(tmp_path / "nowhere")
    save_wvf(tmp_path, WVFNetwork(channels=4, hidden=8), random_symbol_map(0), 1, 0)
    path = tmp_path / "wvf.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupted"):
        load_wvf(tmp_path)
    # Weights that do not fit the declared network.
    from safetensors.torch import save_file
    meta = {"format": "cerlla-wvf-1", "network": json.dumps({"channels": 8, "hidden": 8}),
            "symbol_map": json.dumps(random_symbol_map(0)), "pretrain_steps": "1", "seed": "0"}
    save_file(dict(WVFNetwork(channels=4, hidden=8).state_dict()), str(path), metadata=meta)
    with pytest.raises(CheckpointError, match="does not match"):
        load_wvf(tmp_path)
    save_file({"x": torch.zeros(1)}, str(path), metadata={"format": "other"})
    with pytest.raises(CheckpointError, match="not a cerlla WVF checkpoint"):
        load_wvf(tmp_path)


def tiny(out, steps, resume=False):
    return PretrainConfig(steps=steps, out=str(out), num_envs=8, steps_per_update=8, batch_size=16,
                          buffer_size=2_000, learning_starts=64, eval_every=10**9, checkpoint_every=256,
                          eval_episodes=2, channels=4, hidden=16, resume=resume)


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path):
    straight = Pretrainer(tiny(tmp_path / "a", 512))
    straight.run(progress=lambda _: None)
    Pretrainer(tiny(tmp_path / "b", 256)).run(progress=lambda _: None)
    resumed = Pretrainer(tiny(tmp_path / "b", 512, resume=True))
    resumed.run(progress=lambda _: None)
    assert resumed.counter["train"] == straight.counter["train"] == 512
    assert resumed.updates == straight.updates
    for (name, p), q in zip(straight.online.state_dict().items(), resumed.online.state_dict().values()):
        assert torch.equal(p, q), name
    assert (tmp_path / "b" / STATE_FILE).exists() and (tmp_path / "b" / "curve.png").exists()


@pytest.mark.slow
def test_resume_refuses_a_different_run(tmp_path):
    Pretrainer(tiny(tmp_path, 256)).run(progress=lambda _: None)
    cfg = tiny(tmp_path, 512, resume=True)
    cfg.num_envs = 16
    with pytest.raises(CheckpointError, match="num_envs"):
        Pretrainer(cfg).run(progress=lambda _: None)


@pytest.mark.slow
def test_short_pretraining_learns_measurably(tmp_path):
    """A small run fits the exact targets of pickup transitions (the hit for the picked
    object, the penalty for the 17 others, both tasks) far better than where it started."""
    cfg = tiny(tmp_path, 4_000)
    cfg.steps_per_update, cfg.channels, cfg.hidden, cfg.lr = 4, 16, 64, 1e-3
    cfg.penalty = -10.0  # a wide gap between start (-1) and the penalty entries, so learning shows plainly
    trainer = Pretrainer(cfg)
    for _ in range(100):
        trainer.collect()
    arrays = trainer.replay.arrays
    picks = np.flatnonzero(arrays["picked"][: trainer.replay.size] >= 0)
    assert len(picks) >= 5
    codes = torch.from_numpy(arrays["obs"][picks])                   # the states, as the replay holds them
    picked = torch.from_numpy(arrays["picked"][picks])

    exact = td_targets(trainer.online, trainer.target, codes, picked, cfg.gamma, cfg.penalty)  # no bootstrap

    def pickup_error():
        with torch.no_grad():
            return (trainer.online(codes)[..., 3] - exact).abs().mean().item()

    before = pickup_error()
    trainer.run(progress=lambda _: None)
    assert pickup_error() < 0.5 * before


def test_shipped_checkpoint_loads_with_its_provenance():
    from cerlla.wvf.checkpoint import default_wvf_dir

    wvf = load_wvf()
    card = (default_wvf_dir() / "CARD.md").read_text()
    assert f"{wvf.pretrain_steps:,}" in card and f"--seed {wvf.seed}" in card
    assert sorted(wvf.symbol_map.values()) == sorted(ATTRIBUTES)


def test_identity_labels_come_from_what_a_step_changed():
    from cerlla.env.render import AGENT_CODE, EMPTY, OBJECT_CODE
    from cerlla.env.vector import FORWARD, LEFT, PICKUP, TOGGLE
    from cerlla.wvf.network import AGENT_KIND, EMPTY_KIND
    from cerlla.wvf.pretrain import identity_labels

    before = np.zeros((4, 7, 7), np.uint8)
    before[:, 2, 2] = AGENT_CODE          # agent at (x=2, y=2) facing right
    before[:, 2, 3] = OBJECT_CODE + 4     # object 4 in front
    after = before.copy()
    after[0, 2, 2] = AGENT_CODE + 3                                # turned left: now facing up
    after[1, 2, 3] = EMPTY                                         # picked object 4
    after[2, 2, 3] = EMPTY                                         # toggled a box open
    after[3, 2, 2], after[3, 3, 2] = EMPTY, AGENT_CODE + 1         # moved (as if facing down)
    s, s_next = identity_labels(before, after, np.array([LEFT, PICKUP, TOGGLE, FORWARD]), np.array([-1, 4, -1, -1]),
                                np.array([0, 0, 0, 1]), np.array([3, 0, 0, 1]))
    assert s.shape == s_next.shape == (4, 5, 5)
    assert s[0, 1, 1] == AGENT_KIND + 0 and s_next[0, 1, 1] == AGENT_KIND + 3 and (s[0] >= 0).sum() == 1
    assert s[1, 1, 2] == 4 and s_next[1, 1, 2] == EMPTY_KIND and (s[1] >= 0).sum() == 1
    assert (s[2] < 0).all() and (s[3] < 0).all() and (s_next[2:] < 0).all()   # toggles and moves teach nothing


@pytest.mark.slow
def test_replay_looks_ahead_within_an_episode_only(tmp_path):
    cfg = tiny(tmp_path, 0)
    trainer = Pretrainer(cfg)
    for _ in range(60):
        trainer.collect()
    replay = trainer.replay
    batch = replay.sample(np.random.default_rng(0), 256, 0.0, lookahead=3)
    assert batch["ahead_valid"].any() and not batch["ahead_valid"].all()
    # a valid look-ahead is the state 3 of the slot's steps later, in the same episode
    counts = replay.added - 1 - (replay.cursor - 1 - np.arange(replay.size)) % replay.capacity
    for row in np.flatnonzero(batch["ahead_valid"])[:20]:
        match = np.flatnonzero((replay.arrays["obs"][: replay.size] == batch["obs"][row]).all(axis=(1, 2))
                               & (replay.arrays["action"][: replay.size] == batch["action"][row]))
        assert any(np.array_equal(replay.arrays["obs"][(counts[m] + 3 * cfg.num_envs) % replay.capacity],
                                  batch["obs_ahead"][row]) for m in match)


def test_k_step_return_lower_bounds_every_goal():
    net = WVFNetwork(channels=4, hidden=8)
    frames = torch.randint(0, 255, (2, 56, 56, 3), dtype=torch.uint8)
    ahead = torch.randint(0, 255, (2, 56, 56, 3), dtype=torch.uint8)
    bounded = td_targets(net, net, frames, torch.tensor([-1, -1]), gamma=0.9, penalty=-7.0,
                         ahead_obs=ahead, ahead_valid=torch.tensor([True, False]), lookahead=3)
    with torch.no_grad():
        plain_now = td_targets(net, net, frames, torch.tensor([-1, -1]), gamma=0.9, penalty=-7.0)
        far = net(ahead[:1]).amax(dim=-1)[0]
    k_step = -0.1 * (1 - 0.9 ** 3) / 0.1 + 0.9 ** 3 * far
    expected = torch.maximum(plain_now[0], k_step)
    expected[0] = expected[0].clamp(-7.0, -0.1)
    expected[1] = expected[1].clamp(-7.0, 1.9)
    assert torch.allclose(bounded[0], expected)
    assert torch.equal(bounded[1], plain_now[1])


def test_goal_signature_reads_each_expressions_goals_off_the_values():
    """The goals a composed WVF rewards, read off its values alone, are the goals its expression
    selects under the hidden map, for the paper's tasks and the extended family's, written over
    symbols; and reading them never touches the map."""
    import re

    from cerlla.domain.expression import evaluate
    from cerlla.domain.extended import generate
    from cerlla.domain.tasks import TASKS

    wvf = load_wvf()
    hidden, symbol = dict(wvf.symbol_map), {a: s for s, a in wvf.symbol_map.items()}
    wvf.symbol_map = None                                 # any read would fail
    for task in list(TASKS) + [g.task for g in generate()[::4]]:
        tree = parse(re.sub(r"\w+", lambda m: symbol.get(m.group(), m.group()), task.expression))
        assert wvf.goal_signature(tree) == evaluate(tree, hidden) == task.goal_mask, task.instruction


def test_a_checkpoint_with_non_finite_weights_is_refused(tmp_path):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from cerlla.wvf.checkpoint import default_wvf_dir

    source = default_wvf_dir() / "wvf.safetensors"
    tensors = load_file(str(source))
    with safe_open(str(source), framework="pt") as f:
        metadata = f.metadata()
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name].view(-1)[0] = float("nan")
    save_file(tensors, str(tmp_path / "wvf.safetensors"), metadata=metadata)
    with pytest.raises(CheckpointError, match=f"{name!r} hold NaN"):
        load_wvf(tmp_path)


def flip_a_tensor_bit(path, at: float = 0.5) -> None:
    """Flip one bit of a safetensors file's tensor data (past its JSON header), ``at`` of the way in."""
    data = bytearray(path.read_bytes())
    start = 8 + int.from_bytes(data[:8], "little")
    data[start + int((len(data) - start) * at)] ^= 0x10
    path.write_bytes(bytes(data))


def test_a_flipped_bit_in_a_saved_checkpoint_is_refused(tmp_path):
    save_wvf(tmp_path, WVFNetwork(channels=4, hidden=8), random_symbol_map(0), pretrain_steps=10, seed=0)
    load_wvf(tmp_path)                                     # intact: loads
    flip_a_tensor_bit(tmp_path / "wvf.safetensors")
    with pytest.raises(CheckpointError, match="damaged: its tensor data does not match the checksum"):
        load_wvf(tmp_path)


def test_a_flipped_bit_in_the_shipped_checkpoint_is_refused_by_its_sha256(tmp_path):
    import shutil

    from cerlla.wvf.checkpoint import default_wvf_dir

    for name in ("wvf.safetensors", "wvf.safetensors.sha256"):
        shutil.copy(default_wvf_dir() / name, tmp_path / name)
    load_wvf(tmp_path)
    flip_a_tensor_bit(tmp_path / "wvf.safetensors", at=0.9)
    with pytest.raises(CheckpointError, match=r"damaged: its content \(wvf.safetensors.sha256\)"):
        load_wvf(tmp_path)


def test_trees_with_one_composition_key_compose_to_the_same_tensor(values):
    from cerlla.wvf.compose import composition_key

    q_min, q_max = values
    smap = random_symbol_map(3)
    symbols = symbol_basis(smap)
    to_symbol = {a: s for s, a in smap.items()}
    same = [parse(f"{to_symbol['red']} & ~{to_symbol['key']}"), parse(f"~{to_symbol['key']} & {to_symbol['red']}"),
            parse("~key & red")]
    keys = {composition_key(tree, symbols) for tree in same}
    assert len(keys) == 1
    first = compose(same[0], q_min, q_max, symbols)
    assert all(torch.equal(first, compose(tree, q_min, q_max, symbols)) for tree in same[1:])
    others = [parse("red & key"), parse("red | ~key"), parse("~(red & ~key)"), parse("red")]
    assert len({composition_key(t, symbols) for t in others} | keys) == len(others) + 1


@pytest.mark.slow
def test_resume_before_the_first_checkpoint_says_so_and_starts_from_step_0(tmp_path):
    lines: list[str] = []
    trainer = Pretrainer(tiny(tmp_path, 256, resume=True))             # nothing saved here yet
    trainer.run(progress=lines.append)
    assert any("has no checkpoint yet" in line and "starting from step 0" in line for line in lines)
    assert trainer.counter["train"] == 256 and (tmp_path / STATE_FILE).exists()


@pytest.mark.slow
def test_pretraining_keeps_the_wvf_of_its_best_evaluation_and_overwrite_drops_it(tmp_path, monkeypatch):
    """Evaluations that rise then fall (scripted: the real ones need far longer runs to move):
    ``best/`` holds the WVF of the best (worst basis first, then the mean), loadable with
    ``--wvf``; the summary names it; ``--overwrite`` starts without it."""
    from cerlla.wvf.pretrain import BEST_DIR

    script = iter([0.2, 0.9, 0.6, 0.7])
    weights = {}

    def scripted(self):
        rate = next(script)
        weights[self.counter["train"]] = {k: v.clone() for k, v in self.online.state_dict().items()}
        self.last_eval = dict.fromkeys(ATTRIBUTES, rate)
        return self.last_eval

    monkeypatch.setattr(Pretrainer, "evaluate", scripted)
    cfg = tiny(tmp_path, 512)
    cfg.eval_every = 128
    summary = Pretrainer(cfg).run(progress=lambda _: None)
    assert summary["best"]["env_steps"] == 256 and set(summary["best"]["basis"].values()) == {0.9}
    best = load_wvf(tmp_path / BEST_DIR)
    assert best.pretrain_steps == 256
    for name, value in best.network.state_dict().items():
        assert torch.equal(value, weights[256][name]), name
    script = iter([0.1] * 4)
    cfg.overwrite = True
    assert Pretrainer(cfg).run(progress=lambda _: None)["best"]["env_steps"] == 128


def test_the_agent_frame_is_the_shift_from_the_agents_cell_rotated_to_its_direction():
    """One matrix product over (direction, cell) pairs gives what shifting by the soft cell and then
    rotating by the soft direction gives; a sure pose gives each cell's geometric offset."""
    from cerlla.wvf.network import NUM_CELLS, OFFSETS, ROTATE, SHIFT, SIDE, agent_frame

    g = torch.Generator().manual_seed(0)
    agent, occupied = torch.rand(8, 4, NUM_CELLS, generator=g), torch.rand(8, NUM_CELLS, generator=g)
    offset, scene = agent_frame(agent, occupied)
    where = agent.sum(1) / agent.sum((1, 2))[:, None]
    facing = agent.sum(2) / agent.sum((1, 2))[:, None]
    reference = torch.bmm(torch.einsum("bp,pco->bco", where, SHIFT), torch.einsum("bd,dij->bij", facing, ROTATE))
    assert torch.allclose(offset, reference, atol=1e-6)
    assert torch.allclose(scene, torch.einsum("bc,bco->bo", occupied, reference), atol=1e-5)
    sure = torch.zeros(1, 4, NUM_CELLS)
    sure[0, 1, 12] = 1.0                                  # the centre cell, facing down (Minigrid direction 1)
    offset, _ = agent_frame(sure, torch.zeros(1, NUM_CELLS))
    span = 2 * SIDE - 1
    for c in range(NUM_CELLS):
        dx, dy = c % SIDE - 2, c // SIDE - 2              # right and down of the agent in the room
        ahead, right = dy, -dx                            # facing down: ahead is +y, its right is -x
        assert offset[0, c].argmax() == (ahead + SIDE - 1) * span + right + SIDE - 1 and offset[0, c].sum() == 1
    assert offset.shape == (1, NUM_CELLS, OFFSETS)


def test_cell_codes_give_the_values_and_gradients_of_the_frames_they_render():
    """The network reads a batch of cell codes (the replay's form) as it reads the frames they
    render: on the shipped WVFs and 1,024 rooms of random play, the same Q, identity logits and
    parameter gradients (up to float rounding)."""
    from cerlla.env.render import FrameCodec
    from cerlla.env.vector import PickUpVectorEnv

    net = load_wvf().network
    env, rng, codes = PickUpVectorEnv(256, obs_mode="symbolic"), np.random.default_rng(2), []
    obs, _ = env.reset(seed=3)
    for _ in range(4):
        codes.append(obs["codes"].copy())
        obs, *_ = env.step(rng.integers(0, 7, 256))
    code_batch = torch.from_numpy(np.concatenate(codes))                         # (1024, 7, 7)
    frames = torch.from_numpy(FrameCodec().decode(code_batch.numpy()))           # (1024, 56, 56, 3)
    outputs, grads = [], []
    for observations in (frames, code_batch):
        net.zero_grad()
        q, identity = net.forward_with_identity(observations)
        (q.square().mean() + identity.square().mean()).backward()
        outputs.append((q.detach(), identity.detach()))
        grads.append({name: p.grad.clone() for name, p in net.named_parameters()})
    assert torch.allclose(outputs[0][0], outputs[1][0], atol=1e-5)
    assert torch.allclose(outputs[0][1], outputs[1][1], atol=1e-4)
    for name, grad in grads[0].items():
        assert torch.allclose(grad, grads[1][name], rtol=1e-3, atol=1e-6), name


def test_cell_values_computed_at_object_cells_only_are_the_dense_networks_values_and_gradients():
    """Q reads the cell-value MLP only where the most likely kind is an object, so running it
    there alone gives, on the shipped WVFs and 1,024 frames of random play, the values of the
    dense reference (the MLP at all 25 cells, the max over the cells of each kind) and its
    gradients."""
    from cerlla.env.vector import PickUpVectorEnv
    from cerlla.wvf.network import AGENT_KIND, NUM_CELLS, NUM_KINDS, NUM_OBJECTS, agent_frame

    def dense(net, frames):
        identity = net.identity_logits(frames)
        kinds = identity.softmax(dim=1).flatten(2)
        cover = kinds[:, :NUM_OBJECTS].sum(dim=2).clamp(max=1.0)[:, None, :, None]
        offset, scene = agent_frame(kinds[:, AGENT_KIND:], kinds[:, :NUM_OBJECTS].sum(dim=1))
        inputs = torch.cat([offset, scene[:, None].expand(-1, NUM_CELLS, -1)], dim=2)
        v_cells = net.cell_values(inputs).view(-1, NUM_CELLS, 2, 7).permute(0, 2, 3, 1)        # (B, 2, 7, 25)
        v_absent = net.absent_values(scene).view(-1, 2, 7)
        kind = identity.argmax(dim=1).flatten(1)[:, None, None].expand(-1, 2, 7, -1)
        best = torch.full(kind.shape[:3] + (NUM_KINDS,), -torch.inf).scatter_reduce(3, kind, v_cells, reduce="amax")
        best = best[..., :NUM_OBJECTS].transpose(2, 3)
        selected = torch.where(best.isinf(), v_absent[:, :, None], best)
        return cover * selected + (1 - cover) * v_absent[:, :, None]

    net = load_wvf().network
    env, rng, frames = PickUpVectorEnv(256), np.random.default_rng(0), []
    obs, _ = env.reset(seed=1)
    for _ in range(4):
        frames.append(obs["image"].copy())
        obs, *_ = env.step(rng.integers(0, 7, 256))
    batch = torch.from_numpy(np.concatenate(frames))
    grads = []
    for forward in (net, lambda frames: dense(net, frames)):
        net.zero_grad()
        q = forward(batch)
        (q * torch.linspace(-1, 1, q.numel()).view_as(q)).sum().backward()
        grads.append((q.detach(), [w.grad.clone() for w in net.parameters()]))
    (sparse_q, sparse_grads), (dense_q, dense_grads) = grads
    assert torch.allclose(sparse_q, dense_q, atol=1e-6)
    for a, b in zip(sparse_grads, dense_grads):
        assert (a - b).abs().max() <= 1e-4 * b.abs().max()          # float32 sums in another order
