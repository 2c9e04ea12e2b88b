"""The Boolean expression grammar, shared by ground truth and language models.

Grammar (precedence ``~`` over ``&`` over ``|``; ``&`` and ``|`` associate to
the left; white space anywhere between tokens)::

    expression := conjunction ("|" conjunction)*
    conjunction := negation ("&" negation)*
    negation := "~" negation | "(" expression ")" | OPERAND

Operands are the opaque symbols ``Symbol_0`` .. ``Symbol_8`` (what a language
model writes) and, for ground truth, the attribute names of
:data:`~cerlla.domain.attributes.ATTRIBUTES`.

Every malformed input raises :class:`ExpressionError`, whose message names what
is wrong and the 0-based character position.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TypeVar

from cerlla.domain.attributes import ALL_GOALS, ATTRIBUTES, attribute_mask

NUM_SYMBOLS = 9
SYMBOLS: tuple[str, ...] = tuple(f"Symbol_{i}" for i in range(NUM_SYMBOLS))
"""The opaque names of the nine basis world value functions."""

OPERANDS: frozenset[str] = frozenset(SYMBOLS) | frozenset(ATTRIBUTES)
MAX_LENGTH = 512
"""Longest accepted input, in characters (a 10-symbol task needs under 100)."""
MAX_DEPTH = 64
"""Deepest accepted nesting of parentheses and negations."""
WORD_OPERATORS = {"and": "write 'and' as &", "or": "write 'or' as |", "not": "write 'not' as ~"}
"""The operators spelt as words, which the grammar writes as symbols: the hint an error gives."""


class ExpressionError(ValueError):
    """A malformed expression.  ``position`` is the 0-based character offset."""

    def __init__(self, problem: str, position: int, text: str):
        self.problem, self.position, self.text = problem, position, text
        super().__init__(f"{problem} at position {position} in {text[:80]!r}")


@dataclass(frozen=True)
class Var:
    """An operand: a symbol ``Symbol_k`` or an attribute name."""

    name: str


@dataclass(frozen=True)
class Not:
    operand: Expr


@dataclass(frozen=True)
class And:
    left: Expr
    right: Expr


@dataclass(frozen=True)
class Or:
    left: Expr
    right: Expr


Expr = Var | Not | And | Or

# ---------------------------------------------------------------- parsing

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*|[~&|()]")


def _tokenize(text: str) -> list[tuple[str, int]]:
    """Tokens ``(token, position)``, ending with ``("", len(text))``."""
    tokens, pos = [], 0
    while True:
        while pos < len(text) and text[pos].isspace():
            pos += 1
        if pos == len(text):
            break
        m = _TOKEN.match(text, pos)
        if m is None:
            raise ExpressionError(f"unexpected character {text[pos]!r}", pos, text)
        tokens.append((m.group(), pos))
        pos = m.end()
    tokens.append(("", len(text)))
    return tokens


def _word_hint(tok: str) -> str:
    """`` (write 'and' as &)`` where ``tok`` is an operator spelt as a word, else nothing."""
    return f" ({WORD_OPERATORS[tok.lower()]})" if tok.lower() in WORD_OPERATORS else ""


class _Parser:
    def __init__(self, text: str, operands: frozenset[str]):
        self.text, self.operands = text, operands
        if len(text) > MAX_LENGTH:                         # before tokenizing: a megabyte is refused at once
            self.fail(f"expression longer than {MAX_LENGTH} characters", MAX_LENGTH)
        self.tokens = _tokenize(text)
        self.i = 0
        self.open_parens = 0

    def peek(self) -> tuple[str, int]:
        return self.tokens[self.i]

    def take(self) -> tuple[str, int]:
        tok = self.tokens[self.i]
        self.i += 1
        return tok

    def fail(self, problem: str, position: int):
        raise ExpressionError(problem, position, self.text)

    def expression(self, depth: int) -> Expr:
        node = self.conjunction(depth)
        while self.peek()[0] == "|":
            self.take()
            node = Or(node, self.conjunction(depth))
        return node

    def conjunction(self, depth: int) -> Expr:
        node = self.negation(depth)
        while self.peek()[0] == "&":
            self.take()
            node = And(node, self.negation(depth))
        return node

    def negation(self, depth: int) -> Expr:
        tok, pos = self.take()
        if depth > MAX_DEPTH:
            self.fail(f"expression nests deeper than {MAX_DEPTH}", pos)
        if tok == "~":
            return Not(self.negation(depth + 1))
        if tok == "(":
            self.open_parens += 1
            node = self.expression(depth + 1)
            close, cpos = self.take()
            if close.lower() in WORD_OPERATORS:
                self.fail(f"unexpected {close!r}{_word_hint(close)}", cpos)
            if close and close != ")":
                self.fail(f"unexpected {close!r}: an operator or the ')' of '(' at position {pos} was expected", cpos)
            if close != ")":
                self.fail(f"unbalanced parenthesis: '(' at position {pos} is never closed", cpos)
            self.open_parens -= 1
            return node
        if tok in ("&", "|"):
            self.fail(f"operator {tok!r} is missing its left operand", pos)
        if tok == ")":
            self.fail("unbalanced parenthesis: ')' closes nothing" if self.open_parens == 0
                      else "')' where an operand was expected", pos)
        if tok == "":
            prev = self.tokens[self.i - 2][0] if self.i >= 2 else ""
            self.fail(f"dangling operator {prev!r}: the input ends where an operand was expected"
                      if prev else "empty expression", pos)
        if tok not in self.operands:
            self.fail(f"unknown symbol {tok!r} ({self.expected(tok)})", pos)
        return Var(tok)

    def expected(self, tok: str) -> str:
        """What an operand may be here, with a hint where ``tok`` is a near miss."""
        names = [*(["Symbol_0..Symbol_8"] if set(SYMBOLS) <= self.operands else []),
                 *(a for a in ATTRIBUTES if a in self.operands)]
        expected = f"expected {', '.join(names)}"
        if tok.lower() in WORD_OPERATORS:
            return f"{expected}; {WORD_OPERATORS[tok.lower()]}"
        if tok.lower() in self.operands:
            return f"{expected}; names are lower case: {tok.lower()!r}"
        return expected

    def parse(self) -> Expr:
        node = self.expression(0)
        tok, pos = self.peek()
        if tok == ")":
            self.fail("unbalanced parenthesis: ')' closes nothing", pos)
        if tok:
            self.fail(f"unexpected {tok!r} after a complete expression{_word_hint(tok)}", pos)
        return node


def parse(text: str, operands: Iterable[str] = OPERANDS) -> Expr:
    """Parse ``text`` to an expression tree.

    Args:
        text: the expression, e.g. ``"~Symbol_4 & Symbol_2"``.
        operands: the accepted operand names (default: symbols and attributes;
            pass :data:`SYMBOLS` for what a language model writes).

    Raises:
        ExpressionError: on any malformed input, naming the problem and position.
    """
    if not isinstance(text, str):
        raise TypeError(f"an expression is a str, not {type(text).__name__}")
    return _Parser(text, frozenset(operands)).parse()


# ---------------------------------------------------------------- folding

T = TypeVar("T")


def fold(node: Expr, leaf: Callable[[str], T], neg: Callable[[T], T],
         conj: Callable[[T, T], T], disj: Callable[[T, T], T]) -> T:
    """Evaluate a tree bottom-up: the one recursion that goal sets, value
    functions and printing all share."""
    if isinstance(node, Var):
        return leaf(node.name)
    if isinstance(node, Not):
        return neg(fold(node.operand, leaf, neg, conj, disj))
    left = fold(node.left, leaf, neg, conj, disj)
    right = fold(node.right, leaf, neg, conj, disj)
    return conj(left, right) if isinstance(node, And) else disj(left, right)


def operands_of(node: Expr) -> set[str]:
    """The operand names that occur in a tree."""
    return fold(node, lambda n: {n}, lambda s: s, set.union, set.union)


def evaluate(node: Expr, symbol_map: Mapping[str, str] | None = None) -> int:
    """The goal set that a tree selects, as an 18-bit mask over the objects.

    Args:
        symbol_map: ``{"Symbol_k": attribute}``; needed only if the tree has symbols.
    """
    def leaf(name: str) -> int:
        if name in ATTRIBUTES:
            return attribute_mask(name)
        if symbol_map is None or name not in symbol_map:
            raise KeyError(f"{name} has no attribute in the symbol map")
        return attribute_mask(symbol_map[name])

    return fold(node, leaf, lambda m: ALL_GOALS & ~m, lambda a, b: a & b, lambda a, b: a | b)


def length(node: Expr) -> int:
    """The paper's "shorter wins" length: operands plus operators.

    The paper compares expression lengths; counting tree nodes makes the
    comparison independent of white space and redundant parentheses.
    """
    return fold(node, lambda _: 1, lambda n: n + 1, lambda a, b: a + b + 1, lambda a, b: a + b + 1)


# ---------------------------------------------------------------- printing

_PRECEDENCE = {Or: 1, And: 2, Not: 3, Var: 4}


def to_string(node: Expr) -> str:
    """Print a tree with the fewest parentheses that parse back to the same tree."""
    if isinstance(node, Var):
        return node.name
    if isinstance(node, Not):
        inner = to_string(node.operand)
        return "~" + (inner if _PRECEDENCE[type(node.operand)] >= 3 else f"({inner})")
    op = " & " if isinstance(node, And) else " | "
    p = _PRECEDENCE[type(node)]
    left, right = to_string(node.left), to_string(node.right)
    if _PRECEDENCE[type(node.left)] < p:
        left = f"({left})"
    if _PRECEDENCE[type(node.right)] <= p:  # left-associative: a right child of equal rank needs ( )
        right = f"({right})"
    return left + op + right


# ---------------------------------------------------------------- canonical form

def _operand_order(name: str) -> tuple[int, int]:
    if name in SYMBOLS:
        return (0, SYMBOLS.index(name))
    return (1, ATTRIBUTES.index(name))


def truth_table(node: Expr, variables: list[str]) -> int:
    """The tree's truth table over ``variables``, as a ``2**n``-bit integer:
    bit ``m`` is the value under the assignment whose bit ``k`` gives ``variables[k]``."""
    rows = 1 << len(variables)
    full = (1 << rows) - 1

    def column(name: str) -> int:
        k = variables.index(name)
        return sum(1 << m for m in range(rows) if m >> k & 1)

    return fold(node, column, lambda t: full & ~t, lambda a, b: a & b, lambda a, b: a | b)


def _prime_implicants(table: int, n: int) -> set[tuple[int, int]]:
    """Quine-McCluskey: the prime implicants ``(care_mask, values)`` of a table."""
    full = (1 << n) - 1
    cubes = {(full, m) for m in range(1 << n) if table >> m & 1}
    primes: set[tuple[int, int]] = set()
    while cubes:
        merged, used = set(), set()
        for care, val in cubes:
            for k in range(n):
                bit = 1 << k
                if care & bit and not val & bit and (care, val | bit) in cubes:
                    merged.add((care & ~bit, val))
                    used.update({(care, val), (care, val | bit)})
        primes |= cubes - used
        cubes = merged
    return primes


def canonical(node: Expr) -> Expr:
    """A canonical form: logically equivalent trees give equal results.

    The Blake canonical form (the disjunction of all prime implicants), with
    literals and terms in a fixed order.  A tautology prints as ``x | ~x`` and a
    contradiction as ``x & ~x``, with ``x`` = ``Symbol_0`` if the tree has a
    symbol, else ``red``.
    """
    variables = sorted(operands_of(node), key=_operand_order)
    n = len(variables)
    primes = _prime_implicants(truth_table(node, variables), n)
    anchor = Var(SYMBOLS[0] if any(v in SYMBOLS for v in variables) else ATTRIBUTES[0])
    if not primes:
        return And(anchor, Not(anchor))
    if (0, 0) in primes:
        return Or(anchor, Not(anchor))

    def term(care: int, val: int) -> Expr:
        lits = [Var(v) if val >> k & 1 else Not(Var(v)) for k, v in enumerate(variables) if care >> k & 1]
        out: Expr = lits[0]
        for lit in lits[1:]:
            out = And(out, lit)
        return out

    def key(cube: tuple[int, int]) -> tuple:
        care, val = cube
        return (bin(care).count("1"), [(k, not val >> k & 1) for k in range(n) if care >> k & 1])

    terms = [term(*c) for c in sorted(primes, key=key)]
    out = terms[0]
    for t in terms[1:]:
        out = Or(out, t)
    return out


def equivalent(a: Expr, b: Expr) -> bool:
    """Whether two trees are logically equivalent (as Boolean formulas)."""
    return canonical(a) == canonical(b)


def _chain(node: Expr, kind: type) -> list[Expr]:
    """The operands of a run of one binary operator (``a & b & c`` -> ``[a, b, c]``)."""
    if isinstance(node, kind):
        return _chain(node.left, kind) + _chain(node.right, kind)   # type: ignore[union-attr]
    return [node]


def reorderings(node: Expr, limit: int = 24) -> list[Expr]:
    """The trees that differ from ``node`` only in the order of the operands of ``&`` and ``|``
    (the same formula under any meaning of the symbols), ``node``'s own order first, at most
    ``limit`` of them.  A run of one operator (``a & b & c``) counts as one list of operands,
    so regrouping is not a new order: each run comes back grouped to the left."""
    from itertools import islice, permutations, product

    def orders(tree: Expr) -> list[Expr]:
        if isinstance(tree, Var):
            return [tree]
        if isinstance(tree, Not):
            return [Not(inner) for inner in orders(tree.operand)]
        kind = type(tree)
        operands = [orders(part) for part in _chain(tree, kind)]
        out: list[Expr] = []
        for arrangement in islice(permutations(range(len(operands))), limit):
            for pick in islice(product(*(operands[i] for i in arrangement)), limit):
                joined = pick[0]
                for part in pick[1:]:
                    joined = kind(joined, part)
                out.append(joined)
                if len(out) == limit:
                    return out
        return out

    return list(dict.fromkeys(orders(node)))


# ---------------------------------------------------------------- language-model replies

_LIST_MARKER = re.compile(r"^\s*(?:[-*\u2022]|\d+\s*[.):])\s*")
_QUOTES = ("\"\"", "''", "``", "\u201c\u201d")


def extract_candidates(reply: str) -> list[str]:
    """Split a language model's reply into candidate expression strings.

    The extraction rule (nothing else is removed; what remains must parse):

    1. A reply that is a JSON list of strings gives its strings.
    2. Otherwise each non-blank line is one candidate, after taking off a
       leading list marker (``-``, ``*``, ``\u2022``, ``1.``, ``1)``, ``1:``),
       a trailing ``,`` or ``;``, and one pair of enclosing quotes or backticks.
    """
    text = reply.strip()
    if text.startswith("["):
        try:
            items = json.loads(text)
        except (ValueError, RecursionError):               # not JSON, an integer too long, or nested too deep
            items = None
        if isinstance(items, list) and all(isinstance(s, str) for s in items):
            return [s.strip() for s in items]
    out = []
    for line in text.splitlines():
        line = _LIST_MARKER.sub("", line).strip().rstrip(",;").strip()
        for q in _QUOTES:
            if len(line) >= 2 and line[0] == q[0] and line[-1] == q[1]:
                line = line[1:-1].strip()
                break
        if line:
            out.append(line)
    return out
