"""The basis and zero-shot composition of world value functions.

Value tensors are ``(..., 18, 7)``: goals x actions.  Composition follows the
Boolean task algebra: or = max, and = min, not = (Q_max + Q_min) - Q.
"""

from __future__ import annotations

from typing import Mapping

import torch

from cerlla.domain.attributes import NUM_OBJECTS, attribute_mask
from cerlla.domain.expression import Expr, fold


def goal_vector(mask: int) -> torch.Tensor:
    """``(18,) bool``: goal mask as a vector."""
    return torch.tensor([bool(mask >> i & 1) for i in range(NUM_OBJECTS)])


def select(q_min: torch.Tensor, q_max: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Q_max at the goals in ``goals`` (``(18,)`` or ``(B, 18)`` bool), Q_min elsewhere."""
    return torch.where(goals.to(q_max.device).unsqueeze(-1), q_max, q_min)


def basis(q_min: torch.Tensor, q_max: torch.Tensor, attribute: str) -> torch.Tensor:
    """The basis WVF of ``attribute``: Q_max at goals with the attribute, Q_min elsewhere."""
    return select(q_min, q_max, goal_vector(attribute_mask(attribute)))


def compose(tree: Expr, q_min: torch.Tensor, q_max: torch.Tensor,
            symbol_map: Mapping[str, str] | None = None) -> torch.Tensor:
    """The WVF of an expression tree, from the min and max task WVFs.

    Operands are attribute names, or symbols looked up in ``symbol_map``.
    """
    def leaf(name: str) -> torch.Tensor:
        attribute = symbol_map[name] if symbol_map is not None and name in symbol_map else name
        return basis(q_min, q_max, attribute)

    return fold(tree, leaf, lambda q: q_max + q_min - q, torch.minimum, torch.maximum)


def action_values(q: torch.Tensor) -> torch.Tensor:
    """``(B, 18, 7)`` -> ``(B, 7)``: ``max_g Q(s, g, a)``, what the greedy policy maximises."""
    return q.amax(dim=-2)


def greedy_actions(q: torch.Tensor) -> torch.Tensor:
    """``(B, 18, 7)`` -> ``(B,)`` actions: ``argmax_a max_g Q(s, g, a)``."""
    return action_values(q).argmax(dim=-1)
