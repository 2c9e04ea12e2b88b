"""What episodes have shown of an instruction's goal set, and which goals to try next.

Rewards in the room are deterministic: picking up goal ``g`` (one of the WVF's 18 goal outputs,
known by its index alone) under an instruction is rewarded every time or never.  So one episode
that picks ``g`` settles whether ``g`` is in the instruction's goal set, for every candidate at
once.  :class:`GoalLabels` keeps what was settled; a candidate expression (its goal signature, read
off the WVF's values) is still possible only if it rewards every goal seen rewarded and none seen
unrewarded.  Among the possible candidates, the goals on which they disagree are the ones worth an
episode (:func:`disputed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import reduce

from cerlla.domain.attributes import NUM_OBJECTS

ALL_GOALS = (1 << NUM_OBJECTS) - 1
"""The 18-bit mask of every goal."""


@dataclass
class GoalLabels:
    """The goals seen rewarded (``right``) and unrewarded (``wrong``) under one instruction, as
    18-bit masks."""

    right: int = 0
    wrong: int = 0

    def add(self, goal: int, rewarded: bool) -> None:
        """One episode's outcome: ``goal`` (an index, or -1 when nothing was picked up) and its reward."""
        if goal >= 0:
            if rewarded:
                self.right |= 1 << goal
            else:
                self.wrong |= 1 << goal

    @property
    def unlabelled(self) -> int:
        """The goals no episode has settled yet."""
        return ALL_GOALS & ~(self.right | self.wrong)

    def allows(self, signature: int) -> bool:
        """Could an expression with this goal signature be the instruction's meaning?"""
        return not signature & self.wrong and not self.right & ~signature


def disputed(best: int, rivals: list[int], labels: GoalLabels) -> int:
    """The unsettled goals on which some rival signature disagrees with ``best``: the goals whose
    outcome would rule a candidate out."""
    return reduce(lambda mask, rival: mask | (rival ^ best), rivals, 0) & labels.unlabelled


def destinations(reachable: list[int], best: int, disputed_goals: int, labels: GoalLabels) -> list[int]:
    """Where to send each episode, given the goals reachable in its room (``reachable``, masks):
    to the disputed goals it can reach; failing those, nowhere (0: it plays the best candidate,
    whose own success is the rest of its check) if the room holds one of the best candidate's goals;
    failing that, to the unsettled goals it can reach, or to any it can reach (an episode always
    settles something)."""
    def where(room: int) -> int:
        if room & disputed_goals:
            return room & disputed_goals
        if room & best:
            return 0
        return room & labels.unlabelled or room
    return [where(room) for room in reachable]


def own_episodes_needed(wins: int, played: int, threshold: float, least: int, most: int) -> int:
    """How many more episodes the best candidate must play itself, all of them won, before its own
    check can pass (``least`` or more played, ``threshold`` of them won), at most ``most``: once no
    rival is left, a wave plays just these, not a whole one."""
    short = max(least - played, 0)
    if wins + short >= threshold * (played + short):
        return min(short, most)
    if threshold >= 1:
        return most
    return min(max(short, math.ceil((threshold * played - wins) / (1 - threshold) - 1e-9)), most)
