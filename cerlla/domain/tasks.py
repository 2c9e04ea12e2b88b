"""Language tasks, and the 162 of the paper (one home for them).

A task is an instruction and a goal set (the objects that satisfy it); it may
also carry a ground-truth expression over attribute names, from which its goal
set follows.  :data:`TASKS` holds the paper's family: for each colour ``c`` and
type ``t`` the eight templates of the paper's Table 2 (144 tasks), then the
single-attribute tasks, one per type and colour with and without negation (18
tasks).  Other families (a user's file, the extended family) live in
:mod:`cerlla.domain.families`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

from cerlla.domain.attributes import ALL_GOALS, COLOURS, OBJECTS, TYPES, goals_of_mask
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
        expression: the ground-truth Boolean expression over attribute names, if known.
        mask: the goal set as an 18-bit mask over :data:`~cerlla.domain.attributes.OBJECTS`,
            for a task given by its goals (then ``expression`` may be ``None``).
    """

    instruction: str
    expression: str | None = None
    mask: int | None = None

    def __post_init__(self):
        if self.expression is None and self.mask is None:
            raise ValueError(f"task {self.instruction!r} needs an expression or a goal set")
        if self.mask is not None and not 0 < self.mask <= ALL_GOALS:
            raise ValueError(f"task {self.instruction!r}: the goal set is empty or not a set of the 18 objects")

    @cached_property
    def tree(self) -> Expr:
        """The ground-truth expression, parsed; for a task given by goals only, the expression
        :func:`expression_of_goals` writes for them (the oracle's)."""
        if self.expression is not None:
            return parse(self.expression)
        assert self.mask is not None                       # __post_init__: an expression or a goal set
        return parse(expression_of_goals(self.mask))

    @cached_property
    def goal_mask(self) -> int:
        """The goal set as an 18-bit mask over :data:`~cerlla.domain.attributes.OBJECTS`."""
        return self.mask if self.mask is not None else evaluate(self.tree)

    @property
    def goals(self) -> list[tuple[str, str]]:
        """The objects ``(colour, type)`` that satisfy the task."""
        return goals_of_mask(self.goal_mask)

    def to_json(self) -> dict:
        out: dict[str, str | list[list[str]]] = {"instruction": self.instruction}
        if self.expression is not None:
            out["expression"] = self.expression
        out["goals"] = [list(g) for g in self.goals]
        return out


def expression_of_goals(mask: int) -> str:
    """An expression over attribute names that selects exactly the goal set ``mask``: for each
    colour with some of its types in the set, that colour (all three types) or the colour and
    its types (``red & (key | box)``), joined by ``|``; a type in every colour is written once."""
    types_of = {c: [t for t in TYPES if mask >> OBJECTS.index((c, t)) & 1] for c in COLOURS}
    whole_types = [t for t in TYPES if all(t in types_of[c] for c in COLOURS)]
    terms = list(whole_types)
    for c in COLOURS:
        rest = [t for t in types_of[c] if t not in whole_types]
        if len(types_of[c]) == len(TYPES):
            terms.append(c)
        elif len(rest) == 1:
            terms.append(f"{c} & {rest[0]}")
        elif rest:
            terms.append(f"{c} & ({' | '.join(rest)})")
    if not terms:
        raise ValueError("the goal set is empty")
    return " | ".join(terms)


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


def tasks_by_numbers(text: str, tasks: Sequence[Task] = TASKS) -> list[Task]:
    """The tasks of ``tasks`` that a comma-separated list of task numbers names (``"150,144"``;
    `cerlla tasks` numbers them from 0), in the list's order; a bad entry is named with its position."""
    chosen, seen = [], set()
    for position, entry in enumerate(text.split(","), start=1):
        entry = entry.strip()
        if not entry.isdigit() or int(entry) >= len(tasks):
            raise ValueError(f"task number {position} of {text!r} is {entry!r}: expected a number in "
                             f"0..{len(tasks) - 1} (`cerlla tasks` lists them)")
        if int(entry) in seen:
            raise ValueError(f"task number {position} of {text!r} ({entry}) is listed twice")
        seen.add(int(entry))
        chosen.append(tasks[int(entry)])
    return chosen
