"""The world value function network: one image in, Q for both tasks, all goals, all actions out."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cerlla.domain.attributes import NUM_OBJECTS
from cerlla.env.render import TILE_SIZE

NUM_ACTIONS = 7
MIN_TASK, MAX_TASK = 0, 1
"""Index of the min and max task on the network's task axis."""


class ResidualBlock(nn.Module):
    """``x + relu(conv(x))``: a 3x3 convolution over grid cells, dilated to see far."""

    def __init__(self, channels: int, dilation: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, kernel_size=3, padding=dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.relu(self.conv(x))


class WVFNetwork(nn.Module):
    """``Q(s, task, g, a)`` for the min and max tasks over 18 goals and 7 actions.

    BabyAI's ``pixels_endpool_res`` shape without the language: a ``pixels``
    convolution (kernel = stride = the 8-pixel tile, one feature vector per grid
    cell), residual 3x3 convolutions with dilations 1, 2, 4, 1 (a receptive
    field of 17 cells, the whole room from any cell), a max pool over cells
    (``endpool``), then an MLP head.  The convolutions are the same at every
    cell, so what is learned about "a key two cells ahead" holds anywhere in
    the room; the pool reads it from wherever the agent is.

    Input ``(B, 56, 56, 3) uint8`` frames; output ``(B, 2, 18, 7) float32``
    (task axis: :data:`MIN_TASK`, :data:`MAX_TASK`).
    """

    DILATIONS = (1, 2, 4, 1)

    def __init__(self, channels: int = 64, hidden: int = 256):
        super().__init__()
        self.config = {"channels": channels, "hidden": hidden}
        self.pixels = nn.Conv2d(3, channels, kernel_size=TILE_SIZE, stride=TILE_SIZE)
        self.blocks = nn.Sequential(*(ResidualBlock(channels, d) for d in self.DILATIONS))
        self.head = nn.Sequential(
            nn.Linear(channels, hidden), nn.ReLU(),
            nn.Linear(hidden, 2 * NUM_OBJECTS * NUM_ACTIONS),
        )

    def init_values(self, value: float) -> None:
        """Start every output at ``value`` (e.g. the return of never finishing)."""
        with torch.no_grad():
            self.head[-1].bias.fill_(value)

    @torch.no_grad()
    def q_values(self, frames: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 56, 56, 3) uint8`` array -> ``(Q_min, Q_max)``, each ``(B, 18, 7)``."""
        q = self(torch.from_numpy(np.ascontiguousarray(frames)))
        return q[:, MIN_TASK], q[:, MAX_TASK]

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.pixels(frames.permute(0, 3, 1, 2).float().div_(255.0)))
        x = self.blocks(x).amax(dim=(2, 3))
        return self.head(x).view(-1, 2, NUM_OBJECTS, NUM_ACTIONS)
