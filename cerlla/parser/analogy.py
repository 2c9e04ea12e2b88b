"""The analogy parse: the reading of the stored sentence nearest in form, its symbols swapped.

A sentence's *form* is its words with each word the store ties to a symbol
(:meth:`~cerlla.parser.store.ExampleStore.word_symbols`) replaced by a slot, numbered in the
order the slots' symbols first occur: "fetch a red ball or a blue key" has the form ``fetch a
slot_0 slot_1 or a slot_2 slot_3``, and its verified expression, written over the slots, is a
*reading* of that form (``slot_0 & slot_1 | slot_2 & slot_3``).  The analogy parse of a new
sentence takes the stored forms with as many slots as its own that are fewest word edits from it
(Levenshtein over words), the reading most of them share (the shortest, then the first in print
order, on a tie), and fills the slots with the sentence's own symbols.

An edit costs what the word tells of the reading: its information gain about the stored forms'
readings, over the largest (:func:`information_gains`; at least ``WEIGHT_FLOOR``; a slot 1).  So
"or", "not", "neither" cost nearly a whole edit and a verb, a noun for any object, a frame ("I
want you to ...") or a word never stored almost nothing: a sentence with a new verb or noun
("lift an item that is not red") lands on the forms that differ from it only in such words, and
their reading carries over where a fine-tuned model meeting the new word may write something
else.  A stored expression that names a symbol no word of its sentence ties to (the room's
complement of a type: "a red ball or a red box" verified as ``red & ~key``) is first written over
its sentence's own symbols with the same goals (``red & (ball | box)``; :func:`over_slots`).
Learnt from verified examples and the WVF values alone: the symbol map stays hidden.  What it
cannot do: read a Boolean form unlike every stored one, or a word for an attribute that ties to
no symbol ("crimson"), which then counts as a plain word.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence

from cerlla.domain.expression import And, Expr, Not, Or, Var, fold, length, operands_of, parse, to_string
from cerlla.parser.search import MAX_LEAVES, grammar_search


def form(instruction: str, ties: Mapping[str, str]) -> tuple[tuple[str, ...], dict[str, str]]:
    """``instruction``'s words with tied ones as slots ``slot_k``, and ``{symbol: slot}``."""
    slots: dict[str, str] = {}
    words = []
    for word in instruction.split():
        if word in ties:
            words.append(slots.setdefault(ties[word], f"{SLOT}{len(slots)}"))
        else:
            words.append(word)
    return tuple(words), slots


def renamed(tree: Expr, names: Mapping[str, str]) -> Expr:
    """``tree`` with each operand in ``names`` renamed (the others kept)."""
    def leaf(name: str) -> Expr:
        return Var(names.get(name, name))

    return fold(tree, leaf, Not, And, Or)


def word_edits(a: Sequence[str], b: Sequence[str], cost: Callable[[str], float] = lambda word: 1.0) -> float:
    """Levenshtein distance between two word sequences: inserting or deleting a word costs
    ``cost(word)``, substituting one for another the larger of their costs (1 each by default)."""
    previous = [0.0]
    for y in b:
        previous.append(previous[-1] + cost(y))
    for x in a:
        current = [previous[0] + cost(x)]
        for j, y in enumerate(b, 1):
            current.append(min(previous[j] + cost(x), current[j - 1] + cost(y),
                               previous[j - 1] + (max(cost(x), cost(y)) if x != y else 0.0)))
        previous = current
    return previous[-1]


def information_gains(forms: Sequence[tuple[str, ...]], readings: Sequence[str]) -> dict[str, float]:
    """Each word's information gain (bits) about the reading of the forms it occurs in: the
    readings' entropy less its mean over the forms with the word and those without.  "or" and
    "not" tell readings apart; "please", a verb, a noun of every object tell nothing."""
    from math import log2

    def entropy(counts: Counter) -> float:
        total = sum(counts.values())
        return -sum(c / total * log2(c / total) for c in counts.values()) if total else 0.0

    everything = Counter(readings)
    gains = {}
    for word in {w for words in forms for w in words}:
        has = Counter(r for words, r in zip(forms, readings) if word in words)
        lacks = everything - has
        share = sum(has.values()) / len(readings)
        gains[word] = entropy(everything) - share * entropy(has) - (1 - share) * entropy(lacks)
    return gains


def over_slots(tree: Expr, symbols: list[str], signature: Callable[[Expr], int]) -> Expr | None:
    """``tree`` written over exactly ``symbols``: itself if it uses just those, else the grammar
    search's first expression over all of them with the same goals (``signature``: ``tree ->
    goal mask``), e.g. ``red & ~key`` as ``red & (ball | box)`` for "a red ball or a red box";
    None if the search has none."""
    if operands_of(tree) == set(symbols):
        return tree
    if not symbols or len(symbols) > MAX_LEAVES:
        return None
    goals = signature(tree)
    for text in grammar_search(symbols, MAX_LEAVES, len(symbols)):
        candidate = parse(text)
        if operands_of(candidate) == set(symbols) and signature(candidate) == goals:
            return candidate
    return None


SLOT = "slot_"
"""A slot's name, before its number (no word of an instruction is one: they are lower-case words)."""
WEIGHT_FLOOR = 0.05
"""Least cost of editing a word (a word no stored sentence holds costs this): fewer edits still
count when every word edited tells nothing of the reading."""


class Analogies:
    """The analogy parse over a set of ``(instruction, expression)`` pairs (the store's), the
    store's word-symbol ``ties`` and ``signature`` (``tree -> goal mask``, read off the WVF
    values): a stored expression over symbols its sentence's words do not tie to is read as
    :func:`over_slots` writes it (pairs it cannot be are left out).  Word edits cost each word's
    :func:`information_gains` over the largest (at least ``WEIGHT_FLOOR``; a slot costs 1)."""

    def __init__(self, pairs: Sequence[tuple[str, str]], ties: Mapping[str, str], signature: Callable[[Expr], int]):
        self.ties = dict(ties)
        memo: dict[Expr, int] = {}

        def goals(tree: Expr) -> int:
            if tree not in memo:
                memo[tree] = signature(tree)
            return memo[tree]

        forms, readings = [], []
        self.readings: dict[int, dict[tuple[str, ...], Counter]] = {}
        """By number of slots, each stored form and the readings its sentences were verified with
        (how many of each)."""
        for instruction, expression in pairs:
            words, slots = form(instruction, ties)
            tree = over_slots(parse(expression), list(slots), goals)
            if tree is not None:
                forms.append(words)
                readings.append(renamed(tree, slots))
                self.readings.setdefault(len(slots), {}).setdefault(words, Counter())[readings[-1]] += 1
        gains = information_gains(forms, [to_string(r) for r in readings])
        top = max(gains.values(), default=0.0) or 1.0
        self.weight = {word: max(gain / top, WEIGHT_FLOOR) for word, gain in gains.items() if not word.startswith(SLOT)}
        """Each stored word's edit cost (a word no stored sentence holds costs ``WEIGHT_FLOOR``)."""
        self._nearest: dict[tuple[str, ...], tuple[Expr, float] | None] = {}

    def cost(self, word: str) -> float:
        """What inserting or deleting ``word`` costs."""
        return 1.0 if word.startswith(SLOT) else self.weight.get(word, WEIGHT_FLOOR)

    def nearest(self, instruction: str) -> tuple[str, float] | None:
        """``(expression, word edits)``: the analogy parse of ``instruction`` and how far (in
        weighted word edits) the nearest stored form was; None when no stored form has as many
        slots as it."""
        words, slots = form(instruction, self.ties)
        if words not in self._nearest:
            self._nearest[words] = self.reading(words, len(slots))
        found = self._nearest[words]
        if found is None:
            return None
        symbol_of = {slot: symbol for symbol, slot in slots.items()}
        return to_string(renamed(found[0], symbol_of)), found[1]

    def reading(self, words: tuple[str, ...], slots: int) -> tuple[Expr, float] | None:
        """The reading of the stored forms with ``slots`` slots nearest ``words``, and their distance."""
        votes: Counter = Counter()
        fewest = None
        for stored, readings in self.readings.get(slots, {}).items():
            edits = round(word_edits(words, stored, self.cost), 6)
            if fewest is None or edits < fewest:
                fewest, votes = edits, Counter(readings)
            elif edits == fewest:
                votes.update(readings)
        if fewest is None:
            return None
        return min(votes, key=lambda r: (-votes[r], length(r), to_string(r))), fewest
