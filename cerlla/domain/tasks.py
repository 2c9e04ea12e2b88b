"""The 162 language tasks of the paper (one home for them).

For each colour ``c`` and type ``t`` the eight templates of the paper's Table 2
(144 tasks), then the single-attribute tasks, one per type and colour with and
without negation (18 tasks).  Each task carries its instruction, its
ground-truth expression over attribute names and its goal set.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from cerlla.domain.attributes import COLOURS, TYPES, goals_of_mask
from cerlla.domain.expression import Expr, evaluate, parse

PAIR_TEMPLATES: tuple[tuple[str, str], ...] = (
    ("pick up a {c} {t}", "{c} & {t}"),
    ("pick up a {t} that is not {c}", "~{c} & {t}"),
    ("pick up a {c} object that is not a {t}", "{c} & ~{t}"),
    ("pick up an object that is not {c} and not a {t}", "~{c} & ~{t}"),
    ("pick up a {t} or a {c} object", "{c} | {t}"),
    ("pick up a {t} or an object that is not {c}", "~{c} | {t}"),
    ("pick up a {c} object or not a {t}", "{c} | ~{t}"),
    ("pick up an object that is not {c} or not a {t}", "~{c} | ~{t}"),
)
"""The paper's Table 2: (instruction template, expression template)."""

TYPE_TEMPLATES: tuple[tuple[str, str], ...] = (
    ("pick up a {t}", "{t}"),
    ("pick up an object that is not a {t}", "~{t}"),
)
COLOUR_TEMPLATES: tuple[tuple[str, str], ...] = (
    ("pick up a {c} object", "{c}"),
    ("pick up an object that is not {c}", "~{c}"),
)


@dataclass(frozen=True)
class Task:
    """One language task.

    Attributes:
        instruction: the mission string the agent sees.
        expression: the ground-truth Boolean expression over attribute names.
    """

    instruction: str
    expression: str

    @cached_property
    def tree(self) -> Expr:
        """The parsed ground-truth expression."""
        return parse(self.expression)

    @cached_property
    def goal_mask(self) -> int:
        """The goal set as an 18-bit mask over :data:`~cerlla.domain.attributes.OBJECTS`."""
        return evaluate(self.tree)

    @property
    def goals(self) -> list[tuple[str, str]]:
        """The objects ``(colour, type)`` that satisfy the task."""
        return goals_of_mask(self.goal_mask)

    def to_json(self) -> dict:
        return {"instruction": self.instruction, "expression": self.expression,
                "goals": [list(g) for g in self.goals]}


def _build_tasks() -> tuple[Task, ...]:
    tasks = [Task(i.format(c=c, t=t), e.format(c=c, t=t))
             for c in COLOURS for t in TYPES for i, e in PAIR_TEMPLATES]
    tasks += [Task(i.format(t=t), e.format(t=t)) for t in TYPES for i, e in TYPE_TEMPLATES]
    tasks += [Task(i.format(c=c), e.format(c=c)) for c in COLOURS for i, e in COLOUR_TEMPLATES]
    return tuple(tasks)


TASKS: tuple[Task, ...] = _build_tasks()
"""All 162 tasks, in a fixed order (a task's position is its task index)."""

TASK_INDEX: dict[str, int] = {t.instruction: i for i, t in enumerate(TASKS)}


def task_by_instruction(instruction: str) -> Task:
    """The task whose instruction is ``instruction`` (exact match)."""
    try:
        return TASKS[TASK_INDEX[instruction]]
    except KeyError:
        raise KeyError(f"no task has the instruction {instruction!r}; `cerlla tasks` lists them") from None


def tasks_by_numbers(text: str) -> list[Task]:
    """The tasks that a comma-separated list of task numbers names (``"150,144"``; `cerlla tasks`
    numbers them 0..161), in the list's order; a bad entry is named with its position."""
    tasks, seen = [], set()
    for position, entry in enumerate(text.split(","), start=1):
        entry = entry.strip()
        if not entry.isdigit() or int(entry) >= len(TASKS):
            raise ValueError(f"task number {position} of {text!r} is {entry!r}: expected a number in "
                             f"0..{len(TASKS) - 1} (`cerlla tasks` lists them)")
        if int(entry) in seen:
            raise ValueError(f"task number {position} of {text!r} ({entry}) is listed twice")
        seen.add(int(entry))
        tasks.append(TASKS[int(entry)])
    return tasks
