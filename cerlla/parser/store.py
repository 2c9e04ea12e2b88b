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

from cerlla.domain.expression import length, parse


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
