"""Batched evaluation of composed policies, checked with exact WVFs."""

import numpy as np

from cerlla.domain.expression import parse
from cerlla.domain.tasks import task_by_instruction
from cerlla.steps import StepCounter
from cerlla.wvf.compose import symbol_basis
from cerlla.wvf.evaluate import rollout_success
from cerlla.wvf.exact import optimal_q


def exact(frames):
    return optimal_q(frames, sweeps=20)


def test_exact_wvfs_composed_by_ground_truth_solve_tasks():
    tasks = [task_by_instruction(i) for i in ("pick up a box that is not yellow", "pick up a red key",
                                              "pick up an object that is not red or not a key",
                                              "pick up a ball or an object that is not green")]
    counter = StepCounter()
    rates = rollout_success(exact, tasks, [t.tree for t in tasks], episodes=4, seed=0, counter=counter)
    assert rates.mean() >= 0.9
    assert 0 < counter["eval"] <= 4 * 4 * 20  # optimal episodes are short


def test_wrong_expression_fails_and_unparsed_costs_no_steps():
    task = task_by_instruction("pick up a red key")
    counter = StepCounter()
    rates = rollout_success(exact, [task, task], [parse("~red & ~key"), None], episodes=4, seed=1,
                            counter=counter)
    assert rates[0] == 0.0 and rates[1] == 0.0
    steps_with_one = counter["eval"]
    counter2 = StepCounter()
    rollout_success(exact, [task], [None], episodes=4, seed=1, counter=counter2)
    assert counter2["eval"] == 0 and steps_with_one > 0


def test_symbols_go_through_the_map():
    task = task_by_instruction("pick up a box that is not yellow")
    smap = {f"Symbol_{i}": a for i, a in enumerate(["box", "yellow", "red", "green", "blue", "purple", "grey", "key", "ball"])}
    rates = rollout_success(exact, [task], [parse("Symbol_0 & ~Symbol_1")], episodes=4, seed=2,
                            counter=StepCounter(), symbols=symbol_basis(smap))
    assert rates[0] >= 0.75


def test_trained_wvfs_composed_reach_only_goal_objects():
    """The shipped (small, trained) WVFs, composed by ground truth: nearly every episode
    ends by picking a right object, across tasks with and, or and not."""
    from cerlla.domain.tasks import task_by_instruction
    from cerlla.wvf.checkpoint import load_wvf

    wvf = load_wvf()
    tasks = [task_by_instruction(i) for i in ("pick up a red key", "pick up a box that is not yellow",
                                              "pick up an object that is not grey or not a box",
                                              "pick up an object that is not blue")]
    counter = StepCounter()
    rates = rollout_success(wvf.q_values, tasks, [t.tree for t in tasks], 50, seed=3, counter=counter)
    assert rates.min() >= 0.9, dict(zip([t.instruction for t in tasks], rates))
    assert counter["eval"] < 4 * 50 * 20   # short, direct episodes: well under 20 steps each on average


def test_a_tasks_rate_does_not_depend_on_the_rest_of_the_batch():
    """episode_layouts: a task's episodes come from the seed and its instruction alone."""
    from cerlla.wvf.checkpoint import load_wvf

    wvf = load_wvf()
    tasks = [task_by_instruction(i) for i in ("pick up a red key", "pick up a box that is not yellow",
                                              "pick up an object that is not blue")]
    together = rollout_success(wvf.q_values, tasks, [t.tree for t in tasks], 30, seed=5, counter=StepCounter())
    alone = rollout_success(wvf.q_values, tasks[1:2], [tasks[1].tree], 30, seed=5, counter=StepCounter())
    assert alone[0] == together[1]
    from cerlla.domain.tasks import TASKS
    from cerlla.wvf.evaluate import episode_layouts

    first, second = (episode_layouts(tasks[1:2], TASKS, 30, seed) for seed in (5, 6))
    assert (first.object_pos != second.object_pos).any()             # another seed, other episodes


class FixedParser:
    """A parser that always writes the same expressions (the interface evaluate_parser reads)."""

    def __init__(self, parses: dict[str, str]):
        self.parses = parses

    def greedy(self, instructions):
        return [self.parses[i] for i in instructions]


def test_an_evaluation_plays_no_parse_it_has_measured_before():
    from cerlla.parser.evaluation import evaluate_parser
    from cerlla.wvf.checkpoint import load_wvf

    wvf = load_wvf()
    to_symbol = {attribute: symbol for symbol, attribute in wvf.symbol_map.items()}   # evaluation only
    tasks = [task_by_instruction(i) for i in ("pick up a red key", "pick up a box that is not yellow")]
    right = f"{to_symbol['key']} & {to_symbol['red']}"                  # the oracle's, operands swapped
    parser = FixedParser({tasks[0].instruction: right, tasks[1].instruction: to_symbol["box"]})
    rates: dict[str, float] = {}
    counter = StepCounter()
    first = evaluate_parser(parser, wvf, {"train": tasks}, 20, 7, counter, rates=rates)
    assert first["train"]["success"][tasks[0].instruction] == rates[next(k for k in rates if k.startswith(
        tasks[0].instruction))]
    played = counter["eval"]
    assert played > 0 and counter["eval_oracle"] > 0
    again = evaluate_parser(parser, wvf, {"train": tasks}, 20, 7, counter, rates=rates)
    assert again == first and counter["eval"] == played            # nothing new: not one step
    fresh = StepCounter()
    alone = evaluate_parser(parser, wvf, {"train": tasks}, 20, 7, fresh)
    assert alone == first                                           # the same episodes without the memo
    # "red key" composes as its oracle does: it took the oracle's rate, so only "box" was played
    only_box = StepCounter()
    evaluate_parser(FixedParser({tasks[1].instruction: to_symbol["box"]}), wvf, {"train": tasks[1:]}, 20, 7, only_box)
    assert fresh["eval"] == only_box["eval"]


def room_goals(grid) -> list[int]:
    """The 18-bit mask of the objects in each room of a twin's ``(B, 7, 7)`` grid."""
    from cerlla.env.render import AGENT_CODE, OBJECT_CODE

    return [sum({1 << int(c) - OBJECT_CODE for c in room.ravel() if OBJECT_CODE <= c < AGENT_CODE}) for room in grid]


def test_the_wvf_values_say_which_goals_a_room_holds():
    """``reachable_goals`` (the max-task values alone) finds exactly the objects of each room."""
    import torch

    from cerlla.env.vector import PickUpVectorEnv
    from cerlla.wvf.checkpoint import load_wvf
    from cerlla.wvf.evaluate import reachable_goals

    wvf, env = load_wvf(), PickUpVectorEnv(256)
    frames = env.reset(seed=11)[0]["image"]
    with torch.no_grad():
        found = reachable_goals(wvf.q_values(frames)[1]).tolist()
    assert found == room_goals(env.grid)


def test_goal_episodes_go_where_they_are_sent_and_otherwise_play_the_expression():
    """Episodes sent to one goal their room holds pick that goal up; the others play the
    expression; each episode's pick and reward are reported, every step counted."""
    from cerlla.domain.attributes import OBJECTS
    from cerlla.wvf.checkpoint import load_wvf
    from cerlla.wvf.evaluate import goal_episodes

    wvf, task = load_wvf(), task_by_instruction("pick up a red key")
    red_key = OBJECTS.index(("red", "key"))
    far = [g for g in range(len(OBJECTS)) if g != red_key]

    def send(rooms: list[int]) -> list[int]:     # every other room: to the lowest goal it holds but the red key
        others = [room & ~(1 << red_key) for room in rooms]
        return [other & -other if i % 2 else 0 for i, other in enumerate(others)]

    counter = StepCounter()
    seen = goal_episodes(wvf.q_values, task, task.tree, send, 40, seed=5, counter=counter, symbols=wvf.basis)
    probes = seen.sent != 0
    assert 10 <= probes.sum() <= 20
    sent_to = [int(s).bit_length() - 1 for s in seen.sent[probes]]
    assert sum(p == g for p, g in zip(seen.picked[probes].tolist(), sent_to)) >= 0.9 * probes.sum()
    assert not seen.success[probes & (seen.picked != red_key)].any()     # the task rewards the red key alone
    assert seen.success[~probes].mean() >= 0.9 and set(seen.picked[~probes & seen.success].tolist()) == {red_key}
    assert set(sent_to) <= set(far) and 0 < counter["validate"] < 40 * 30


def test_a_low_min_reward_keeps_composed_tasks_from_a_near_wrong_object():
    """The agent faces a wrong object; the one right object is 13 actions away (a column of wrong
    objects between).  Under the environment's r_MIN (0) the exact composed WVF at discount 0.9
    picks up the wrong object (-0.1 now beats about -0.18 later); with r_MIN = -1 it sets off."""
    from cerlla.domain.attributes import OBJECTS
    from cerlla.env.render import AGENT_CODE, EMPTY, OBJECT_CODE, WALL, render_codes
    from cerlla.env.vector import PICKUP
    from cerlla.wvf.compose import action_values, compose

    codes = np.full((1, 7, 7), WALL)
    codes[0, 1:6, 1:6] = EMPTY
    codes[0, 1, 1] = AGENT_CODE + 0                                           # facing right, at (y 1, x 1)
    codes[0, 1:5, 2] = OBJECT_CODE + OBJECTS.index(("blue", "ball"))         # wrong objects, x = 2
    codes[0, 1, 3] = OBJECT_CODE + OBJECTS.index(("red", "key"))             # the goal
    frames = render_codes(codes)
    tree = parse("red & key")
    for min_reward, picks_the_wrong_one in ((0.0, True), (-1.0, False)):
        q_min, q_max = optimal_q(frames, gamma=0.9, penalty=-2.0, min_reward=min_reward)
        best = int(action_values(compose(tree, q_min, q_max)).argmax())
        assert (best == PICKUP) == picks_the_wrong_one, min_reward
