"""The grounded parse: the T=0 parse checked against the symbols the store ties the sentence's words to.

A fine-tuned parser that meets a word it never saw ("grab a red *item*") may write a symbol whose
tied word the sentence lacks (the one "key" ties to), leave out the symbol of a word it holds,
repeat one ("red or green" as ``a & (a | b)``), or write an expression that rewards no goal.  The
store's word-symbol ties (:meth:`~cerlla.parser.store.ExampleStore.word_symbols`, learnt from
verified examples; the symbol map stays hidden) and the goals a composed WVF rewards (read off its
values) catch each of these without a rollout.  So the grounded parse takes, of the greedy parse
and the grammar search's expressions over exactly the symbols the sentence's words tie to
(:func:`~cerlla.parser.search.grammar_search`), those that

1. reward some goal (an instruction never asks for nothing),
2. disagree least with the ties (:func:`disagreement`),
3. repeat the fewest symbols,
4. keep the most of the greedy parse's literals (:func:`literals`: a repair changes no more of
   the model's reading than it must),

and of these the greedy parse if it is one.  Else, a repair is due: of the candidates best by
those rules, those that reward the greedy parse's goals if any do where a repeat is its only
flaw (a repeat can be only a way of writing: "a red or green key" as ``red & key | green & key``),
then those that put the fewest
symbol pairs out of the order of their words
(:func:`~cerlla.parser.spelling.inversions`, the order the store writes its examples in: "a
green key or a red ball" as ``green & key | red & ball``, not ``(green | red) & (key | ball)``),
and of those the model's likeliest.  (The words' order never overrides a greedy parse the other
rules pass: "a red ball or a yellow ball" is rightly ``(red | yellow) & ball``.)  The greedy parse stands
when it rewards some goal and no candidate keeps any of its literals (nothing of it to repair:
perhaps one of the room's shorter equivalents, "a key or a box" as "not a ball"), and when it
rewards the goals of the instruction's own verified example (the equivalents are verified there,
not guessed).  A symbol no word ties to yet counts as neither named nor missing, so early in
learning, with few ties, the greedy parse stands.  What it cannot know: a new word that names an
attribute ("crimson" for red) ties to nothing, and its symbol counts as one the sentence does not
name.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import cast

from cerlla.domain.expression import Expr, fold, operands_of, parse
from cerlla.parser.analogy import CHECK_DISTANCE, Analogies
from cerlla.parser.search import MAX_LEAVES, grammar_search, parse_or_none
from cerlla.parser.spelling import inversions


def named_symbols(instruction: str, ties: Mapping[str, str]) -> list[str]:
    """The symbols ``ties`` (``{word: symbol}``) gives ``instruction``'s words, in the words' order."""
    return list(dict.fromkeys(ties[w] for w in instruction.split() if w in ties))


def literals(tree: Expr) -> set[tuple[str, bool]]:
    """``tree``'s symbols with their polarity, negations pushed to the leaves
    (``~(a & ~b)``: ``{(a, False), (b, True)}``)."""
    return fold(tree, lambda name: {(name, True)}, lambda found: {(n, not p) for n, p in found},
                set.union, set.union)


def disagreement(instruction: str, tree: Expr, ties: Mapping[str, str]) -> int:
    """How many of ``tree``'s symbols are tied to a word ``instruction`` lacks, plus how many
    symbols of its words ``tree`` leaves out.  Symbols tied to no word are not counted, and
    neither is the room's complement: symbols of absent words that ``tree`` only negates, while
    it leaves named ones out, with those it leaves out ("a red ball or a red box" as
    ``red & ~key``: the types that are not keys)."""
    named, used, signed = set(named_symbols(instruction, ties)), operands_of(tree), literals(tree)
    absent = (used & set(ties.values())) - named
    left_out = named - used
    complement = {s for s in absent if (s, True) not in signed}
    if complement and left_out:
        return len(absent - complement)
    return len(absent) + len(left_out)


def repeats(tree: Expr) -> int:
    """Leaves of ``tree`` beyond one per symbol (``a & (a | b)``: 1)."""
    leaves = fold(tree, lambda name: 1, lambda x: x, int.__add__, int.__add__)
    return leaves - len(operands_of(tree))


def flaws(instruction: str, text: str, tree: Expr, ties: Mapping[str, str],
          read: set[tuple[str, bool]]) -> tuple[int, ...]:
    """Rules 2-4 and the repair's order as a key to sort by, fewest flaws first:
    :func:`disagreement`, :func:`repeats`, literals of the greedy parse (``read``,
    :func:`literals`) kept (negated), and :func:`~cerlla.parser.spelling.inversions`.
    ``tree``: ``text`` parsed."""
    return (disagreement(instruction, tree, ties), repeats(tree), -len(literals(tree) & read),
            inversions(instruction, text, ties))


class GroundedParser:
    """A parser (:class:`~cerlla.parser.parsers.FinetunedParser` or
    :class:`~cerlla.parser.parsers.InContextParser`) whose :meth:`greedy` parse is grounded (the
    module's rules), or with ``analogy`` the analogy parse (:meth:`by_analogy`) where it has one
    (:meth:`t0`).
    ``signature``: ``tree -> 18-bit goal mask`` (``WVF.goal_signature``).  Everything else is the
    wrapped parser's."""

    def __init__(self, parser, signature: Callable[[Expr], int], analogy: bool = False):
        self.parser, self.signature, self.analogy = parser, signature, analogy
        self._analogies: tuple[int, Analogies | None] = (-1, None)
        self._memo: dict = {}
        """What each build of :meth:`analogies` leaves for the next (``Analogies``' ``memo``)."""

    def __getattr__(self, name: str):
        return getattr(self.parser, name)

    def greedy(self, instructions: Sequence[str]) -> list[str]:
        """The T=0 parse of each instruction (the plain greedy parse batched first)."""
        ties = self.parser.store.word_symbols()
        return [self.t0(i, plain, ties) for i, plain in zip(instructions, self.parser.greedy(instructions))]

    def samples(self, instruction: str, n: int, temperature: float, greedy_first: bool = False) -> list[str]:
        """The wrapped parser's samples, the greedy one first (``greedy_first``) as :meth:`t0` reads it."""
        rows = self.parser.samples(instruction, n, temperature, greedy_first)
        if greedy_first and rows:
            rows[0] = self.t0(instruction, rows[0], self.parser.store.word_symbols())
        return rows

    def t0(self, instruction: str, plain: str, ties: Mapping[str, str]) -> str:
        """The T=0 parse: ``plain`` where it rewards the instruction's verified goal set ("neither a
        key nor a ball": box); else (with ``analogy``) :meth:`by_analogy` where it answers; else
        :meth:`repaired` (the grounded parse)."""
        if self.verified(instruction, plain):
            return plain
        return (self.analogy and self.by_analogy(instruction)) or self.repaired(instruction, plain, ties)

    def analogies(self) -> Analogies:
        """The store's :class:`~cerlla.parser.analogy.Analogies`, built again when the store has changed."""
        store = self.parser.store
        version, built = self._analogies
        if version != store.version or built is None:
            built = Analogies(store.pairs(), store.word_symbols(), self.signature, self._memo)
            self._analogies = (store.version, built)
        return built

    def by_analogy(self, instruction: str) -> str | None:
        """The analogy parse (:meth:`~cerlla.parser.analogy.Analogies.nearest`) if there is one and
        it rewards some goal; None otherwise."""
        found = self.analogies().nearest(instruction)
        if found is None or not self.signature(parse(found[0])):
            return None
        return found[0]

    def analogy_read(self, instruction: str) -> tuple[str, float | None] | None:
        """``(expression, support)`` where the T=0 parse of ``instruction`` is the analogy parse
        whatever the model writes (with ``analogy``, for a sentence with no verified example, where
        :meth:`by_analogy` answers): the parse, and how much of the store backs it
        (:meth:`~cerlla.parser.analogy.Analogies.support`).  Support is None where the analogy
        itself is the doubt: the reading is more than ``CHECK_DISTANCE`` word edits from the
        stored forms, or a word it does not read is one the store never held (it may mean
        anything: "excluding") or one the store associates with a symbol
        (:meth:`~cerlla.parser.store.ExampleStore.associations`; a word every stored sentence
        holds tells nothing by it) but does not tie ("sphere" beside "spheres").  None where the
        T=0 parse is not the analogy's."""
        if not self.analogy or instruction in self.parser.store.examples:
            return None
        text = self.by_analogy(instruction)
        if text is None:
            return None
        analogies = self.analogies()
        _, edits, support = cast(tuple[str, float, float], analogies.nearest_reading(instruction))
        unread = {word for word in instruction.split() if word not in analogies.ties and word not in analogies.weight}
        doubt = (edits > CHECK_DISTANCE or not unread <= analogies.vocabulary
                 or self.parser.store.associations(unread - analogies.everywhere))
        return text, None if doubt else support

    def nearness(self, instruction: str) -> float:
        """How near ``instruction`` is to the forms the store verified, in [0, 1]: 1 where its
        nearest reading (:meth:`~cerlla.parser.analogy.Analogies.nearest_reading`) is within
        ``CHECK_DISTANCE`` word edits of the stored forms, ``CHECK_DISTANCE / edits`` beyond, 0
        where no stored form has as many slots (nothing verified is read like it); 1 without
        ``analogy``.  What the beam's agreement is weighed by in ``cerlla parse``'s confidence."""
        if not self.analogy:
            return 1.0
        found = self.analogies().nearest_reading(instruction)
        if found is None:
            return 0.0
        return min(1.0, CHECK_DISTANCE / found[1]) if found[1] > 0 else 1.0

    def verified(self, instruction: str, text: str) -> bool:
        """Does ``text`` parse and reward the goals of ``instruction``'s verified example?"""
        tree, goals = parse_or_none(text), self.parser.store.verified_goals(instruction, self.signature)
        return goals is not None and tree is not None and self.signature(tree) == goals

    def repaired(self, instruction: str, plain: str, ties: Mapping[str, str]) -> str:
        """``plain`` or the candidate the module's rules prefer to it."""
        plain_tree = parse_or_none(plain)
        goals = self.signature(plain_tree) if plain_tree is not None else 0
        named = named_symbols(instruction, ties)
        candidates = {plain: plain_tree} if plain_tree is not None else {}
        if len(named) <= MAX_LEAVES:
            for text in grammar_search(named, MAX_LEAVES, len(named)):
                tree = parse(text)
                if len(operands_of(tree)) == len(named):
                    candidates.setdefault(text, tree)
        read = literals(plain_tree) if plain_tree is not None else set()
        only_repeats = goals and disagreement(instruction, plain_tree, ties) == 0
        ranked: dict[str, tuple[int, ...]] = {}
        for text, tree in candidates.items():
            signature = goals if text == plain else self.signature(tree)
            if signature:
                *rules, order = flaws(instruction, text, tree, ties, read)
                ranked[text] = (*rules, bool(only_repeats and signature != goals), order)
        if not ranked:
            return plain
        best = min(ranked.values())
        if plain in ranked and (ranked[plain][:3] == best[:3] or best[2] == 0):
            return plain                                   # nothing to repair, or nothing to repair it from
        return self.parser.likeliest(instruction, [text for text, rank in ranked.items() if rank == best])
