"""The basis and zero-shot composition of world value functions.

Value tensors are ``(..., 18, 7)``: goals x actions.  Composition follows the
Boolean task algebra: or = max, and = min, not = (Q_max + Q_min) - Q.
"""

from __future__ import annotations

from collections.abc import Mapping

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


Basis = Mapping[str, torch.Tensor]
"""``{symbol: (18,) bool}``: the goals at which each basis WVF is the max task's (``r_B(g) = r_MAX``).
A pretrained WVF holds its own (:attr:`cerlla.wvf.checkpoint.WVF.basis`); composing through it
never names what a symbol means."""


def symbol_basis(symbol_map: Mapping[str, str]) -> Basis:
    """The :data:`Basis` of a symbol-to-attribute map: each symbol's basis task rewards its attribute's goals."""
    return {symbol: goal_vector(attribute_mask(attribute)) for symbol, attribute in symbol_map.items()}


def compose(tree: Expr, q_min: torch.Tensor, q_max: torch.Tensor, symbols: Basis | None = None) -> torch.Tensor:
    """The WVF of an expression tree, from the min and max task WVFs.

    Operands are symbols of ``symbols`` (a :data:`Basis`) or attribute names.
    """
    def leaf(name: str) -> torch.Tensor:
        if symbols is not None and name in symbols:
            return select(q_min, q_max, symbols[name])
        return basis(q_min, q_max, name)

    return fold(tree, leaf, lambda q: q_max + q_min - q, torch.minimum, torch.maximum)


def composition_key(tree: Expr, symbols: Basis | None = None) -> str:
    """What :func:`compose` makes of ``tree``, as text: two trees with the same key compose to
    the same tensor, bit for bit (each leaf is named by the goals of its basis WVF, and the
    operands of & and | are sorted: min and max commute exactly).  ``"Symbol_5 & ~Symbol_7"``
    and its oracle ``"~red & box"`` share a key when the symbols mean box and red."""
    def leaf(name: str) -> str:
        goals = symbols[name] if symbols is not None and name in symbols else goal_vector(attribute_mask(name))
        return f"{sum(1 << g for g, on in enumerate(goals.tolist()) if on):05x}"

    return fold(tree, leaf, lambda key: f"~{key}", lambda a, b: "&({},{})".format(*sorted((a, b))),
                lambda a, b: "|({},{})".format(*sorted((a, b))))


def goal_signature(composed: torch.Tensor, q_min: torch.Tensor, q_max: torch.Tensor) -> int:
    """The goals a composed WVF rewards, read off its values alone: the 18-bit mask of the goals
    ``g`` where ``composed[..., g, :]`` lies nearer ``Q_max`` than ``Q_min`` (summed absolute
    difference over the frames and actions given; all ``(B, 18, 7)``).  Two expressions with the
    same signature act alike everywhere."""
    to_max = (composed - q_max).abs().sum(dim=(0, 2))
    to_min = (composed - q_min).abs().sum(dim=(0, 2))
    return sum(1 << g for g in range(NUM_OBJECTS) if to_max[g] < to_min[g])


def action_values(q: torch.Tensor) -> torch.Tensor:
    """``(B, 18, 7)`` -> ``(B, 7)``: ``max_g Q(s, g, a)``, what the greedy policy maximises."""
    return q.amax(dim=-2)


def greedy_actions(q: torch.Tensor) -> torch.Tensor:
    """``(B, 18, 7)`` -> ``(B,)`` actions: ``argmax_a max_g Q(s, g, a)``."""
    return action_values(q).argmax(dim=-1)
