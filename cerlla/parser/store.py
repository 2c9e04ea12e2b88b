"""The store of verified in-context examples, with BM25 retrieval.

An example is an instruction and an expression whose composed WVF passed
validation in the environment.  One expression per instruction: a new one
replaces the stored one only if it is shorter (the paper's length
regularisation; ``length`` counts operands and operators).  The store is an
append-only JSONL file, so a killed run loses nothing it had verified.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cerlla.domain.expression import Expr, length, operands_of, parse

if TYPE_CHECKING:
    import bm25s

ASSOCIATION_FLOOR = 0.3
"""Least association (a difference of two frequencies) that ties a symbol to a word."""


@dataclass
class Example:
    instruction: str
    expression: str
    success: float
    """Success rate the expression got in validation."""
    env_steps: int
    """Environment steps of the run when it was verified."""
    vouched: bool = False
    """Kept on the run's record of its readings, its rivals not ruled out (``cerlla.parser.vouching``);
    written to the store only when true."""

    @property
    def length(self) -> int:
        return length(parse(self.expression))

    @property
    def symbols(self) -> set[str]:
        """The symbols the expression uses."""
        return set(operands_of(parse(self.expression)))


REQUIRED_KEYS: dict[str, type | tuple[type, ...]] = {"instruction": str, "expression": str, "success": (int, float),
                                                    "env_steps": int}
"""The keys of every line of the store and their types (a bool is not taken for a number)."""
OPTIONAL_KEYS: dict[str, type | tuple[type, ...]] = {"vouched": bool}
"""Keys a line may leave out (their :class:`Example` defaults), and their types."""


def example_of(entry) -> Example:
    """The :class:`Example` a line of the store holds, or a ValueError saying what is wrong with it."""
    if not isinstance(entry, dict):
        raise ValueError(f"expected an object, got {type(entry).__name__}")
    for key in entry:
        if key not in REQUIRED_KEYS and key not in OPTIONAL_KEYS:
            raise ValueError(f"unknown key {key!r}")
    for key in REQUIRED_KEYS:
        if key not in entry:
            raise ValueError(f"missing key {key!r}")
    for key, value in entry.items():
        kind = REQUIRED_KEYS.get(key) or OPTIONAL_KEYS[key]
        if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
            expected = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
            raise ValueError(f"{key!r} has the wrong type ({type(value).__name__}; expected {expected})")
    if not 0 <= entry["success"] <= 1:                     # NaN fails both
        raise ValueError(f"'success' is a rate in [0, 1], got {entry['success']}")
    if entry["env_steps"] < 0:
        raise ValueError(f"'env_steps' is a step count, got {entry['env_steps']}")
    parse(entry["expression"])                             # an ExpressionError (a ValueError) names the position
    return Example(**entry)


class ExampleStore:
    """Verified ``instruction -> expression`` examples; optionally backed by a JSONL file."""

    def __init__(self, path: str | Path | None = None, report=None, read_only: bool = False):
        """``report``: where to say that a torn last line (a kill during an append) was dropped
        (default: standard error).  ``read_only``: a reader of another process's run (``cerlla
        parse``, ``--start-from``): the file is never written, a torn last line is left out in
        memory (its run drops it from the file when it resumes), and :meth:`add` keeps examples in
        memory only."""
        self.path = Path(path) if path else None
        self.read_only = read_only
        self.examples: dict[str, Example] = {}
        self.version = 0
        """Counts the changes to ``examples``."""
        self._index: bm25s.BM25 | None = None
        self._ties: tuple[int, dict[str, str]] = (-1, {})
        """:meth:`word_symbols` at the ``version`` it was worked out for."""
        if self.path and self.path.exists():
            self._load(report or (lambda line: print(line, file=sys.stderr)))

    def _load(self, report) -> None:
        """Read the JSONL file; a line that is not a whole example is a ValueError naming it, except
        a torn last line, which is reported and dropped: from the file (rewritten atomically), or
        ``read_only`` from what is read only."""
        from cerlla.io import atomic_write_text

        assert self.path is not None                       # only a store backed by a file is loaded
        try:
            text = self.path.read_text()
        except UnicodeDecodeError as err:
            number = self.path.read_bytes().count(b"\n", 0, err.start) + 1
            raise ValueError(f"{self.path}, line {number}: not a verified example (not UTF-8 text: {err.reason})") from None
        lines = text.split("\n")                           # not splitlines: U+2028 may be in a string
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                self._keep(example_of(json.loads(line)))
            except (TypeError, ValueError, RecursionError) as err:    # RecursionError: nested too deeply
                torn = number == len(lines) and not text.endswith("\n") and isinstance(err, json.JSONDecodeError)
                if not torn:
                    raise ValueError(f"{self.path}, line {number}: not a verified example ({err})") from None
                if self.read_only:
                    report(f"{self.path}, line {number}: a torn last line (an append cut short) is left out")
                    continue
                atomic_write_text(self.path, "".join(f"{kept}\n" for kept in lines[:-1]))
                report(f"{self.path}, line {number}: a torn last line (an append cut short) was dropped")

    def __len__(self) -> int:
        return len(self.examples)

    def __contains__(self, instruction: str) -> bool:
        return instruction in self.examples

    def _keep(self, example: Example) -> bool:
        old = self.examples.get(example.instruction)
        if old is not None and old.length <= example.length:
            return False
        self.examples[example.instruction] = example
        self.version += 1
        self._index = None
        return True

    def add(self, example: Example) -> bool:
        """Store ``example`` unless the instruction already has one at most as long; True if kept."""
        kept = self._keep(example)
        if kept and self.path and not self.read_only:
            from cerlla.io import failpoint

            entry = asdict(example)
            if not example.vouched:
                del entry["vouched"]
            line = json.dumps(entry) + "\n"
            with self.path.open("a") as f:
                f.write(line[: len(line) // 2])
                f.flush()
                failpoint("append")                    # the crash tests' torn line
                f.write(line[len(line) // 2:])
        return kept

    def pairs(self) -> list[tuple[str, str]]:
        return [(e.instruction, e.expression) for e in self.examples.values()]

    def retrieve(self, command: str, k: int = 10) -> list[tuple[str, str]]:
        """The ``k`` stored examples whose instructions are nearest ``command`` by BM25, nearest first."""
        if not self.examples:
            return []
        import bm25s

        items = list(self.examples.values())
        if self._index is None:
            self._index = bm25s.BM25()
            self._index.index(bm25s.tokenize([e.instruction for e in items], stopwords=None,
                                             show_progress=False), show_progress=False)
        k = min(k, len(items))
        docs, _ = self._index.retrieve(bm25s.tokenize([command], stopwords=None, show_progress=False),
                                       k=k, show_progress=False)
        return [(items[i].instruction, items[i].expression) for i in docs[0].tolist()]

    def associations(self, words) -> dict[tuple[str, str], float]:
        """``{(word, symbol): strength}`` for each of ``words`` and each symbol of the stored
        expressions whose instructions hold it, where the strength P(symbol in expression | word in
        instruction) - P(symbol in expression | word not in instruction) over the store reaches
        ``ASSOCIATION_FLOOR`` ("red" -> the symbol in every verified red task's expression; "not"
        and "object", spread over every symbol, tie to none).  Learnt from the verified examples
        alone: the symbols' meanings stay hidden."""
        stored = [(set(e.instruction.split()), e.symbols) for e in self.examples.values()]
        strength = {}
        for word in set(words):
            with_word = [symbols for ws, symbols in stored if word in ws]
            without = [symbols for ws, symbols in stored if word not in ws]
            for symbol in set().union(*with_word):
                given = sum(symbol in s for s in with_word) / len(with_word)
                otherwise = sum(symbol in s for s in without) / len(without) if without else 0.0
                if given - otherwise >= ASSOCIATION_FLOOR:
                    strength[word, symbol] = given - otherwise
        return strength

    def associated_symbols(self, instruction: str, k: int = 2) -> list[str]:
        """Up to ``k`` symbols the stored examples tie to ``instruction``'s words
        (:meth:`associations`), strongest first."""
        strength: dict[str, float] = {}
        for (_, symbol), value in self.associations(instruction.split()).items():
            strength[symbol] = max(strength.get(symbol, 0.0), value)
        return sorted(strength, key=lambda symbol: (-strength[symbol], symbol))[:k]

    def verified_goals(self, instruction: str, signature: Callable[[Expr], int]) -> int | None:
        """The goal signature (``signature``, e.g. :meth:`WVF.goal_signature`) of ``instruction``'s
        verified example; None when the store holds none for it."""
        stored = self.examples.get(instruction)
        return None if stored is None else signature(parse(stored.expression))

    def vocabulary(self) -> set[str]:
        """The words of the stored instructions."""
        return {w for e in self.examples.values() for w in e.instruction.split()}

    def word_symbols(self) -> dict[str, str]:
        """``{word: symbol}`` for the words and symbols of the store that are each other's strongest
        association (:meth:`associations`): "red" and the red symbol, once verified red tasks use it.
        Worked out once per :attr:`version`; the caller gets its own copy."""
        if self._ties[0] != self.version:
            self._ties = (self.version, self._mutual_ties())
        return dict(self._ties[1])

    def _mutual_ties(self) -> dict[str, str]:
        strength = self.associations(self.vocabulary())
        best_symbol: dict[str, str] = {}
        best_word: dict[str, str] = {}
        for (word, symbol), value in sorted(strength.items()):
            if value > strength.get((word, best_symbol.get(word, "")), -1.0):
                best_symbol[word] = symbol
            if value > strength.get((best_word.get(symbol, ""), symbol), -1.0):
                best_word[symbol] = word
        return {w: s for w, s in best_symbol.items() if best_word.get(s) == w}

    def substitutions(self) -> list[tuple[str, str]]:
        """Pairs made from the stored ones by swapping one word for another of its kind, and its
        symbol for the other's (compositional data augmentation in the manner of GECA, Andreas
        2020): "pick up a yellow box" -> ``A & B`` gives "pick up a yellow key" -> ``A & C`` when
        "box" ties to ``B`` and "key" to ``C`` (:meth:`word_symbols`).  Two words are of a kind
        when some stored instruction holds each in the same context (the rest of its words, in
        order).  Stored instructions keep their own expressions; of two made for one instruction
        the shorter stays."""
        ties = self.word_symbols()
        contexts: dict[str, set[tuple]] = {}
        for e in self.examples.values():
            words = e.instruction.split()
            for n, w in enumerate(words):
                if w in ties:
                    contexts.setdefault(w, set()).add(tuple(words[:n] + ["_"] + words[n + 1:]))
        kind = {w: {v for v in contexts if v != w and contexts[v] & contexts[w]} for w in contexts}
        made: dict[str, str] = {}
        for e in self.examples.values():
            words, symbols = e.instruction.split(), e.symbols
            for n, w in enumerate(words):
                symbol = ties.get(w)
                if symbol not in symbols:
                    continue
                for other in sorted(kind.get(w, ())):
                    if other in words or ties[other] in symbols:
                        continue
                    instruction = " ".join(words[:n] + [other] + words[n + 1:])
                    expression = re.sub(rf"\b{symbol}\b", ties[other], e.expression)
                    if instruction in self.examples:
                        continue
                    if instruction not in made or length(parse(expression)) < length(parse(made[instruction])):
                        made[instruction] = expression
        return sorted(made.items())
