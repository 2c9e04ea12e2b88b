"""Fuzzing: what a user or a language model hands cerlla gets a result or its documented error, never
another exception (issue 27, item 5).

* Expressions (:mod:`cerlla.domain.expression`): seeded random trees printed with random white space
  and redundant parentheses, long chains against :data:`MAX_LENGTH`, nests of ``(`` and ``~`` against
  :data:`MAX_DEPTH`, then mutated (characters of the grammar and from outside it, unicode, operand
  names; inserted, deleted, replaced, swapped, slices doubled, cut).  Text printed from a tree parses
  to exactly that tree, or raises the limit it breaks; any text parses to a tree whose length and
  operands are the text's tokens and which prints and parses back, or raises
  :class:`ExpressionError` naming a position in the text.  Replies of such lines go through
  :func:`extract_candidates`.
* Run files: ``examples.jsonl`` (:class:`ExampleStore`), ``state.json`` (:func:`read_state`) and task
  files ``.jsonl`` and ``.json`` (:func:`load_tasks`), of valid lines, mutated ones, random JSON, torn
  lines, binary garbage, blank lines, nesting deeper than the JSON decoder goes, integers too long to
  convert, raw U+2028 in strings, CRLF.  A file of valid lines loads to what it holds; a bad one raises
  the loader's documented error (a ValueError naming the file and the line; a :class:`TaskFileError`
  naming the file and the line or entry), and the line it names is one the generator broke.
* The command line: argv from the real parser's commands and flags and junk parse (to a config), or
  end in ``SystemExit(2)`` with a message on stderr that names what is wrong, or in help for ``-h``.

The generators are shared by both tiers: the fast one checks 2,000 expressions and 2,000 run files,
the slow one (other seeds) 100,000 and 12,000.  Each case is named by its seed and number.
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import math
import random
import re
import string
import time
from collections import Counter
from collections.abc import Callable
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from cerlla.domain.attributes import ALL_GOALS, ATTRIBUTES
from cerlla.domain.expression import (
    MAX_DEPTH,
    MAX_LENGTH,
    SYMBOLS,
    And,
    Expr,
    ExpressionError,
    Not,
    Or,
    Var,
    evaluate,
    extract_candidates,
    length,
    operands_of,
    parse,
    to_string,
)
from cerlla.domain.families import TaskFileError, load_tasks
from cerlla.domain.tasks import TASKS
from cerlla.parser.run import STATE_DEFAULTS, STATE_TYPES, read_state
from cerlla.parser.store import ExampleStore

FAST, SLOW_EXPRESSIONS, SLOW_FILES = 2_000, 100_000, 12_000
NAMES = SYMBOLS + ATTRIBUTES
MAP = dict(zip(SYMBOLS, ATTRIBUTES))
SPACES = ("", "", " ", " ", "  ", "\t", "\n", "\u00a0", "\u3000")
"""White space between tokens (all of it ``str.isspace``, as the grammar's is)."""
GRAMMAR = "~&|() _" + string.ascii_letters + string.digits
SURROGATE = "\ud800"
"""A lone surrogate: a str may hold one, UTF-8 text may not."""
FOREIGN = "+-!^*,.;:'\"[]{}<>=/\\@#$%?`\x00\x7f\x0b\u200b\u2028\u0085\u00e9\u2227\u2228\u00ac\u2192\uff33\U0001f600" + SURROGATE
"""Characters from outside the grammar: punctuation, controls, logic signs, a full-width S, an emoji, a lone surrogate."""
ENCODABLE = (GRAMMAR + FOREIGN).replace(SURROGATE, "")
PIECES = NAMES + ("Symbol_9", "Symbol_", "symbol_0", "RED", "~", "&", "|", "(", ")", "()", "&&", "||", "~~")
MARKERS = ("", "", "- ", "* ", "\u2022 ", "1. ", "2) ", "3: ")
"""The list markers :func:`extract_candidates` takes off a reply's lines."""
_RANK = {Or: 1, And: 2, Not: 3, Var: 4}
_TOKENS = re.compile(r"[A-Za-z_][A-Za-z0-9_]*|[~&|]")
"""The grammar's operand and operator tokens (a tree's :func:`length` counts them; parentheses it does not)."""


def checked(what: str, shown: object, check: Callable, *args):
    """``check(*args)``, with any failure re-raised naming ``what`` (seed and case) and ``shown`` (the input)."""
    try:
        return check(*args)
    except Exception as err:
        raise AssertionError(f"{what}: {shown!r}"[:600]) from err


# ---------------------------------------------------------------- expressions

def random_tree(rng: random.Random, depth: int) -> Expr:
    """A random tree at most ``depth`` operators deep, over the symbols and the attribute names."""
    roll = rng.random()
    if depth == 0 or roll < 0.25:
        return Var(rng.choice(NAMES))
    if roll < 0.45:
        return Not(random_tree(rng, depth - 1))
    return (And if roll < 0.75 else Or)(random_tree(rng, depth - 1), random_tree(rng, depth - 1))


def render(node: Expr, rng: random.Random, extra: float) -> tuple[str, int]:
    """Text that parses to ``node`` (random white space; redundant parentheses with chance ``extra``)
    and the depth the parser meets in it: the most ``(`` and ``~`` around one operand."""
    if isinstance(node, Var):
        return node.name, 0
    if isinstance(node, Not):
        text, depth = _operand(node.operand, 3, rng, extra)
        return "~" + rng.choice(SPACES) + text, depth + 1
    rank = _RANK[type(node)]
    (left, left_depth), (right, right_depth) = _operand(node.left, rank, rng, extra), _operand(node.right, rank + 1, rng, extra)
    op = "&" if isinstance(node, And) else "|"
    return f"{left}{rng.choice(SPACES)}{op}{rng.choice(SPACES)}{right}", max(left_depth, right_depth)


def _operand(node: Expr, rank: int, rng: random.Random, extra: float) -> tuple[str, int]:
    """``node`` rendered where the grammar needs a rank of at least ``rank``: in parentheses if its own
    is lower, or by chance ``extra``."""
    text, depth = render(node, rng, extra)
    if _RANK[type(node)] < rank or rng.random() < extra:
        return f"({rng.choice(SPACES)}{text}{rng.choice(SPACES)})", depth + 1
    return text, depth


def mutate(text: str, rng: random.Random) -> str:
    """``text`` after 1-5 random edits: a character or operand name inserted or put in place of one,
    characters deleted or swapped, a slice doubled, the text cut."""
    for _ in range(rng.randint(1, 5)):
        i, roll = rng.randint(0, len(text)), rng.random()
        piece = rng.choice(GRAMMAR if roll < 0.5 else FOREIGN if roll < 0.75 else PIECES)
        edit = rng.randrange(6)
        if edit == 0:
            text = text[:i] + piece + text[i:]
        elif edit == 1:
            text = text[:i] + text[i + rng.randint(1, 3):]
        elif edit == 2:
            text = text[:i] + piece + text[i + 1:]
        elif edit == 3 and i + 1 < len(text):
            text = text[:i] + text[i + 1] + text[i] + text[i + 2:]
        elif edit == 4:
            j = rng.randint(i, len(text))
            text = text[:j] + text[i:j] + text[j:]
        else:
            text = text[:i] if rng.random() < 0.5 else text[i:]
    return text


def expression_case(rng: random.Random) -> tuple[str, tuple[Expr, int] | None]:
    """One input for the parser, and (for text printed from a tree) the tree and its depth."""
    roll = rng.random()
    if roll < 0.30:                                        # a tree, with 1 leaf to 64
        tree = random_tree(rng, rng.randint(0, 6))
        return _printed(tree, rng, 0.1)
    if roll < 0.35:                                        # a chain of & and |, to the length limit and past it
        tree = Var(rng.choice(NAMES))
        for _ in range(rng.randint(10, 140)):
            tree = rng.choice((And, Or))(tree, Var(rng.choice(NAMES)))
        text, expected = _printed(tree, rng, 0.02)
        return ("".join(text.split()) if rng.random() < 0.5 else text), expected   # no white space: the same tree
    if roll < 0.40:                                        # a nest of ~ and (, to the depth limit and past it
        tree = Var(rng.choice(NAMES))
        for _ in range(rng.randint(0, 80)):
            tree = Not(tree)
        text, (tree, depth) = _printed(tree, rng, rng.random() * 0.6)
        wraps = rng.randint(0, 40)
        return "(" * wraps + text + ")" * wraps, (tree, depth + wraps)
    if roll < 0.90:
        return mutate(render(random_tree(rng, rng.randint(0, 5)), rng, 0.1)[0], rng), None
    if roll < 0.98:                                        # noise
        alphabet = rng.choice((GRAMMAR, FOREIGN, GRAMMAR + FOREIGN))
        return "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 60))), None
    piece = render(random_tree(rng, 4), rng, 0.1)[0] + rng.choice((" & ", "|", "((", "~"))
    return piece * rng.randint(1, 100_000 // len(piece)), None   # very long: up to 100,000 characters


def _printed(tree: Expr, rng: random.Random, extra: float) -> tuple[str, tuple[Expr, int]]:
    """:func:`render`'s text of ``tree`` with the tree and the depth it has in that text."""
    text, depth = render(tree, rng, extra)
    return text, (tree, depth)


def assert_names_a_position(err: ExpressionError, text: str) -> None:
    """The documented error: a position within ``text``, named in the message."""
    assert err.text == text and 0 <= err.position <= len(text), (err.position, len(text))
    assert f" at position {err.position} in " in str(err), str(err)


def check_expression(text: str, expected: tuple[Expr, int] | None) -> str:
    """Parse ``text`` and check the outcome (see the module's docstring); ``expected``: the tree
    ``text`` was printed from and its depth.  The outcome's name: ``parsed`` or the error's kind."""
    limit = None if expected is None else (f"longer than {MAX_LENGTH}" if len(text) > MAX_LENGTH
                                           else f"deeper than {MAX_DEPTH}" if expected[1] > MAX_DEPTH else None)
    try:
        tree = parse(text)
    except ExpressionError as err:
        assert_names_a_position(err, text)
        assert expected is None or limit is not None and limit in err.problem, (expected, str(err))
        return re.sub(r"'.*'|(?<=position )\d+", "_", err.problem)
    assert expected is None or limit is None and tree == expected[0], (expected, limit)
    tokens = _TOKENS.findall(text)
    assert length(tree) == len(tokens) and operands_of(tree) == set(tokens) - {"~", "&", "|"}
    assert 0 <= evaluate(tree, MAP) <= ALL_GOALS
    if operands_of(tree) & set(SYMBOLS):
        with pytest.raises(KeyError, match="has no attribute in the symbol map"):
            evaluate(tree)
    if operands_of(tree) <= set(SYMBOLS):
        assert parse(text, SYMBOLS) == tree
    else:
        with pytest.raises(ExpressionError, match="unknown symbol") as err:
            parse(text, SYMBOLS)
        assert_names_a_position(err.value, text)
    printed = to_string(tree)
    if len(printed) <= MAX_LENGTH:
        assert parse(printed) == tree, printed
        return "parsed"
    with pytest.raises(ExpressionError, match=f"longer than {MAX_LENGTH}"):   # reported: " & " is longer than "&"
        parse(printed)
    return f"parsed, printed longer than {MAX_LENGTH}"


def reply_of(texts: list[str], rng: random.Random) -> str:
    """A language model's reply holding ``texts``: a JSON list, brackets deeper than JSON goes, an
    integer too long to convert, or lines with list markers, quotes and trailing commas."""
    roll = rng.random()
    if roll < 0.2:
        return json.dumps(texts, ensure_ascii=rng.random() < 0.5)
    if roll < 0.25:
        return "[" * rng.randint(500, 5000) + texts[0]
    if roll < 0.3:
        return "[" + "1" * rng.randint(4000, 6000) + "]\n" + texts[0]
    lines = []
    for text in texts:
        quote = rng.choice(("", "", '"', "'", "`"))
        lines.append(rng.choice(MARKERS) + quote + text + quote + rng.choice(("", ",", ";")))
    return "\n".join(lines)


def check_reply(reply: str) -> str:
    """:func:`extract_candidates` gives strings, each of which parses or raises the documented error."""
    candidates = extract_candidates(reply)
    assert isinstance(candidates, list) and all(isinstance(c, str) for c in candidates)
    for candidate in candidates:
        check_expression(candidate, None)
    return "reply"


def expression_batch(seed: int, count: int) -> Counter:
    """``count`` expressions from ``seed``, checked (:func:`check_expression`); every fifth group of
    five also sent through :func:`extract_candidates` as a reply.  The outcomes, counted."""
    rng, outcomes, start = random.Random(seed), Counter(), time.perf_counter()
    texts: list[str] = []
    for n in range(count):
        text, expected = expression_case(rng)
        outcomes[checked(f"seed {seed}, expression {n}", text, check_expression, text, expected)] += 1
        texts.append(text)
        if len(texts) == 5:
            if n % 25 == 24:
                reply = reply_of(texts, rng)
                outcomes[checked(f"seed {seed}, reply {n}", reply, check_reply, reply)] += 1
            texts = []
    print(f"{count} expressions (seed {seed}) in {time.perf_counter() - start:.1f} s: {dict(outcomes.most_common())}")
    parsed = sum(n for kind, n in outcomes.items() if kind.startswith("parsed"))
    assert parsed > count // 5 and count - parsed > count // 5                     # the generator makes both
    assert any(f"longer than {MAX_LENGTH}" in kind for kind in outcomes)
    assert any(f"deeper than {MAX_DEPTH}" in kind for kind in outcomes)
    return outcomes


def test_fuzzed_expressions_fast():
    """2,000 expressions (and the replies made of them) raise only :class:`ExpressionError`."""
    expression_batch(seed=0, count=FAST)


@pytest.mark.slow
def test_fuzzed_expressions_slow():
    """100,000 expressions (and the replies made of them) raise only :class:`ExpressionError`."""
    expression_batch(seed=1, count=SLOW_EXPRESSIONS)


@pytest.mark.parametrize("opener", ["(", "~", "(~", "~("])
def test_the_parser_takes_nesting_to_max_depth_and_refuses_deeper_with_its_error(opener):
    """Every nest that fits the length limit: depth ``MAX_DEPTH`` (64) parses, deeper raises
    :class:`ExpressionError` at the 65th ``(`` or ``~`` (or the operand) -- never a RecursionError, as the
    parser's recursion stops at 64 levels (about 200 Python frames)."""
    for n in range(MAX_LENGTH // len(opener) + 2):
        text = opener * n + "red" + ")" * (opener.count("(") * n)
        depth = len(opener) * n
        if len(text) > MAX_LENGTH:
            with pytest.raises(ExpressionError, match=f"longer than {MAX_LENGTH}"):
                parse(text)
        elif depth > MAX_DEPTH:
            with pytest.raises(ExpressionError, match=f"deeper than {MAX_DEPTH}") as err:
                parse(text)
            assert err.value.position == MAX_DEPTH + 1                 # the 65th token, as every token here is one character
        else:
            assert operands_of(parse(text)) == {"red"}


# ---------------------------------------------------------------- run files and task files

VALID, BAD, UNKNOWN, BLANK, TORN = "valid", "bad", "unknown", "blank", "torn"
"""What the generator made a line: one the loader must accept, one it must refuse, either, nothing,
a valid line cut short (refused, unless it ends a store without a newline: then dropped and said)."""
NO_VALUE = object()
"""The value of a line that is no JSON value (garbage, a torn line, a blank)."""
KEYS = ("instruction", "expression", "goals", "success", "env_steps", "config", "counter", "episodes", "other", "")
SCALARS = (None, True, False, 0, -1, 1, 3, 2**63, 0.5, -0.0, 1e308, math.nan, math.inf, "", "x", "red", "Symbol_3",
           "Symbol_3 &", "\u2028", "\ud7ff\u00e9", [], {})


class Line(NamedTuple):
    """One generated line: its bytes, what the generator made it (:data:`VALID` ...), its JSON value."""

    raw: bytes
    tag: str
    value: object = NO_VALUE


class FuzzFile(NamedTuple):
    """One generated file."""

    lines: list[Line]
    """The lines, or the entries of a ``.json`` task file."""
    raw: bytes
    corrupt: bool = False
    """Whether the ``.json`` task file is broken as a whole (not JSON, not a list)."""


def random_json(rng: random.Random, depth: int = 3):
    """A random JSON value: scalars of every type, lists and objects with the run files' keys and junk."""
    roll = rng.random()
    if depth == 0 or roll < 0.5:
        return rng.choice(SCALARS) if roll < 0.45 else "".join(rng.choice(ENCODABLE) for _ in range(rng.randint(0, 8)))
    if roll < 0.75:
        return [random_json(rng, depth - 1) for _ in range(rng.randint(0, 3))]
    return {rng.choice(KEYS): random_json(rng, depth - 1) for _ in range(rng.randint(0, 4))}


def json_line(value, tag: str, rng: random.Random) -> Line:
    """``value`` as a JSON line (non-ASCII characters escaped or, half the time, raw UTF-8)."""
    return Line(json.dumps(value, ensure_ascii=rng.random() < 0.5).encode(), tag, value)


def junk_line(rng: random.Random) -> Line:
    """Random JSON, binary garbage, a blank line, nesting deeper than the JSON decoder goes, an
    integer too long to convert."""
    roll = rng.randrange(6)
    if roll == 0:
        return json_line(random_json(rng), UNKNOWN, rng)
    if roll == 1:
        garbage = rng.randbytes(rng.randint(1, 40)).replace(b"\n", b"").replace(b"\r", b"")
        return Line(garbage, UNKNOWN)
    if roll == 2:
        return Line(rng.choice((b"", b"  ", b"\t", b" \x0c ")), BLANK)
    if roll == 3:                                          # never closed: like a torn line
        return Line(rng.choice((b"[", b'{"a": ')) * rng.randint(500, 5000), TORN)
    if roll == 4:
        deep = rng.randint(100, 3000)
        return Line(b'{"instruction": "deep", "goals": ' + b"[" * deep + b"]" * deep + b', "expression": []}', BAD)
    return Line(b'{"env_steps": ' + b"7" * rng.randint(4301, 6000) + b"}", BAD)


def torn(line: Line, rng: random.Random) -> Line:
    """``line`` cut short, as a kill during an append leaves it."""
    return Line(line.raw[:rng.randint(1, len(line.raw) - 1)], TORN)


def assemble(lines: list[Line], rng: random.Random) -> bytes:
    """The file of ``lines``: LF or CRLF, most often with a last newline."""
    end = rng.choice((b"\n", b"\n", b"\r\n"))
    body = end.join(line.raw for line in lines)
    return body + end if lines and rng.random() < 0.7 else body


def spaced(instruction: str, rng: random.Random) -> str:
    """``instruction`` with each space made random white space (tabs, U+2028, no-break spaces); a
    task file's instruction is read as its words joined by single spaces."""
    return rng.choice(("", " ")) + "".join(c if c != " " else rng.choice((" ", " ", "  ", "\t", "\u2028", "\u00a0"))
                                           for c in instruction)


def example_value(rng: random.Random) -> dict:
    """A valid line of ``examples.jsonl``."""
    return {"instruction": spaced(rng.choice(TASKS).instruction, rng) if rng.random() < 0.9 else "pick up \u00e9\u2028",
            "expression": render(random_tree(rng, 3), rng, 0.1)[0], "success": rng.choice((1.0, 0.96, 1, 0, rng.random())),
            "env_steps": rng.randint(0, 10**7)}


WRONG = {"instruction": (3, None, ["x"]), "expression": (1, None, {}), "success": ("1.0", True, None, [1]),
         "env_steps": (1.5, True, "3", None)}
"""Values of the wrong type for each field of an example."""


def store_line(rng: random.Random) -> Line:
    """A line of ``examples.jsonl``: valid, with a field dropped, added, of the wrong type or its
    expression mutated, wrapped in a list, torn, or junk."""
    roll, value = rng.random(), example_value(rng)
    if roll < 0.45:
        return json_line(value, VALID, rng)
    if roll < 0.65:
        key, edit = rng.choice(list(WRONG)), rng.randrange(5)
        if edit == 0:
            del value[key]
        elif edit == 1:
            value[rng.choice(("other", "goals", ""))] = 1
        elif edit == 2:
            value[key] = rng.choice(WRONG[key])
        elif edit == 3:
            value = [value]
        else:
            value["expression"] = mutate(value["expression"], rng).replace(SURROGATE, "")
            return json_line(value, UNKNOWN, rng)
        return json_line(value, BAD, rng)
    if roll < 0.75:
        return torn(json_line(value, VALID, rng), rng)
    return junk_line(rng)


def check_store(path: Path, file: FuzzFile) -> str:
    """``ExampleStore`` loads what the valid lines hold (of two for one instruction, the first
    shortest), drops and reports a torn last line, or raises a ValueError naming the file and a line
    the generator broke."""
    lines, reports = file.lines, []
    try:
        store = ExampleStore(path, report=reports.append)
    except ValueError as err:
        where = re.fullmatch(rf"{re.escape(str(path))}, line (\d+): not a verified example \(.+\)", str(err), re.S)
        assert where, str(err)
        assert lines[int(where[1]) - 1].tag in (BAD, UNKNOWN, TORN), str(err)
        return "ValueError"
    tags = [line.tag for line in lines]
    last_cut = not file.raw.endswith(b"\n")
    assert BAD not in tags and TORN not in tags[:-1] and (last_cut or TORN not in tags), tags
    if reports:
        assert reports == [f"{path}, line {len(lines)}: a torn last line (an append cut short) was dropped"]
        assert last_cut and tags[-1] in (TORN, UNKNOWN)
        assert ExampleStore(path, report=reports.append).examples == store.examples and len(reports) == 1
    assert tags[-1:] != [TORN] or reports
    if UNKNOWN not in tags:
        kept: dict[str, dict] = {}
        for line in lines:
            if line.tag == VALID:
                old = kept.get(line.value["instruction"])
                if old is None or length(parse(line.value["expression"])) < length(parse(old["expression"])):
                    kept[line.value["instruction"]] = {"vouched": False, **line.value}   # written only when true
        assert {i: asdict(e) for i, e in store.examples.items()} == kept
    return "loaded"


def store_file(rng: random.Random) -> FuzzFile:
    """An ``examples.jsonl`` of 0-8 lines."""
    lines = [store_line(rng) for _ in range(rng.randint(0, 8))]
    return FuzzFile(lines, assemble(lines, rng))


def state_value(rng: random.Random) -> dict:
    """A valid ``state.json``, sometimes without the keys a run saved before they existed lacks."""
    def value_of(kind):
        kind = rng.choice(kind) if isinstance(kind, tuple) else kind
        if kind is dict:
            return {f"k{n}": random_json(rng, 2) for n in range(rng.randint(0, 3))}
        if kind is list:
            return [random_json(rng, 2) for _ in range(rng.randint(0, 3))]
        if kind is str:
            return "".join(rng.choice("0123456789abcdef") for _ in range(64))
        return rng.randint(0, 10**9) if kind is int else rng.uniform(0, 1e5)

    value = {key: value_of(kind) for key, kind in STATE_TYPES.items() if key not in STATE_DEFAULTS or rng.random() < 0.7}
    if "word_record" in value:                             # [right marks, wrong marks], or none yet
        value["word_record"] = rng.choice(([], [{f"w{n}": rng.randint(0, 9) for n in range(rng.randint(0, 3))}
                                                for _ in range(2)]))
    return value


UNDECODABLE_STATES = (b"[" * 5000, b'{"episodes": ' + b"7" * 5000 + b"}")
"""``state.json`` contents the JSON decoder itself gives up on (nesting deeper than it goes:
RecursionError; an integer of 5000 digits: a bare ValueError), which :func:`read_state` must still
refuse naming the file."""


def state_file(rng: random.Random) -> FuzzFile:
    """A ``state.json``: valid, with a key dropped, added or of the wrong type, torn, random JSON,
    garbage, empty, behind a byte-order mark (one "line": the whole file)."""
    roll, value = rng.random(), state_value(rng)
    if roll < 0.35:
        line = json_line(value, VALID, rng)
    elif roll < 0.65:
        key, edit, tag = rng.choice([k for k in STATE_TYPES if k not in STATE_DEFAULTS]), rng.randrange(4), BAD
        if edit == 0:
            del value[key]
        elif edit == 1:
            value[rng.choice(("other", "instruction", ""))] = 1
        elif edit == 2:
            value[key] = rng.choice((True, "3", [1] if STATE_TYPES[key] is not list else {}))
        else:
            value[key], tag = random_json(rng), UNKNOWN
        line = json_line(value, tag, rng)
    elif roll < 0.75:
        line = torn(json_line(value, VALID, rng), rng)
    elif roll < 0.9:
        line = json_line(random_json(rng), UNKNOWN, rng)
    else:
        junk = (rng.randbytes(rng.randint(0, 40)), b"", b"\xef\xbb\xbf" + json.dumps(value).encode(), *UNDECODABLE_STATES)
        line = Line(rng.choice(junk), UNKNOWN)
    return FuzzFile([line], line.raw)


def check_state(path: Path, file: FuzzFile) -> str:
    """``read_state`` returns a valid state (with the defaults of keys it lacks) or raises a
    ValueError naming the file."""
    [line] = file.lines
    try:
        state = read_state(path)
    except ValueError as err:
        assert str(path) in str(err) and line.tag != VALID, (line.tag, str(err))
        return "ValueError"
    assert line.tag in (VALID, UNKNOWN)
    if line.tag == VALID:
        assert json.dumps(state, sort_keys=True) == json.dumps({**STATE_DEFAULTS, **line.value}, sort_keys=True)
    return "loaded"


TASK_OF = {t.instruction: t for t in TASKS}
BAD_ENTRIES = ({"other": 1}, {"instruction": ""}, {"instruction": " \u2028 "}, {"instruction": 3}, {"instruction": None},
               {"goals": []}, {"goals": "red key"}, {"goals": [["red"]]}, {"goals": [["pink", "key"]]}, {"goals": [["red", "car"]]},
               {"goals": [[1, 2]]}, {"goals": [["red", "key"], "x"]}, {"goals": {}},
               {"expression": 5}, {"expression": []}, {"expression": True}, {"expression": "red & ~red"},
               {"expression": "key & ball"}, {"expression": "Symbol_0"}, {"expression": "red &"}, {"expression": "(red"})
"""Fields that make any task entry bad (put into a valid one)."""


def task_entry(rng: random.Random, task=None) -> dict:
    """A valid task entry: by goals, by expression (printed anew), by both, by goals beside a
    null expression, or by an expression beside null goals."""
    task = task or rng.choice(TASKS)
    entry: dict = {"instruction": spaced(task.instruction, rng)}
    form = rng.randrange(5)
    if form in (0, 2, 3):
        entry["goals"] = rng.sample([list(g) for g in task.goals], len(task.goals))
    if form in (1, 2, 4):
        entry["expression"] = render(parse(task.expression), rng, 0.1)[0]
    if form == 3:
        entry["expression"] = None
    if form == 4:
        entry["goals"] = None
    return entry


def task_line(rng: random.Random, valid: list[str], number: int) -> Line:
    """A line of a task file: valid; with a bad field; with no goals nor expression; whose goals and
    expression disagree; giving an instruction of an earlier line another goal set; with its
    expression mutated (under a new instruction: it may be valid); torn; or junk."""
    roll, (a, b) = rng.random(), rng.sample(TASKS, 2)
    if roll < 0.5 or 0.65 <= roll < 0.72 and (a.goal_mask == b.goal_mask or not valid):
        valid.append(a.instruction)
        return json_line(task_entry(rng, a), VALID, rng)
    entry = task_entry(rng)
    if roll < 0.6:
        return json_line({**entry, **rng.choice(BAD_ENTRIES)}, BAD, rng)
    if roll < 0.65:
        return json_line({"instruction": entry["instruction"], **rng.choice(({}, {"expression": None}, {"goals": None},
                                                                   {"goals": None, "expression": None}))}, BAD, rng)
    if roll < 0.72:
        if rng.random() < 0.5:
            return json_line({"instruction": a.instruction, "goals": [list(g) for g in a.goals], "expression": b.expression},
                             BAD, rng)
        task = TASK_OF[rng.choice(valid)]
        other = a if a.goal_mask != task.goal_mask else b
        return json_line({"instruction": spaced(task.instruction, rng), "goals": [list(g) for g in other.goals]}, BAD, rng)
    if roll < 0.82:
        expression = mutate(render(parse(rng.choice(TASKS).expression), rng, 0.1)[0], rng).replace(SURROGATE, "")
        return json_line({"instruction": f"fuzzed task {number}", "expression": expression}, UNKNOWN, rng)
    if roll < 0.86:
        return torn(json_line(entry, VALID, rng), rng)
    return junk_line(rng)


def jsonl_tasks_file(rng: random.Random) -> FuzzFile:
    """A JSONL task file of 0-6 lines."""
    valid: list[str] = []
    lines = [task_line(rng, valid, n) for n in range(rng.randint(0, 6))]
    return FuzzFile(lines, assemble(lines, rng))


def json_tasks_file(rng: random.Random) -> FuzzFile:
    """A JSON task file: a list of 0-6 entries as :func:`task_line` makes them, or (one in five)
    broken as a whole: cut short, not a list, garbage, nesting deeper than the decoder goes, an
    integer too long.  One whole file in ten stands behind a byte-order mark, which is read past."""
    valid: list[str] = []
    entries = [line for line in (task_line(rng, valid, n) for n in range(rng.randint(0, 6))) if line.value is not NO_VALUE]
    text = json.dumps([line.value for line in entries], ensure_ascii=rng.random() < 0.5, indent=rng.choice((None, 1)))
    if rng.random() < 0.8:
        return FuzzFile(entries, (b"\xef\xbb\xbf" if rng.random() < 0.1 else b"") + text.encode())
    broken = (text[:rng.randint(0, len(text) - 1)].encode(), json.dumps({"tasks": text}).encode(),
              rng.randbytes(rng.randint(1, 40)), b"[" * rng.randint(500, 5000), b"[" + b"7" * 5000 + b"]")
    return FuzzFile(entries, rng.choice(broken), corrupt=True)


def check_tasks(path: Path, file: FuzzFile) -> str:
    """``load_tasks`` gives the valid entries' tasks, each once, in file order, with their goal sets;
    or raises a :class:`TaskFileError` naming the file and a line (entry) the generator broke."""
    tags = [line.tag for line in file.lines]
    try:
        tasks = load_tasks(path)
    except TaskFileError as err:
        message = str(err)
        where = re.match(rf"{re.escape(str(path))}(?:, (line|entry) (\d+))?[: ]", message)
        assert where, message
        if message.endswith(": holds no task"):
            assert VALID not in tags and not file.corrupt, message
        elif file.corrupt:
            assert where[1] != "entry", message
        elif where[1]:
            assert tags[int(where[2]) - 1] in (BAD, UNKNOWN, TORN), message
        else:
            raise AssertionError(f"names no line of a file that is not broken as a whole: {message}") from err
        return "TaskFileError"
    assert not file.corrupt and BAD not in tags and TORN not in tags, tags
    if UNKNOWN not in tags:
        expected = dict.fromkeys(" ".join(line.value["instruction"].split()) for line in file.lines if line.tag == VALID)
        assert [(t.instruction, t.goal_mask) for t in tasks] == [(i, TASK_OF[i].goal_mask) for i in expected]
    return "loaded"


RUN_FILES: dict[str, tuple[Callable[[random.Random], FuzzFile], Callable[[Path, FuzzFile], str]]] = {
    "examples.jsonl": (store_file, check_store), "state.json": (state_file, check_state),
    "tasks.jsonl": (jsonl_tasks_file, check_tasks), "tasks.json": (json_tasks_file, check_tasks)}
"""Each run file or task file fuzzed: its generator and its check."""


def run_file_batch(folder: Path, seed: int, count: int) -> Counter:
    """``count`` run files and task files from ``seed``, in turn of :data:`RUN_FILES`, written to one
    path each in ``folder`` and checked.  The outcomes, counted."""
    rng, outcomes, start = random.Random(seed), Counter(), time.perf_counter()
    for n in range(count):
        name = list(RUN_FILES)[n % len(RUN_FILES)]
        make, check = RUN_FILES[name]
        file, path = make(rng), folder / name
        path.unlink(missing_ok=True)                       # a new file: truncating one makes ext4 flush it on close
        path.write_bytes(file.raw)
        outcomes[name, checked(f"seed {seed}, file {n}", file.raw, check, path, file)] += 1
    print(f"{count} run files (seed {seed}) in {time.perf_counter() - start:.1f} s: {dict(sorted(outcomes.items()))}")
    each = count // len(RUN_FILES)
    for name in RUN_FILES:                                 # the generator makes good files and bad ones
        assert each // 20 < outcomes[name, "loaded"] < each - each // 20, name
    return outcomes


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A folder whose name holds ", " (as the loaders' ``{file}, line {n}`` does) and a non-ASCII letter."""
    path = tmp_path / "run files, fuzzed \u00e9"
    path.mkdir()
    return path


def test_fuzzed_run_files_fast(folder):
    """2,000 run files and task files raise only their loaders' documented errors."""
    run_file_batch(folder, seed=0, count=FAST)


@pytest.mark.slow
def test_fuzzed_run_files_slow(folder):
    """12,000 run files and task files (3,000 of each kind) raise only their loaders' documented errors."""
    run_file_batch(folder, seed=1, count=SLOW_FILES)


@pytest.mark.parametrize("content", UNDECODABLE_STATES, ids=["deep-nesting", "5000-digit-integer"])
def test_read_state_names_the_file_of_any_json_it_cannot_decode(tmp_path, content):
    """:data:`UNDECODABLE_STATES`: a ValueError naming the file, not the decoder's own exception."""
    path = tmp_path / "state.json"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=re.escape(str(path))):
        read_state(path)


# ---------------------------------------------------------------- the command line

@functools.cache
def cli() -> tuple[argparse.ArgumentParser, dict[tuple[str, ...], list[argparse.Action]]]:
    """The real parser, and each command (``("learn",)``, ``("bench", "env")``, ...) with its actions."""
    from cerlla.cli import build_parser

    parser, commands = build_parser(), {}

    def walk(node: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = [a for a in node._actions if isinstance(a, argparse._SubParsersAction)]
        for sub in subs:
            for name, child in sub.choices.items():
                walk(child, path + (name,))
        if not subs:
            commands[path] = [a for a in node._actions if not isinstance(a, argparse._HelpAction)]

    walk(parser, ())
    return parser, commands


JUNK = st.text(max_size=8) | st.sampled_from(
    ("", "-", "--", "---", "-x", "--nope", "=", "-1", "0", "1e999", "inf", "-inf", "nan", "1" * 5000, "\u0663", "1_000",
     " 7 ", "0x10", "--no-json", "--json=1", "-h", "--he", "runs/x", "\u2028"))
"""Tokens from nowhere: empty, dashes, numbers argparse or Python read oddly, an Arabic-Indic 3, help."""


def values_of(action: argparse.Action) -> st.SearchStrategy[str]:
    """Values for ``action``: its choices, numbers of its type (in bounds or not), or junk."""
    kind = getattr(action.type, "__name__", None)
    if action.choices:
        good = st.sampled_from(list(action.choices))
    elif kind == "int":
        good = st.integers(-3, 10**6).map(str)
    elif kind == "float":
        good = st.floats(allow_nan=True, allow_infinity=True).map(repr)
    else:
        good = st.text(max_size=12)
    return st.one_of(good, good, good, JUNK)               # a good value three times in four


@st.composite
def argvs(draw) -> list[str]:
    """An argv: a real command (or part of one, or junk), then up to 6 of its flags with values
    (as ``--flag value``, ``--flag=value``, abbreviated, without the value), other commands' flags,
    positionals, junk."""
    _, commands = cli()
    path = draw(st.sampled_from(sorted(commands)))
    argv = list(path[:draw(st.integers(0, len(path)))]) if draw(st.integers(0, 9)) == 0 else list(path)
    if draw(st.integers(0, 19)) == 0:
        argv.insert(draw(st.integers(0, len(argv))), draw(JUNK))
    everyone = sorted({a for actions in commands.values() for a in actions}, key=lambda a: a.dest)
    for _ in range(draw(st.integers(0, 6))):
        roll = draw(st.integers(0, 9))                    # 0-6: its own flag, 7: another command's, 8: abbreviated, 9: junk
        action = draw(st.sampled_from(everyone if roll == 7 else commands[path]))
        if roll == 9:
            argv.append(draw(JUNK))
        elif not action.option_strings:
            argv.append(draw(values_of(action)))
        else:
            flag = draw(st.sampled_from(action.option_strings))
            flag = flag[:draw(st.integers(3, len(flag)))] if roll == 8 else flag
            form = draw(st.sampled_from((0, 0, 0, 1, 1, 2))) if action.nargs != 0 else 2
            value = draw(values_of(action))
            argv += [[flag, value], [f"{flag}={value}"], [flag]][form]
    return argv


def test_cli_flags_sampled_are_real():
    """The argv generator draws on the parser as it is: every command, each with flags of each kind."""
    _, commands = cli()
    assert {("learn",), ("pretrain",), ("bench", "env"), ("parse",)} <= set(commands)
    kinds = {getattr(a.type, "__name__", None) for actions in commands.values() for a in actions}
    assert {"int", "float", "str"} <= kinds


@settings(max_examples=400, deadline=None)
@given(argvs())
def test_fuzzed_command_lines_parse_or_exit_2_naming_the_problem(argv):
    """An argv parses to a command whose config builds, or ends in ``SystemExit(2)`` with
    ``cerlla ...: error: ...`` on stderr naming a token or flag (or what is required), or (``-h``) in help."""
    from cerlla.config import config_from_args

    parser, commands = cli()
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            args = parser.parse_args(argv)
        except SystemExit as exit:
            code = exit.code
        else:
            code = None
    event(f"exit {code}")
    if code is None:
        assert isinstance(config_from_args(args._config_cls, args), args._config_cls) and not err.getvalue()
    elif code == 0:
        assert any(t.startswith("-h") or len(t) > 2 and "--help".startswith(t) for t in argv) and "usage:" in out.getvalue()
    else:
        assert code == 2, code
        said = re.search(r"^cerlla(?: \S+)*: error: (.*)", err.getvalue(), re.M | re.S)   # a token may hold a newline
        assert said and err.getvalue().startswith("usage: cerlla"), err.getvalue()
        names = ({t for t in argv if t.strip()} | {repr(t) for t in argv}
                 | {s for actions in commands.values() for a in actions for s in a.option_strings})
        blank = said[1].startswith("unrecognized arguments:") and not said[1].split(":", 1)[1].strip()
        assert "required" in said[1] or any(name in said[1] for name in names) or blank, said[1]
        # blank: argparse names an unrecognized empty or white-space argument as nothing (reported, cerlla/cli.py)
