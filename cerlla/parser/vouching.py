"""Readings the run's own record vouches for: goal verification without rivals (``--vouch``).

Goal verification rules out every rival of a candidate before it keeps one: about ten goal labels a
sentence, in rooms of five objects where the goal wanted is often absent.  A run that has watched
its zero-shot reading turn out right, sentence after sentence, may trust it for the next one made
of the same words:

- a task's *reading* is the goal signature of its T=0 parse when the loop first meets it;
- when goal verification then keeps a goal set for the task by ruling out its rivals, every word
  of its instruction is marked right if the reading was that goal set, wrong if not
  (:class:`WordRecord`);
- a task is *vouched for* when every word of its instruction has ``MIN_RECORD`` right marks or
  more and no wrong one, and its T=0 parse is the analogy parse with no doubt on it
  (:meth:`~cerlla.parser.grounding.GroundedParser.analogy_read`: near the stored forms, every word
  read or known).  Its reading then stands without rivals and its own episodes check it: one lost
  rules it out and the rivals come back (:meth:`cerlla.parser.learn.Learner.verified_by_goals`).

One wrong reading bars all of its words for the rest of the run, so a run whose reading errs falls
back to full verification.  Vouched examples are marked in the store and never count as marks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

MIN_RECORD = 3
"""Right marks (and no wrong one) each word of an instruction needs before its reading is vouched for."""


@dataclass
class WordRecord:
    """How often the zero-shot reading of a sentence holding each word was the goal set its episodes
    settled: ``{word: count}`` of right and of wrong readings."""

    right: dict[str, int] = field(default_factory=dict)
    wrong: dict[str, int] = field(default_factory=dict)

    def mark(self, instruction: str, reading_was_right: bool) -> None:
        """One settled task: each distinct word of ``instruction`` gains a right or a wrong mark."""
        marks = self.right if reading_was_right else self.wrong
        for word in set(instruction.split()):
            marks[word] = marks.get(word, 0) + 1

    def vouches_for(self, instruction: str) -> bool:
        """Has every word of ``instruction`` ``MIN_RECORD`` right marks or more and no wrong one?"""
        return all(self.right.get(word, 0) >= MIN_RECORD and not self.wrong.get(word)
                   for word in instruction.split())
