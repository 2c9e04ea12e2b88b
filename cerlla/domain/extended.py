"""The extended family: English instructions over the 18 objects, made by a small generator.

Where the paper's 162 tasks come from 12 templates with one colour and one
type each, this family has every Boolean *form* up to four attribute slots
that English says plainly: one attribute ("a key", "a red thing"), two of a
kind ("a red or blue key"... "an object that is neither red nor blue", "a key or
a ball"), a colour and a type in every and/or/not shape ("anything but a red
key"), three attributes ("a key that is neither red nor green") and two objects
("a yellow ball or a purple box").  Each instance of a form is said twice, each
time with a verb, a noun and a frame drawn from the lists below by a seeded
generator, so the family is the same on every machine.

A form is ``(name, slots, expression template, predicate, noun phrases)``.
The expression template gives the ground truth over attribute names; the
predicate says the same in Python, over one object ``(colour, type)``, and the
tests check the two agree on all 18 objects (a brute-force truth table).

Splits (:func:`split`), fixed and documented:

- ``forms``: the forms in :data:`HELD_OUT_FORMS` are never seen in training.
- ``words``: instructions with a verb, noun or frame of :data:`HELD_OUT_WORDS` are held out.
- ``random``: a seeded 80/20 split (seed :data:`RANDOM_SPLIT_SEED`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import combinations, permutations, product

import numpy as np

from cerlla.domain.attributes import COLOURS, TYPES
from cerlla.domain.tasks import Task

VERBS: tuple[str, ...] = ("pick up", "grab", "fetch", "get", "bring me", "take", "collect", "lift", "find")
NOUNS: tuple[str, ...] = ("object", "thing", "item")
FRAMES: tuple[str, ...] = ("{v} {np}", "please {v} {np}", "{v} {np} please", "I want you to {v} {np}",
                           "could you {v} {np}", "can you {v} {np}", "go and {v} {np}", "I want {np}",
                           "I need {np}")
"""How a verb ``{v}`` and a noun phrase ``{np}`` make a sentence (the last two need no verb)."""

Predicate = Callable[[str, str, dict], bool]
"""``(colour, type, slots)`` -> does the object satisfy the form with these slot values?"""


@dataclass(frozen=True)
class Form:
    """A Boolean shape and the English noun phrases that say it.

    Attributes:
        name: what the form says, e.g. ``"c or c"``.
        slots: the attribute slots, ``"c"``/``"c2"`` colours, ``"t"``/``"t2"`` types.
        expression: the ground truth over the slots, e.g. ``"{c} | {c2}"``.
        predicate: the same meaning in Python (checked against ``expression`` in the tests).
        phrases: noun phrases; ``{n}`` is a noun of :data:`NOUNS`, ``{a_n}`` the noun with its article.
    """

    name: str
    slots: tuple[str, ...]
    expression: str
    predicate: Predicate
    phrases: tuple[str, ...]


FORMS: tuple[Form, ...] = (
    Form("t", ("t",), "{t}", lambda c, t, s: t == s["t"], ("a {t}", "any {t}")),
    Form("c", ("c",), "{c}", lambda c, t, s: c == s["c"], ("a {c} {n}", "anything {c}")),
    Form("not t", ("t",), "~{t}", lambda c, t, s: t != s["t"],
         ("{a_n} that is not a {t}", "anything but a {t}")),
    Form("not c", ("c",), "~{c}", lambda c, t, s: c != s["c"],
         ("{a_n} that is not {c}", "anything that is not {c}")),
    Form("c and t", ("c", "t"), "{c} & {t}", lambda c, t, s: c == s["c"] and t == s["t"],
         ("a {c} {t}", "the {c} {t}")),
    Form("t and not c", ("c", "t"), "~{c} & {t}", lambda c, t, s: c != s["c"] and t == s["t"],
         ("a {t} that is not {c}", "a {t} that isn't {c}")),
    Form("c and not t", ("c", "t"), "{c} & ~{t}", lambda c, t, s: c == s["c"] and t != s["t"],
         ("a {c} {n} that is not a {t}", "a {c} {n} but not a {t}")),
    Form("neither c nor t", ("c", "t"), "~{c} & ~{t}", lambda c, t, s: c != s["c"] and t != s["t"],
         ("{a_n} that is neither {c} nor a {t}", "anything that is neither {c} nor a {t}")),
    Form("c or t", ("c", "t"), "{c} | {t}", lambda c, t, s: c == s["c"] or t == s["t"],
         ("a {t} or a {c} {n}", "a {c} {n} or a {t}")),
    Form("c or not t", ("c", "t"), "{c} | ~{t}", lambda c, t, s: c == s["c"] or t != s["t"],
         ("a {c} {n} or anything that is not a {t}", "a {c} {n} or {a_n} that is not a {t}")),
    Form("t or not c", ("c", "t"), "~{c} | {t}", lambda c, t, s: c != s["c"] or t == s["t"],
         ("a {t} or {a_n} that is not {c}", "a {t} or anything that is not {c}")),
    Form("not (c and t)", ("c", "t"), "~({c} & {t})", lambda c, t, s: not (c == s["c"] and t == s["t"]),
         ("anything but a {c} {t}", "{a_n} that is not a {c} {t}")),
    Form("c or c", ("c", "c2"), "{c} | {c2}", lambda c, t, s: c in (s["c"], s["c2"]),
         ("a {c} or {c2} {n}", "{a_n} that is {c} or {c2}")),
    Form("t or t", ("t", "t2"), "{t} | {t2}", lambda c, t, s: t in (s["t"], s["t2"]),
         ("a {t} or a {t2}", "either a {t} or a {t2}")),
    Form("neither c nor c", ("c", "c2"), "~{c} & ~{c2}", lambda c, t, s: c not in (s["c"], s["c2"]),
         ("{a_n} that is neither {c} nor {c2}", "anything that is neither {c} nor {c2}")),
    Form("neither t nor t", ("t", "t2"), "~{t} & ~{t2}", lambda c, t, s: t not in (s["t"], s["t2"]),
         ("{a_n} that is neither a {t} nor a {t2}", "anything but a {t} or a {t2}")),
    Form("(c or c) and t", ("c", "c2", "t"), "({c} | {c2}) & {t}",
         lambda c, t, s: c in (s["c"], s["c2"]) and t == s["t"],
         ("a {c} or {c2} {t}", "a {t} that is {c} or {c2}")),
    Form("t and neither c nor c", ("c", "c2", "t"), "{t} & ~{c} & ~{c2}",
         lambda c, t, s: c not in (s["c"], s["c2"]) and t == s["t"],
         ("a {t} that is neither {c} nor {c2}", "a {t} that is not {c} and not {c2}")),
    Form("c and (t or t)", ("c", "t", "t2"), "{c} & ({t} | {t2})",
         lambda c, t, s: c == s["c"] and t in (s["t"], s["t2"]),
         ("a {c} {t} or a {c} {t2}", "a {c} {n} that is a {t} or a {t2}")),
    Form("c and t, or c", ("c", "t", "c2"), "({c} & {t}) | {c2}",
         lambda c, t, s: (c == s["c"] and t == s["t"]) or c == s["c2"],
         ("a {c} {t} or a {c2} {n}", "a {c2} {n} or a {c} {t}")),
    Form("c and t, or t", ("c", "t", "t2"), "({c} & {t}) | {t2}",
         lambda c, t, s: (c == s["c"] and t == s["t"]) or t == s["t2"],
         ("a {c} {t} or a {t2}", "a {t2} or a {c} {t}")),
    Form("c and t, or c and t", ("c", "t", "c2", "t2"), "({c} & {t}) | ({c2} & {t2})",
         lambda c, t, s: (c, t) in ((s["c"], s["t"]), (s["c2"], s["t2"])),
         ("a {c} {t} or a {c2} {t2}", "either a {c} {t} or a {c2} {t2}")),
)

HELD_OUT_FORMS: tuple[str, ...] = ("not (c and t)", "neither c nor c", "(c or c) and t", "c and t, or t")
"""The forms of the ``forms`` split's test half: each is made of pieces other forms show."""
HELD_OUT_WORDS: tuple[str, ...] = ("lift", "collect", "item", "could you {v} {np}", "go and {v} {np}")
"""Verbs, nouns and frames of the ``words`` split's test half."""
RANDOM_SPLIT_SEED = 0
RANDOM_TEST_SHARE = 0.2
GENERATOR_SEED = 2024
"""The seed of the word draws: change it and the family changes."""
PHRASINGS = 2
"""Sentences made for each instance of a form."""


@dataclass(frozen=True)
class Generated:
    """One generated instruction with what made it (for the splits)."""

    task: Task
    form: str
    verb: str | None
    noun: str | None
    frame: str

    @property
    def words(self) -> set[str]:
        """The held-out-able words it uses: its verb, noun and frame."""
        return {w for w in (self.verb, self.noun, self.frame) if w is not None}


def instances(form: Form) -> list[dict[str, str]]:
    """Every assignment of attributes to the form's slots: distinct colours (types) in the
    ``c``/``c2`` (``t``/``t2``) slots, unordered where the form is symmetric in them."""
    colours = [s for s in form.slots if s.startswith("c")]
    types = [s for s in form.slots if s.startswith("t")]
    symmetric = form.name in ("c or c", "t or t", "neither c nor c", "neither t nor t", "(c or c) and t",
                              "t and neither c nor c", "c and (t or t)")
    pick = combinations if symmetric else permutations
    out = []
    for cs in (pick(COLOURS, len(colours)) if form.name != "c and t, or c and t" else product(COLOURS, repeat=2)):
        for ts in (pick(TYPES, len(types)) if form.name != "c and t, or c and t" else product(TYPES, repeat=2)):
            slots = dict(zip(colours, cs)) | dict(zip(types, ts))
            if form.name == "c and t, or c and t" and (slots["c"], slots["t"]) >= (slots["c2"], slots["t2"]):
                continue                                   # one of each unordered pair of distinct objects
            out.append(slots)
    return out


def _article(noun_phrase: str) -> str:
    """``a`` -> ``an`` before a vowel."""
    words = noun_phrase.split(" ")
    for i in range(len(words) - 1):
        if words[i] == "a" and words[i + 1][0] in "aeiou":
            words[i] = "an"
    return " ".join(words)


def generate() -> list[Generated]:
    """The extended family, in a fixed order (form, instance, phrasing)."""
    rng = np.random.default_rng(GENERATOR_SEED)
    out, seen = [], set()
    for form in FORMS:
        for slots in instances(form):
            for phrasing in range(PHRASINGS):
                phrase = form.phrases[phrasing % len(form.phrases)]
                noun = NOUNS[rng.integers(len(NOUNS))] if "{n}" in phrase or "{a_n}" in phrase else None
                frame = FRAMES[rng.integers(len(FRAMES))]
                verb = VERBS[rng.integers(len(VERBS))] if "{v}" in frame else None
                np_text = _article(phrase.format(n=noun, a_n=f"a {noun}", **slots))
                instruction = frame.format(v=verb, np=np_text)
                if instruction in seen:
                    continue
                seen.add(instruction)
                out.append(Generated(Task(instruction, form.expression.format(**slots)), form.name, verb, noun, frame))
    return out


def split(kind: str, generated: list[Generated] | None = None) -> tuple[list[Task], list[Task]]:
    """``(train, test)`` tasks of the extended family for a split ``kind``: ``forms``, ``words`` or ``random``."""
    generated = generated if generated is not None else generate()
    if kind == "forms":
        test = [g.form in HELD_OUT_FORMS for g in generated]
    elif kind == "words":
        test = [bool(g.words & set(HELD_OUT_WORDS)) for g in generated]
    elif kind == "random":
        order = np.random.default_rng(RANDOM_SPLIT_SEED).permutation(len(generated))
        chosen = set(order[: round(RANDOM_TEST_SHARE * len(generated))].tolist())
        test = [i in chosen for i in range(len(generated))]
    else:
        raise ValueError(f"unknown split {kind!r}: expected forms, words or random")
    return ([g.task for g, t in zip(generated, test) if not t], [g.task for g, t in zip(generated, test) if t])
