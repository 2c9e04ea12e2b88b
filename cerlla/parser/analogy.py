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
readings, over the largest (:func:`information_gains`; a slot 1).  So "or", "not", "neither"
cost nearly a whole edit, a noun for any object or an article a fifth of one, and a word that
tells nothing (``WEIGHT_FLOOR`` or less: a verb, "please", a frame's "I want you to", a word never
stored) is not read at all: a sentence with a new verb ("lift an item that is not red") lands on
the forms that differ from it only in such words, and their reading carries over where a
fine-tuned model meeting the new word may write something else.  A stored expression that names a
symbol no word of its sentence ties to (the room's complement of a type: "a red ball or a red
box" verified as ``red & ~key``) is first written over its sentence's own symbols with the same
goals (``red & (ball | box)``; :func:`over_slots`).

A sentence of a Boolean form no stored one has is read through its *constituents*
(:class:`Constituent`): spans that the stored pairs show to be read as one attribute of a kind.
"a red key" is stored as ``red & key`` and "a key" as ``key``, so the span "red key" reads as a
type whose goals are ``red & key``; "a red or blue thing" and "a red thing" make "red or blue" a
colour, ``red | blue``.  Kinds come from the WVF values alone: symbols whose goal sets are
pairwise disjoint are of one kind (the colours; the types).  A constituent is kept only where it
reads the stored pairs it occurs in right (``MIN_PRECISION`` of those whose rest reads within
``CHECK_DISTANCE`` edits): "key or a red" reads as a colour in "a key or a red thing" but
misreads "a blue key or a red thing" (as "a blue X thing"), so it is no constituent.  Slots
carry their kind: reading one as a slot of another kind costs ``KIND_PENALTY``, a tie-break.  A
new sentence is read as the cheapest of its direct reading and the readings of its forms with up
to ``MAX_COLLAPSES`` spans collapsed into constituents (each collapse ``COLLAPSE_COST``; of
equally cheap ones, those checked on the most stored pairs): "anything but a red key" is "anything but a X" with X = ``red
& key``, so ``~(red & key)``; "a red or green key" is "a X key" with X = ``red | green``; "a ball
or a red box" is "a ball or a X" with X = ``red & box``.  Learnt from verified examples and the
WVF values alone: the symbol map stays hidden.  What it cannot do: read a form that neither a
stored one nor stored constituents make, or a word for an attribute that ties to no symbol
("crimson"), which then counts as a plain word.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

from cerlla.domain.attributes import ALL_GOALS
from cerlla.domain.expression import And, Expr, Not, Or, Var, fold, length, operands_of, parse, to_string
from cerlla.parser.search import MAX_LEAVES, grammar_search, parse_or_none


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


def substitute(tree: Expr, meanings: Mapping[str, Expr]) -> Expr:
    """``tree`` with each operand in ``meanings`` replaced by the tree given for it (the others kept)."""
    return fold(tree, lambda name: meanings.get(name, Var(name)), Not, And, Or)


def renamed(tree: Expr, names: Mapping[str, str]) -> Expr:
    """``tree`` with each operand in ``names`` renamed (the others kept)."""
    return substitute(tree, {old: Var(new) for old, new in names.items()})


def most_voted(votes: Counter) -> Expr:
    """The reading with the most votes; of a tie, the shortest, then the first in print order."""
    return min(votes, key=lambda r: (-votes[r], length(r), to_string(r)))


def word_edits(a: Sequence[str], b: Sequence[str], cost: Callable[[str], float] = lambda word: 1.0,
               substitution: Callable[[str, str], float] | None = None) -> float:
    """Levenshtein distance between two word sequences: inserting or deleting a word costs
    ``cost(word)``, substituting one for another ``substitution(x, y)`` (by default the larger of
    their costs; 1 each by default)."""
    swap = substitution or (lambda x, y: max(cost(x), cost(y)))
    previous = [0.0]
    for y in b:
        previous.append(previous[-1] + cost(y))
    for x in a:
        current = [previous[0] + cost(x)]
        for j, y in enumerate(b, 1):
            current.append(min(previous[j] + cost(x), current[j - 1] + cost(y),
                               previous[j - 1] + (swap(x, y) if x != y else 0.0)))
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


def goals_over(tree: Expr, masks: Mapping[str, int]) -> int:
    """The goal mask of ``tree`` from its operands' goal masks (``masks``), combined as
    composition combines WVFs: ``&`` intersects, ``|`` unites, ``~`` complements."""
    return fold(tree, masks.__getitem__, lambda m: ALL_GOALS & ~m, int.__and__, int.__or__)


def kinds_of(masks: Mapping[str, int]) -> dict[str, str]:
    """``{symbol: kind}``: symbols whose goal sets (``masks``) are pairwise disjoint, joined
    transitively, are of one kind (``kind_0``, ``kind_1``...): the colours, the types."""
    root = {symbol: symbol for symbol in masks}

    def find(symbol: str) -> str:
        while root[symbol] != symbol:
            symbol = root[symbol]
        return symbol

    for a in masks:
        for b in masks:
            if a < b and not masks[a] & masks[b]:
                root[find(a)] = find(b)
    names = sorted({find(s) for s in masks})
    return {symbol: f"kind_{names.index(find(symbol))}" for symbol in masks}


SLOT = "slot_"
"""A slot's name, before its number (no word of an instruction is one: they are lower-case words)."""
WEIGHT_FLOOR = 0.05
"""Words whose information gain over the largest is this or less tell nothing of the reading:
the analogy parse does not read them (nor words no stored sentence holds)."""
MAX_SPAN = 5
"""Most words (floor words not counted) in a constituent."""
COLLAPSE_COST = 0.01
"""Word edits a collapse into a constituent costs: less than any word that tells something."""
MAX_COLLAPSES = 2
"""Most constituents a reading collapses."""
CHECK_DISTANCE = 0.5
"""A constituent is checked on a stored pair where the rest of it, the span collapsed, reads
within this many word edits (half the dearest word's): farther, the analogy is the doubt, not it."""
MIN_PRECISION = 0.9
"""Share of its checks a constituent must read right to be kept."""
KIND_PENALTY = 0.02
"""Word edits a slot read as one of another kind costs (``a red or X`` read as ``a key or a box``):
a kind that matches wins a tie, and nothing more."""
PSEUDO = f"{SLOT}x"
"""A collapsed span's name, before its number."""


@dataclass(frozen=True)
class Constituent:
    """A span the stored pairs show to be read as one attribute.

    Attributes:
        pattern: the span's words, its symbols as slots typed by kind (``slot_0:kind_1 or slot_1:kind_1``).
        kind: the kind of attribute the span reads as.
        reading: its reading over the pattern's slots, untyped (``slot_0 | slot_1``).
        checked: stored pairs it was checked on, all read right but ``1 - MIN_PRECISION`` at most.
        precision: the share of them it read right.
    """

    pattern: tuple[str, ...]
    kind: str
    reading: Expr
    checked: int
    precision: float


Tokens = tuple[str, ...]
"""A sentence's words that tell something, each word tied to a symbol as the symbol
(``("a", "Symbol_7", "Symbol_3")``)."""


class Analogies:
    """The analogy parse over a set of ``(instruction, expression)`` pairs (the store's), the
    store's word-symbol ``ties`` and ``signature`` (``tree -> goal mask``, read off the WVF
    values): a stored expression over symbols its sentence's words do not tie to is read as
    :func:`over_slots` writes it (pairs it cannot be are left out).  Word edits cost each word's
    :func:`information_gains` over the largest (a slot costs 1); words at ``WEIGHT_FLOOR`` or
    below are not read.  Constituents (:attr:`constituents`) are learnt on first use."""

    def __init__(self, pairs: Sequence[tuple[str, str]], ties: Mapping[str, str], signature: Callable[[Expr], int],
                 memo: dict | None = None):
        """``memo``: a dict kept between builds over one ``signature`` (the store's, as it grows), where
        each goal mask and each expression written over its slots is worked out once."""
        self.ties = dict(ties)
        sentences = [set(instruction.split()) for instruction, _ in pairs]
        self.vocabulary: set[str] = set().union(*sentences)
        """The words of the pairs' instructions."""
        self.everywhere: set[str] = set.intersection(*sentences) if sentences else set()
        """The words every pair's instruction holds (no contrast: they tell of no symbol)."""
        memo = {} if memo is None else memo
        masks: dict[Expr, int] = memo.setdefault("goals", {})
        written: dict[tuple[str, tuple[str, ...]], Expr | None] = memo.setdefault("over_slots", {})

        def goals(tree: Expr) -> int:
            if tree not in masks:
                masks[tree] = signature(tree)
            return masks[tree]

        stored = []
        for instruction, expression in pairs:
            words, slots = form(instruction, ties)
            key = (expression, tuple(slots))
            if key not in written:
                written[key] = over_slots(parse(expression), list(slots), goals)
            tree = written[key]
            if tree is not None:
                stored.append((instruction, words, slots, tree))
        gains = information_gains([words for _, words, _, _ in stored],
                                  [to_string(renamed(tree, slots)) for _, _, slots, tree in stored])
        top = max(gains.values(), default=0.0) or 1.0
        self.weight = {word: gain / top for word, gain in gains.items()
                       if not word.startswith(SLOT) and gain / top > WEIGHT_FLOOR}
        """Each word's edit cost, for the words that tell something of the readings (the others are not read)."""
        self.masks = {symbol: goals(Var(symbol)) for symbol in sorted(set(ties.values()))}
        """Each tied symbol's goal mask (read off the WVF values)."""
        self.kind = kinds_of(self.masks)
        self.readings: dict[int, dict[tuple[str, ...], Counter]] = {}
        """By number of slots, each stored form (words that tell something, slots typed by kind)
        and the readings its sentences were verified with (how many of each, over untyped slots)."""
        self.stored: list[tuple[Tokens, Expr, int]] = []
        """Each stored pair as :data:`Tokens`, its reading over its symbols, and its goal mask."""
        for instruction, _, slots, tree in stored:
            tokens = self.tokens(instruction)
            words, _ = self.slotted(tokens, typed=True)
            self.readings.setdefault(len(slots), {}).setdefault(words, Counter())[renamed(tree, slots)] += 1
            self.stored.append((tokens, tree, goals_over(tree, self.masks)))
        self._constituents: dict[tuple[str, ...], list[Constituent]] | None = None
        self._nearest: dict[Tokens, tuple[str, float, float] | None] = {}
        self._read: dict[tuple[tuple[str, ...], int], tuple[Expr, float, float] | None] = {}

    def cost(self, word: str) -> float:
        """What inserting or deleting ``word`` costs."""
        return 1.0 if word.startswith(SLOT) else self.weight.get(word, 0.0)

    def substitution(self, x: str, y: str) -> float:
        """What reading word ``x`` as ``y`` costs: ``KIND_PENALTY`` for a slot as the slot of its
        number of another kind, else the dearer word's cost."""
        if x.startswith(SLOT) and y.startswith(SLOT) and x.split(":")[0] == y.split(":")[0]:
            return KIND_PENALTY
        return max(self.cost(x), self.cost(y))

    def tokens(self, instruction: str) -> Tokens:
        """``instruction``'s :data:`Tokens`."""
        return tuple(self.ties.get(word, word) for word in instruction.split()
                     if word in self.ties or word in self.weight)

    def slotted(self, tokens: Sequence[str], kinds: Mapping[str, str] | None = None,
                typed: bool = False) -> tuple[tuple[str, ...], dict[str, str]]:
        """``tokens`` with each symbol (or collapsed span, of ``kinds``) as a slot numbered by
        first occurrence (``typed``: its kind after the number, ``slot_0:kind_1``), and ``{symbol:
        slot}`` (untyped: ``slot_0``, the name readings use)."""
        kinds = {**self.kind, **(kinds or {})}
        slots: dict[str, str] = {}
        words = []
        for token in tokens:
            if token in kinds:
                slot = slots.setdefault(token, f"{SLOT}{len(slots)}")
                words.append(f"{slot}:{kinds[token]}" if typed else slot)
            else:
                words.append(token)
        return tuple(words), slots

    def nearest(self, instruction: str) -> tuple[str, float] | None:
        """``(expression, word edits)``: the analogy parse of ``instruction`` (its direct reading
        or one through constituents, the cheapest) and its cost in weighted word edits (collapses
        included); None when no stored form has as many slots as it or a collapse of it."""
        found = self.nearest_reading(instruction)
        return None if found is None else found[:2]

    def support(self, instruction: str) -> float | None:
        """How much of the store's evidence backs the analogy parse of ``instruction`` (None
        where there is none): the share of the nearest stored forms' sentences verified with its
        reading, times the precision of each constituent it was read through (the share of the
        stored pairs it occurs in that it reads right).  1 for a sentence whose form every stored
        sentence of it reads alike; it is no estimate of how far a new form is from the stored ones."""
        found = self.nearest_reading(instruction)
        return None if found is None else found[2]

    def nearest_reading(self, instruction: str) -> tuple[str, float, float] | None:
        """``(expression, word edits, support)`` of :meth:`nearest` and :meth:`support`, memoised."""
        tokens = self.tokens(instruction)
        if tokens not in self._nearest:
            found = min(self.readings_of(tokens, {}, {}, 0), default=None)
            self._nearest[tokens] = None if found is None else (found[3], found[0], found[4])
        return self._nearest[tokens]

    def readings_of(self, tokens: Tokens, kinds: dict[str, str], meanings: dict[str, Expr],
                    collapses: int, checked: float = float("inf"),
                    precision: float = 1.0) -> Iterator[tuple[float, int, float, str, float]]:
        """Each reading of ``tokens`` (collapsed spans in ``kinds`` and ``meanings``, read with
        ``precision``, the product of their constituents'), direct and through up to
        ``MAX_COLLAPSES - collapses`` more constituents: ``(cost, collapses, -fewest checks of its
        constituents, expression, support)`` (:meth:`support`), cheapest first when sorted."""
        found = self.read(tokens, kinds, meanings)
        if found is not None:
            yield (round(found[1] + COLLAPSE_COST * collapses, 6), collapses, -checked, to_string(found[0]),
                   found[2] * precision)
        if collapses == MAX_COLLAPSES:
            return
        for i, j in self.spans(tokens, kinds):
            pattern, slots = self.slotted(tokens[i:j], kinds, typed=True)
            for constituent in self.constituents.get(pattern, []):
                pseudo = f"{PSEUDO}{collapses}"
                meaning = substitute(constituent.reading, {slot: meanings.get(t, Var(t)) for t, slot in slots.items()})
                yield from self.readings_of(tokens[:i] + (pseudo,) + tokens[j:], {**kinds, pseudo: constituent.kind},
                                            {**meanings, pseudo: meaning}, collapses + 1,
                                            min(checked, constituent.checked), precision * constituent.precision)

    def read(self, tokens: Tokens, kinds: Mapping[str, str],
             meanings: Mapping[str, Expr]) -> tuple[Expr, float, float] | None:
        """The direct reading of ``tokens`` (collapsed spans: ``kinds``, ``meanings``) over their
        symbols, its word edits and its share of the nearest forms' votes; None when no stored
        form has as many slots."""
        words, slots = self.slotted(tokens, kinds, typed=True)
        key = (words, len(slots))
        if key not in self._read:
            self._read[key] = self.reading(words, len(slots))
        found = self._read[key]
        if found is None:
            return None
        return substitute(found[0], {slot: meanings.get(t, Var(t)) for t, slot in slots.items()}), found[1], found[2]

    def reading(self, words: tuple[str, ...], slots: int) -> tuple[Expr, float, float] | None:
        """The reading (over untyped slots) of the stored forms with ``slots`` slots nearest
        ``words`` (slots typed), their distance, and the share of their sentences verified with it."""
        votes: Counter = Counter()
        fewest = None
        for stored, readings in self.readings.get(slots, {}).items():
            edits = round(word_edits(words, stored, self.cost, self.substitution), 6)
            if fewest is None or edits < fewest:
                fewest, votes = edits, Counter(readings)
            elif edits == fewest:
                votes.update(readings)
        if fewest is None:
            return None
        winner = most_voted(votes)
        return winner, fewest, votes[winner] / sum(votes.values())

    def spans(self, tokens: Tokens, kinds: Mapping[str, str]) -> Iterator[tuple[int, int]]:
        """``(i, j)`` of each span ``tokens[i:j]`` that could be a constituent: at most ``MAX_SPAN``
        tokens, two or more symbols (or collapsed spans), none of them also outside it."""
        kinds = {**self.kind, **kinds}
        for i in range(len(tokens)):
            for j in range(i + 2, min(len(tokens), i + MAX_SPAN) + 1):
                inside = {t for t in tokens[i:j] if t in kinds}
                if len(inside) >= 2 and not inside & set(tokens[:i] + tokens[j:]):
                    yield i, j

    @property
    def constituents(self) -> dict[tuple[str, ...], list[Constituent]]:
        """The spans the stored pairs show to be read as one attribute (module docstring), by
        pattern; learnt on first use (:meth:`learn_constituents`)."""
        if self._constituents is None:
            self._constituents = {}
            for constituent in self.learn_constituents():
                self._constituents.setdefault(constituent.pattern, []).append(constituent)
        return self._constituents

    def learn_constituents(self) -> list[Constituent]:
        """Every proposed constituent (:meth:`proposals`) that its checks keep (:meth:`checked`)."""
        return [c for c in (self.checked(*proposal) for proposal in self.proposals()) if c is not None]

    def proposals(self) -> Iterator[tuple[tuple[str, ...], str, Expr, list[tuple[int, int, int, dict[str, str]]]]]:
        """``(pattern, kind, reading, places)`` of each span of the stored pairs that reads as one
        attribute of a kind somewhere: its sentence, the span one slot of the kind, is a stored form
        word for word, and a reading of the span (the fewest literals) makes that form's reading the
        pair's goals.  ``reading``: the one most such pairs give; ``places``: where the pattern
        occurs (pair, span, ``{symbol: slot}``)."""
        places: dict[tuple[str, ...], list[tuple[int, int, int, dict[str, str]]]] = defaultdict(list)
        for n, (tokens, _, _) in enumerate(self.stored):
            for i, j in self.spans(tokens, {}):
                pattern, slots = self.slotted(tokens[i:j], typed=True)
                places[pattern].append((n, i, j, slots))
        hole = f"{PSEUDO}hole"
        for pattern, found in places.items():
            for kind in sorted(set(self.kind.values())):
                votes: Counter = Counter()
                for n, i, j, slots in found:
                    tokens, _, goals = self.stored[n]
                    rest = tokens[:i] + (hole,) + tokens[j:]
                    context, context_slots = self.slotted(rest, {hole: kind}, typed=True)
                    stored = self.readings.get(len(context_slots), {}).get(context)
                    if stored is None:
                        continue
                    outer = stored.most_common(1)[0][0]
                    symbols = sorted(slots)
                    for text in grammar_search(symbols, MAX_LEAVES, len(symbols)):
                        inner = parse_or_none(text)
                        if inner is None or operands_of(inner) != set(symbols):
                            continue
                        whole = substitute(outer, {slot: inner if t == hole else Var(t) for t, slot in context_slots.items()})
                        if goals_over(whole, self.masks) == goals:
                            votes[renamed(inner, slots)] += 1
                            break
                if votes:
                    yield pattern, kind, most_voted(votes), found

    def checked(self, pattern: tuple[str, ...], kind: str, reading: Expr,
                places: list[tuple[int, int, int, dict[str, str]]]) -> Constituent | None:
        """The constituent, checked on the stored pairs it occurs in (``places``: pair, span,
        ``{symbol: slot}``): each whose rest reads within ``CHECK_DISTANCE``; None if fewer
        than ``MIN_PRECISION`` of the checks read the pair's goals, or none could be made."""
        right = tried = 0
        for n, i, j, slots in places:
            tokens, _, goals = self.stored[n]
            meaning = substitute(reading, {slot: Var(t) for t, slot in slots.items()})
            found = self.read(tokens[:i] + (PSEUDO,) + tokens[j:], {PSEUDO: kind}, {PSEUDO: meaning})
            if found is None or found[1] > CHECK_DISTANCE:
                continue
            tried += 1
            right += goals_over(found[0], self.masks) == goals
        if not tried or right < MIN_PRECISION * tried:
            return None
        return Constituent(pattern, kind, reading, tried, right / tried)
