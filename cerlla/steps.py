"""The one counter of environment steps, the project's unit of cost.

Every consumer of environment steps (learning, validation rollouts,
evaluation) adds to a :class:`StepCounter` under a named purpose, so a run
can report exactly what it spent on what.
"""

from __future__ import annotations

from collections import Counter


class StepCounter:
    """Environment steps spent, by purpose (``"train"``, ``"eval"``, ``"validate"``, ...)."""

    def __init__(self, spent: dict[str, int] | None = None):
        self.spent: Counter[str] = Counter(spent or {})

    def add(self, purpose: str, steps: int) -> None:
        if steps < 0:
            raise ValueError(f"negative step count {steps}")
        self.spent[purpose] += int(steps)

    def __getitem__(self, purpose: str) -> int:
        return self.spent[purpose]

    @property
    def total(self) -> int:
        return sum(self.spent.values())

    def to_dict(self) -> dict[str, int]:
        return dict(self.spent)
