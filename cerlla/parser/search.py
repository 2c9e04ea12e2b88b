"""The grammar search: expressions over the symbols an instruction's words tie to, fewest
literals first (candidates no template of the task family shapes)."""

from __future__ import annotations

from functools import lru_cache

from cerlla.domain.expression import ExpressionError, parse

MAX_LEAVES = 4
"""Most literals in an expression of the grammar search."""
SEARCH_POOL = 4
"""Most symbols the grammar search combines (the strongest ties first, then unused symbols)."""
SEARCH_WIDTH = 48
"""Most new (by goal signature) search expressions a learning episode tries."""


def grammar_search(symbols: list[str], max_leaves: int = MAX_LEAVES, wide: int = SEARCH_POOL):
    """Expressions over ``symbols`` (strongest first), fewest literals first: each literal (a
    symbol or its negation); two literals joined by ``&`` or ``|``; three, as a literal joined to
    a pair (``x & (y | ~z)``); four, as two pairs (``(a & b) | (c & ~d)``, ``(a | b) & (c | d)``).
    Negated compounds need no search of their own (De Morgan: ``~(a & b)`` is ``~a | ~b``).
    Literals and pairs range over all ``symbols``, the larger expressions over the first
    ``wide``; within a size, expressions of stronger symbols come first.  A generator: callers
    take what they can afford."""
    from itertools import combinations, product

    rank = {name: i for i, name in enumerate(symbols)}

    def strongest_first(size: int, names: list[str]) -> list[tuple[str, ...]]:
        return sorted(combinations(names, size), key=lambda group: sum(rank[n] for n in group))

    def signs(*names: str):
        return product(*((n, f"~{n}") for n in names))

    for name in symbols:
        yield name
        yield f"~{name}"
    for a, b in strongest_first(2, symbols) if max_leaves >= 2 else ():
        for op in ("&", "|"):
            yield from (f"{x} {op} {y}" for x, y in signs(a, b))
    for trio in strongest_first(3, symbols[:wide]) if max_leaves >= 3 else ():
        for lone in trio:
            a, b = (n for n in trio if n != lone)
            for inner, outer in product(("&", "|"), repeat=2):
                for x, y, z in signs(a, b, lone):
                    yield f"{x} {inner} {y} {outer} {z}" if inner == outer else f"{z} {outer} ({x} {inner} {y})"
    for quad in strongest_first(4, symbols[:wide]) if max_leaves >= 4 else ():
        for b in quad[1:]:
            c, d = (n for n in quad[1:] if n != b)
            for inner, outer in (("&", "|"), ("|", "&")):
                for w, x, y, z in signs(quad[0], b, c, d):
                    yield f"({w} {inner} {x}) {outer} ({y} {inner} {z})"


@lru_cache(maxsize=1 << 16)
def parse_or_none(text: str):
    """``text`` parsed, or None if it is no expression; memoised (trees are immutable): a learning
    episode's candidate pool re-reads about 900 texts, most of them the episode's before."""
    try:
        return parse(text)
    except ExpressionError:
        return None
