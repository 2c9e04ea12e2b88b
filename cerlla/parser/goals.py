"""What episodes have shown of an instruction's goal set, and which goals to try next.

Rewards in the room are deterministic: picking up goal ``g`` (one of the WVF's 18 goal outputs,
known by its index alone) under an instruction is rewarded every time or never.  So one episode
that picks ``g`` settles whether ``g`` is in the instruction's goal set, for every candidate at
once.  :class:`GoalLabels` keeps what was settled; a candidate expression (its goal signature, read
off the WVF's values) is still possible only if it rewards every goal seen rewarded and none seen
unrewarded.  Among the possible candidates, the goals on which they disagree are the ones worth an
episode, the more of them a goal tells apart the better (:func:`destinations`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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


def destinations(reachable: list[int], best: int, rivals: list[int], labels: GoalLabels) -> list[int]:
    """Where to send each episode of a wave, given the goals reachable in its room (``reachable``,
    masks): to the unsettled goals it can reach that rule out the most ``rivals`` (signatures that
    disagree with ``best`` there: settling the goal as ``best`` says rules each of them out), the
    rivals that the wave's earlier episodes are already sent to rule out not counted again (a
    greedy cover of the rivals by the wave's goals); failing any goal that rules one out, nowhere
    (0: it plays the best candidate, whose own success is the rest of its check) if the room holds
    one of the best candidate's goals; failing that, to the unsettled goals it can reach, or to any
    it can reach (an episode always settles something)."""
    left = list(rivals)
    sent = []
    for room in reachable:
        ruled_out = {goal: sum((rival ^ best) >> goal & 1 for rival in left)
                     for goal in range(NUM_OBJECTS) if (room & labels.unlabelled) >> goal & 1}
        most = max(ruled_out.values(), default=0)
        if most:
            chosen = sum(1 << goal for goal, count in ruled_out.items() if count == most)
            sent.append(chosen)                           # it picks the nearest of them: rule out what all rule out
            left = [rival for rival in left if ~(rival ^ best) & chosen]
        else:
            sent.append(0 if room & best else room & labels.unlabelled or room)
    return sent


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
