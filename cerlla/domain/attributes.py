"""The attributes of the BabyAI pickup domain and the 18 objects they make.

Colours and types are spelled as Minigrid spells them.  An object is a
``(colour, type)`` pair; objects are numbered ``0..17`` in the order of
:data:`OBJECTS` (colour-major), and a *goal set* is an 18-bit integer mask
over those indices, so set algebra on goals is integer bit algebra.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import cast

COLOURS: tuple[str, ...] = ("red", "green", "blue", "purple", "yellow", "grey")
"""The six colours, in Minigrid's ``COLOR_NAMES`` order."""

TYPES: tuple[str, ...] = ("key", "ball", "box")
"""The three pick-up-able object types."""

ATTRIBUTES: tuple[str, ...] = COLOURS + TYPES
"""The nine attributes, one basis task each: six colours then three types."""

OBJECTS: tuple[tuple[str, str], ...] = tuple((c, t) for c in COLOURS for t in TYPES)
"""The 18 objects ``(colour, type)``; an object's index is its goal index."""

NUM_OBJECTS: int = len(OBJECTS)
ALL_GOALS: int = (1 << NUM_OBJECTS) - 1
"""The goal mask of every object."""

OBJECT_INDEX: dict[tuple[str, str], int] = {o: i for i, o in enumerate(OBJECTS)}


def attribute_mask(attribute: str) -> int:
    """The goal mask (18-bit int) of the objects that have ``attribute``."""
    if attribute not in ATTRIBUTES:
        raise KeyError(f"unknown attribute {attribute!r}; expected one of {', '.join(ATTRIBUTES)}")
    return sum(1 << i for i, obj in enumerate(OBJECTS) if attribute in obj)


def goals_of_mask(mask: int) -> list[tuple[str, str]]:
    """The objects ``(colour, type)`` in a goal mask, in object-index order."""
    return [obj for i, obj in enumerate(OBJECTS) if mask >> i & 1]


def mask_of_goals(goals: Iterable[Sequence[str]]) -> int:
    """The goal mask of a list of objects ``(colour, type)``."""
    return sum(1 << OBJECT_INDEX[cast(tuple[str, str], tuple(g))] for g in goals)
