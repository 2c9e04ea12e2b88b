"""The BabyAI agent's network (``pixels_endpool_res``), as an instruction-conditioned Q-function.

After ``babyai/model.py`` (Chevalier-Boisvert et al., 2019): the ``pixels``
convolution (kernel 8, stride 8: one cell per 8-pixel tile of the 56x56
frame), two 3x3 convolutions with batch norm, two FiLM blocks conditioned on
the instruction embedding with residual connections (``res``), a global max
pool (``endpool``), then the head: BabyAI's actor shape (128 -> 64, tanh ->
actions), here giving one action value per action (DQN, as the paper trains
its baselines).  No memory: the room is fully observed.

BabyAI's agent sees the world from where it stands, facing up; the paper's
frames show the room from above.  :func:`egocentric` turns a frame's cell
codes into the first (the same tiles, moved), and the network takes either.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from cerlla.env.layout import GRID_SIZE
from cerlla.env.render import AGENT_CODE, WALL
from cerlla.env.vector import DIR_TO_VEC
from cerlla.wvf.network import NUM_ACTIONS, code_tiles, tile_layer_at_cells

IMAGE_DIM = 128
"""BabyAI's ``image_dim``: the channels of every convolution (``res`` needs them equal)."""


EGOCENTRIC_SIZE = 2 * (GRID_SIZE - 2) - 1
"""Cells per side of the egocentric view (9): every cell inside the walls, from any cell inside them."""
FACING_UP = 3
"""Minigrid's direction "up" (0 right, 1 down, 2 left, 3 up)."""


def egocentric(codes: torch.Tensor) -> torch.Tensor:
    """``(B, 7, 7)`` cell codes (row = y, column = x) -> ``(B, 9, 9)``: the room as the agent
    sees it, standing in the centre cell and facing up (row 0 is four cells ahead, column 0
    four to its left; its own tile shows it facing up); cells beyond the grid read
    :data:`WALL`.  The same tiles, moved: what BabyAI's network was built to look at."""
    b, side = codes.shape[0], codes.shape[-1]
    flat = codes.long().flatten(1)                                              # (B, 49)
    agent = flat >= AGENT_CODE
    if not agent.any(1).all():
        raise ValueError(f"frame {int((~agent.any(1)).nonzero()[0])} of the batch shows no agent")
    at = agent.long().argmax(1)                                                 # the agent's cell
    direction = flat.gather(1, at[:, None]).squeeze(1) - AGENT_CODE
    vec = torch.as_tensor(DIR_TO_VEC)
    ahead, right = vec[direction], vec[(direction + 1) % 4]                     # (B, 2): (dx, dy)
    offset = torch.arange(EGOCENTRIC_SIZE) - EGOCENTRIC_SIZE // 2
    steps_ahead, steps_right = -offset[:, None], offset[None, :]               # (9, 1), (1, 9)
    x = (at % side)[:, None, None] + steps_ahead * ahead[:, 0, None, None] + steps_right * right[:, 0, None, None]
    y = (at // side)[:, None, None] + steps_ahead * ahead[:, 1, None, None] + steps_right * right[:, 1, None, None]
    inside = (x >= 0) & (x < side) & (y >= 0) & (y < side)
    cell = (y.clamp(0, side - 1) * side + x.clamp(0, side - 1)).flatten(1)
    view = torch.where(inside, flat.gather(1, cell).view(b, EGOCENTRIC_SIZE, EGOCENTRIC_SIZE), WALL)
    view[:, EGOCENTRIC_SIZE // 2, EGOCENTRIC_SIZE // 2] = AGENT_CODE + FACING_UP
    return view


VIEW_CODES = {"room": lambda codes: codes, "egocentric": egocentric}
"""What the network is shown of ``(B, 7, 7)`` cell codes: the room from above (the paper's
frame) or :func:`egocentric`."""


class FiLM(nn.Module):
    """BabyAI's FiLM block: conv-BN-ReLU, conv, then ``x * W(y) + b(y)``, BN, ReLU."""

    def __init__(self, instruction_dim: int, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)
        self.bn2 = nn.BatchNorm2d(channels)
        self.weight = nn.Linear(instruction_dim, channels)
        self.bias = nn.Linear(instruction_dim, channels)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``x (B, C, H, W)``, ``y (B, instruction_dim)`` -> ``(B, C, H, W)``."""
        x = self.conv2(F.relu(self.bn1(self.conv1(x))))
        return F.relu(self.bn2(x * self.weight(y)[:, :, None, None] + self.bias(y)[:, :, None, None]))


def initialize_linear(module: nn.Module) -> None:
    """BabyAI's initialisation of linear layers: unit-norm rows of a normal draw, zero bias."""
    if isinstance(module, nn.Linear):
        module.weight.data.normal_(0, 1)
        module.weight.data *= 1 / module.weight.data.pow(2).sum(1, keepdim=True).sqrt()
        if module.bias is not None:
            module.bias.data.zero_()


class BabyAIQNetwork(nn.Module):
    """``Q(s, instruction, a)`` for all 7 actions.

    Args:
        encoder: maps ``(B,)`` task indices to ``(B, encoder.dim)`` instruction embeddings.
        channels: of every convolution (BabyAI: 128).
        film_blocks: FiLM blocks (BabyAI's ``num_module``, 2).
    """

    tiles: torch.Tensor
    """``(NUM_CODES, 3, 8, 8)`` float: the tile of every cell code (:func:`~cerlla.wvf.network.code_tiles`; a buffer, not saved)."""

    def __init__(self, encoder: nn.Module, channels: int = IMAGE_DIM, film_blocks: int = 2):
        super().__init__()
        self.encoder = encoder
        c = channels
        self.image_conv = nn.Sequential(
            nn.Conv2d(3, c, kernel_size=8, stride=8),
            nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU())
        self.film = nn.ModuleList(FiLM(cast(int, encoder.dim), c) for _ in range(film_blocks))
        self.head = nn.Sequential(nn.Linear(c, 64), nn.Tanh(), nn.Linear(64, NUM_ACTIONS))
        self.film.apply(initialize_linear)
        self.head.apply(initialize_linear)

        self.register_buffer("tiles", code_tiles(), persistent=False)

    def forward(self, frames: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """``(B, 56, 56, 3) uint8`` frames and ``(B,) int64`` task indices -> ``(B, 7)`` action values."""
        pixels = self.image_conv[0](frames.permute(0, 3, 1, 2).float() / 255.0)  # (B, C, 7, 7)
        return self.values(pixels, self.encoder(task))

    def from_codes(self, codes: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        """The action values of the frames that ``(B, H, W)`` cell codes render (``(B, 7, 7)``
        from above, or ``(B, 9, 9)``: :func:`egocentric`), given ``(B, dim)``
        instruction embeddings (``self.encoder(task)``) -> ``(B, 7)``.

        The ``pixels`` convolution (kernel = stride = one tile) sees one tile at a time, so it is
        applied to the :data:`NUM_CODES` tiles once (:func:`~cerlla.wvf.network.tile_layer_at_cells`):
        the same values as :meth:`forward` on the rendered frames, without rendering them (the
        learner's replay holds codes)."""
        return self.values(tile_layer_at_cells(self.image_conv[0], self.tiles, codes), instruction)

    def values(self, pixels: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        """The network after the ``pixels`` convolution: ``(B, C, 7, 7)``, ``(B, dim)`` -> ``(B, 7)``."""
        x = self.image_conv[1:](pixels)
        for block in self.film:
            x = x + block(x, instruction)                                       # res
        x = F.relu(F.adaptive_max_pool2d(x, 1).flatten(1))                      # endpool: (B, C)
        return self.head(x)
