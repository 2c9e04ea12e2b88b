"""The 162 tasks: templates, ground truth and goal sets."""

import pytest

from cerlla.domain.attributes import COLOURS, OBJECTS, TYPES
from cerlla.domain.tasks import TASKS, task_by_instruction, tasks_by_numbers


def test_there_are_162_distinct_tasks():
    assert len(TASKS) == 162
    assert len({t.instruction for t in TASKS}) == 162


def test_table_2_rows_for_yellow_box():
    expected = {
        "pick up a yellow box": "yellow & box",
        "pick up a box that is not yellow": "~yellow & box",
        "pick up a yellow object that is not a box": "yellow & ~box",
        "pick up an object that is not yellow and not a box": "~yellow & ~box",
        "pick up a box or a yellow object": "yellow | box",
        "pick up a box or an object that is not yellow": "~yellow | box",
        "pick up a yellow object or not a box": "yellow | ~box",
        "pick up an object that is not yellow or not a box": "~yellow | ~box",
        "pick up a box": "box",
        "pick up an object that is not a box": "~box",
        "pick up a yellow object": "yellow",
        "pick up an object that is not yellow": "~yellow",
    }
    for instruction, expression in expected.items():
        assert task_by_instruction(instruction).expression == expression


def test_goal_sets_follow_the_instruction_semantics():
    for t in TASKS:
        words = t.instruction.split()
        colour = next(c for c in COLOURS if c in words) if any(c in words for c in COLOURS) else None
        kind = next(k for k in TYPES if k in words) if any(k in words for k in TYPES) else None
        goals = set(map(tuple, t.goals))
        assert goals, t.instruction
        assert goals <= set(OBJECTS)
        assert all(len(g) == 2 for g in goals)
        if colour and kind and t.expression == f"{colour} & {kind}":
            assert goals == {(colour, kind)}
    assert len(task_by_instruction("pick up an object that is not red or not a key").goals) == 17
    assert len(task_by_instruction("pick up a key or a red object").goals) == 8


def test_task_numbers_name_tasks_in_order_and_a_bad_entry_by_its_position():
    assert tasks_by_numbers("150, 0") == [TASKS[150], TASKS[0]]
    for text, message in (("3,162", "task number 2 of '3,162' is '162'"), ("3,,4", "task number 2"),
                          ("x", "task number 1 of 'x' is 'x'"), ("5,7,5", "task number 3 .*listed twice")):
        with pytest.raises(ValueError, match=message):
            tasks_by_numbers(text)
