"""The store of verified in-context examples, with BM25 retrieval.

An example is an instruction and an expression whose composed WVF passed
validation in the environment.  One expression per instruction: a new one
replaces the stored one only if it is shorter (the paper's length
regularisation; ``length`` counts operands and operators).  The store is an
append-only JSONL file, so a killed run loses nothing it had verified.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from cerlla.domain.expression import length, operands_of, parse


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

    @property
    def length(self) -> int:
        return length(parse(self.expression))


class ExampleStore:
    """Verified ``instruction -> expression`` examples; optionally backed by a JSONL file."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path else None
        self.examples: dict[str, Example] = {}
        self._index = None
        if self.path and self.path.exists():
            for line in self.path.read_text().splitlines():
                if line.strip():
                    self._keep(Example(**json.loads(line)))

    def __len__(self) -> int:
        return len(self.examples)

    def __contains__(self, instruction: str) -> bool:
        return instruction in self.examples

    def _keep(self, example: Example) -> bool:
        old = self.examples.get(example.instruction)
        if old is not None and old.length <= example.length:
            return False
        self.examples[example.instruction] = example
        self._index = None
        return True

    def add(self, example: Example) -> bool:
        """Store ``example`` unless the instruction already has one at most as long; True if kept."""
        kept = self._keep(example)
        if kept and self.path:
            with self.path.open("a") as f:
                f.write(json.dumps(asdict(example)) + "\n")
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

    def associated_symbols(self, instruction: str, k: int = 2) -> list[str]:
        """Up to ``k`` symbols the stored examples tie to ``instruction``'s words, strongest
        first.  A symbol goes with a word by P(symbol in expression | word in instruction) -
        P(symbol in expression | word not in instruction) over the store, and counts where that
        reaches ``ASSOCIATION_FLOOR`` ("red" -> the symbol in every verified red task's
        expression; "not" and "object", spread over every symbol, tie to none).  Learnt from
        the verified examples alone: the symbols' meanings stay hidden."""
        stored = [(set(e.instruction.split()), set(operands_of(parse(e.expression))))
                  for e in self.examples.values()]
        strength: dict[str, float] = {}
        for word in set(instruction.split()):
            with_word = [symbols for words, symbols in stored if word in words]
            without = [symbols for words, symbols in stored if word not in words]
            for symbol in set().union(*with_word):
                given = sum(symbol in s for s in with_word) / len(with_word)
                otherwise = sum(symbol in s for s in without) / len(without) if without else 0.0
                if given - otherwise >= ASSOCIATION_FLOOR:
                    strength[symbol] = max(strength.get(symbol, 0.0), given - otherwise)
        return sorted(strength, key=lambda symbol: (-strength[symbol], symbol))[:k]
