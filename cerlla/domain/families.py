"""Task families: the paper's 162, the extended family, or a file a user brings.

A task file is JSON (a list of objects: a ``.json`` file, or any file whose
first line opens a list that goes on past it) or JSONL (one object a line), in
UTF-8 (a byte-order mark is allowed).  Each entry is ``{"instruction": str, "goals": [[colour, type], ...]}`` or
``{"instruction": str, "expression": str}`` (over attribute names, e.g.
``"~yellow & box"``), or both when they agree.  Every bad entry raises a
:class:`TaskFileError` that names the file, the line (JSONL) or entry number
(JSON), and what is wrong.
"""

from __future__ import annotations

import codecs
import difflib
import json
import unicodedata
from pathlib import Path

import numpy as np

from cerlla.domain.attributes import ATTRIBUTES, COLOURS, OBJECT_INDEX, TYPES
from cerlla.domain.expression import ExpressionError, evaluate, parse
from cerlla.domain.tasks import TASKS, Task, tasks_by_numbers

SPLITS = ("all", "half", "forms", "words", "random")
"""How a family's tasks divide into training and held-out ones (:func:`split_tasks`)."""
ENTRY_KEYS = frozenset({"instruction", "goals", "expression"})
FAMILIES = ("paper", "extended")
"""The families a name gives; anything else is the path of a task file."""


def family_spec(spec: str) -> str:
    """``spec`` as a run records it: a family's name as is, a task file's path made absolute, so
    that the run's record names the same file when it is read from another directory."""
    return spec if spec in FAMILIES or _meant_as_a_name(spec) else str(Path(spec).absolute())


def _meant_as_a_name(spec: str) -> bool:
    """Whether ``spec`` reads as a family's name rather than a path: no such file, no suffix, no
    folder (``papr``): :func:`family_tasks` names the families for it."""
    path = Path(spec)
    return not path.exists() and not path.suffix and len(path.parts) == 1


class TaskFileError(ValueError):
    """A task file that cannot be read; the message names the file, the line and the problem."""


def task_of_entry(entry, where: str) -> Task:
    """The task an entry of a task file describes; ``where`` (e.g. ``"tasks.jsonl, line 3"``) names it in errors."""
    if not isinstance(entry, dict):
        raise TaskFileError(f"{where}: expected an object with \"instruction\" and \"goals\" or \"expression\", "
                            f"got {type(entry).__name__}")
    if isinstance(entry, _Object) and entry.repeated:
        raise TaskFileError(f"{where}: key {entry.repeated[0]!r} given twice in one object")
    unknown = sorted(set(entry) - ENTRY_KEYS)
    if unknown:
        raise TaskFileError(f"{where}: unknown key {unknown[0]!r} (expected instruction, goals, expression)")
    instruction = entry.get("instruction")
    if not isinstance(instruction, str) or not instruction.strip():
        raise TaskFileError(f"{where}: \"instruction\" must be a non-empty string")
    control = next((c for c in instruction if unicodedata.category(c) == "Cc" and not c.isspace()), None)
    if control is not None:
        raise TaskFileError(f"{where}: the instruction {instruction!r} holds the control character {control!r}")
    goals = entry.get("goals")                                           # null is no goals, as for an expression
    if goals is None and entry.get("expression") is None:
        raise TaskFileError(f"{where}: {instruction!r} has neither \"goals\" nor \"expression\"")
    mask = None
    if goals is not None:
        mask = goal_mask_of(goals, f"{where} ({instruction!r})")
    expression = entry.get("expression")
    if expression is not None:
        if not isinstance(expression, str):
            raise TaskFileError(f"{where}: \"expression\" of {instruction!r} must be a string")
        try:
            selected = evaluate(parse(expression, ATTRIBUTES))
        except ExpressionError as err:
            raise TaskFileError(f"{where}: the expression of {instruction!r} is invalid: {err}") from None
        if selected == 0:
            raise TaskFileError(f"{where}: the expression {expression!r} of {instruction!r} selects no object")
        if mask is not None and mask != selected:
            raise TaskFileError(f"{where}: the goals and the expression of {instruction!r} disagree")
    return Task(" ".join(instruction.split()), expression, mask)


def goal_mask_of(goals, where: str = "goals") -> int:
    """The goal mask (18-bit int) of ``[[colour, type], ...]``, or a :class:`TaskFileError`
    naming ``where`` and the bad goal."""
    if not isinstance(goals, list) or not goals:
        raise TaskFileError(f"{where}: \"goals\" must be a non-empty list of [colour, type] pairs")
    mask = 0
    for n, goal in enumerate(goals, start=1):
        if not (isinstance(goal, list) and len(goal) == 2 and all(isinstance(x, str) for x in goal)):
            raise TaskFileError(f"{where}: goal {n} must be a [colour, type] pair, got {json.dumps(goal)}")
        colour, kind = goal
        if colour not in COLOURS:
            raise TaskFileError(f"{where}: goal {n} has the unknown colour {colour!r} "
                                f"(expected one of {', '.join(COLOURS)})")
        if kind not in TYPES:
            raise TaskFileError(f"{where}: goal {n} has the unknown type {kind!r} (expected one of {', '.join(TYPES)})")
        mask |= 1 << OBJECT_INDEX[colour, kind]
    return mask


class _Object(dict):
    """A JSON object of a task file, with the keys it gave more than once (which plain
    ``json.loads`` settles, in silence, for the last): :func:`task_of_entry` refuses them."""

    repeated: tuple[str, ...] = ()


def _object_of_pairs(pairs: list[tuple[str, object]]) -> _Object:
    obj = _Object(pairs)
    if len(obj) < len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                obj.repeated += (key,)
            seen.add(key)
    return obj


def _decode(text: str, path: Path, number: int | None = None):
    """The JSON value of ``text`` (line ``number`` of a JSONL file, or a whole JSON file), or a
    :class:`TaskFileError` naming the file and line: not JSON, an integer too long to convert, or
    lists and objects nested deeper than the decoder goes."""
    line: int | None
    try:
        return json.loads(text, object_pairs_hook=_object_of_pairs)
    except json.JSONDecodeError as err:
        problem, line = err.msg, number or err.lineno
    except RecursionError:
        problem, line = "nested too deeply", number
    except ValueError as err:                              # e.g. an integer of more than 4300 digits
        problem, line = str(err), number
    raise TaskFileError(f"{path}{'' if line is None else f', line {line}'}: not valid JSON: {problem}")


def _entries(text: str, path: Path) -> list[tuple[str, object]]:
    """``(where, JSON value)`` of each entry: of the list a ``.json`` file holds, or any file whose
    first line opens a value that goes on past it (a pretty-printed list); else of each line not
    blank (JSONL).  A pretty-printed object is refused with what JSONL wants; a multi-line value
    with a mistake, with the line of its first line and the line where the whole breaks."""
    lines = text.split("\n")                                   # not splitlines: U+2028 may be in a string
    jsonl = [(f"{path}, line {number}", line, number) for number, line in enumerate(lines, start=1) if line.strip()]
    if path.suffix.lower() == ".json":
        return _list_entries(_decode(text, path), path)
    if jsonl and _opens_a_value(jsonl[0][1]):
        try:
            data = json.loads(text, object_pairs_hook=_object_of_pairs)
        except json.JSONDecodeError as whole:
            try:
                _decode(jsonl[0][1], path, jsonl[0][2])
            except TaskFileError as err:
                raise TaskFileError(f"{err}; read as one JSON value over several lines, the file breaks at line "
                                    f"{whole.lineno}: {whole.msg}") from None
            raise
        except (ValueError, RecursionError):                   # read line by line below, each named
            pass
        else:
            if isinstance(data, dict):
                raise TaskFileError(f"{path}: holds one JSON object over several lines; JSONL holds one whole "
                                    "object a line (or give a list of objects in a .json file)")
            return _list_entries(data, path)
    return [(where, _decode(line, path, number)) for where, line, number in jsonl]


def _list_entries(data, path: Path) -> list[tuple[str, object]]:
    """``(where, entry)`` of each entry of a task file that is one JSON list."""
    if not isinstance(data, list):
        raise TaskFileError(f"{path}: a .json task file holds a list of tasks, got {type(data).__name__}")
    return [(f"{path}, entry {n}", entry) for n, entry in enumerate(data, start=1)]


def _opens_a_value(line: str) -> bool:
    """Whether ``line`` begins a JSON value that the line does not end (the first line of a
    pretty-printed list or object), not a whole value nor a mistake within the line."""
    try:
        json.loads(line)
    except json.JSONDecodeError as err:
        return err.pos >= len(line.rstrip())
    except (ValueError, RecursionError):
        return False
    return False


def load_tasks(path: str | Path) -> list[Task]:
    """The tasks of a JSON or JSONL task file, in file order; an exact repeat of an entry is
    kept once, an instruction given two different goal sets is an error."""
    path = Path(path)
    tasks: dict[str, tuple[Task, str]] = {}
    for where, entry in _entries(_read_text(path), path):
        task = task_of_entry(entry, where)
        if task.instruction in tasks:
            first, first_where = tasks[task.instruction]
            if first.goal_mask != task.goal_mask:
                raise TaskFileError(f"{where}: {task.instruction!r} is also at {first_where.rsplit(', ', 1)[1]} "
                                    "with another goal set")
            continue
        tasks[task.instruction] = (task, where)
    if not tasks:
        raise TaskFileError(f"{path}: holds no task")
    return [task for task, _ in tasks.values()]


def _read_text(path: Path) -> str:
    """A task file's text, UTF-8 with or without a byte-order mark, or a :class:`TaskFileError`
    naming the file and the problem (for bytes that are not UTF-8, their line)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise TaskFileError(f"{path}: no such task file") from None
    except OSError as err:
        raise TaskFileError(f"{path}: cannot be read: {err.strerror or err}") from None
    data = data.removeprefix(codecs.BOM_UTF8)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        wide = " (it looks like UTF-16: save it as UTF-8)" if data[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE) else ""
        line = data[:err.start].count(b"\n") + 1
        raise TaskFileError(f"{path}, line {line}: not UTF-8 (byte {data[err.start]:#04x}){wide}") from None


def family_tasks(spec: str) -> list[Task]:
    """The tasks of a family: ``paper`` (the 162), ``extended`` (:mod:`cerlla.domain.extended`),
    or the path of a task file; a name that is neither, and no file, is a :class:`TaskFileError`
    that names the families."""
    if spec == "paper":
        return list(TASKS)
    if spec == "extended":
        from cerlla.domain.extended import generate

        return [g.task for g in generate()]
    if _meant_as_a_name(spec):
        close = difflib.get_close_matches(spec.lower(), FAMILIES, n=1)
        guess = f" (did you mean {close[0]!r}?)" if close else ""
        raise TaskFileError(f"unknown family {spec!r}{guess}: expected {' or '.join(map(repr, FAMILIES))}, "
                            "or the path of a JSON/JSONL task file")
    return load_tasks(spec)


def split_tasks(family: str, mode: str, seed: int, task_numbers: str | None = None) -> tuple[list[Task], list[Task]]:
    """``(train, held_out)`` of a task family (:func:`family_tasks`): all its
    tasks and none, a seeded random half each, one of the extended family's fixed splits
    (``forms``, ``words``, ``random``), or (``task_numbers`` given, e.g. ``"150,144"``) those
    tasks of the family and none.  A ValueError if ``task_numbers`` comes with another split than
    ``all`` (it picks the tasks itself), or if the split leaves no training task."""
    from cerlla.domain.extended import split

    if task_numbers and mode != "all":
        raise ValueError(f"--task-ids picks the training tasks itself: give it with --tasks all, not --tasks {mode}")
    tasks = family_tasks(family)
    if task_numbers:
        return tasks_by_numbers(task_numbers, tasks), []
    if mode == "all":
        return tasks, []
    if mode == "half":
        if len(tasks) < 2:
            raise ValueError(f"--tasks half of {family}'s {len(tasks)} task leaves no training task: give a "
                             "family of two tasks or more, or --tasks all")
        order = np.random.default_rng(seed).permutation(len(tasks))
        half = len(tasks) // 2
        return [tasks[i] for i in sorted(order[:half])], [tasks[i] for i in sorted(order[half:])]
    if family != "extended":
        raise ValueError(f"--tasks {mode} is a split of the extended family; use --family extended "
                         "(or --tasks all/half)")
    return split(mode)
