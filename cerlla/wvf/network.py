"""The world value function network: one image in, Q for both tasks, all goals, all actions out."""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from cerlla.domain.attributes import NUM_OBJECTS
from cerlla.env.layout import GRID_SIZE
from cerlla.env.render import TILE_SIZE, tile_table

NUM_ACTIONS = 7
MIN_TASK, MAX_TASK = 0, 1
"""Index of the min and max task on the network's task axis."""
INNER = slice(1, GRID_SIZE - 1)
"""Rows and columns of the room inside its walls: the only cells objects and the agent occupy."""
NUM_CELLS = (GRID_SIZE - 2) ** 2


NUM_KINDS = NUM_OBJECTS + 5
"""Classes of the identity head: the 18 object kinds, :data:`EMPTY_KIND`, then the agent
facing each of the 4 Minigrid directions (from :data:`AGENT_KIND`)."""
EMPTY_KIND, AGENT_KIND = NUM_OBJECTS, NUM_OBJECTS + 1
SIDE = GRID_SIZE - 2
"""Cells per side inside the walls."""
OFFSETS = (2 * SIDE - 1) ** 2
"""Offsets between two cells inside the walls: 9 x 9 (-4..4 on each axis)."""


def _offset_tables() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``SHIFT (25, 25, 81)``: one-hot of the offset of cell c from cell p, in the agent's
    frame once ``ROTATE (4, 81, 81)`` for its direction is applied (forward, then right);
    ``POSE_OFFSET (4 * 25, 25 * 81)``: both at once, row ``d * 25 + p`` (the agent at cell p
    facing d) holding the offset of every cell c from it, ``SHIFT[p] @ ROTATE[d]``."""
    dir_to_vec = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    span = 2 * SIDE - 1
    shift = torch.zeros(SIDE * SIDE, SIDE * SIDE, OFFSETS)
    for p in range(SIDE * SIDE):
        for c in range(SIDE * SIDE):
            dx, dy = c % SIDE - p % SIDE, c // SIDE - p // SIDE
            shift[p, c, (dy + SIDE - 1) * span + dx + SIDE - 1] = 1
    rotate = torch.zeros(4, OFFSETS, OFFSETS)
    for d in range(4):
        (fx, fy), (rx, ry) = dir_to_vec[d], dir_to_vec[(d + 1) % 4]
        for o in range(OFFSETS):
            dx, dy = o % span - (SIDE - 1), o // span - (SIDE - 1)
            ahead, right = dx * fx + dy * fy, dx * rx + dy * ry
            rotate[d, o, (ahead + SIDE - 1) * span + right + SIDE - 1] = 1
    pose_offset = torch.einsum("pco,doi->dpci", shift, rotate).reshape(4 * NUM_CELLS, NUM_CELLS * OFFSETS)
    return shift, rotate, pose_offset


SHIFT, ROTATE, POSE_OFFSET = _offset_tables()


def agent_frame(agent: torch.Tensor, occupied: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The room in the agent's frame, from the identity head's soft reading of it.

    ``agent (B, 4, 25)``: p(the agent faces d at cell p); ``occupied (B, 25)``: p(cell c holds an
    object).  Returns every cell's offset from the agent as a soft one-hot ``(B, 25, 81)`` (the
    agent's cell and direction each normalised, their product weighing :data:`POSE_OFFSET`'s rows:
    one matrix product) and the egocentric occupancy map ``(B, 81)``.
    """
    where = agent.sum(dim=1)
    where = where / where.sum(dim=1, keepdim=True).clamp(min=1e-6)                    # (B, 25)
    facing = agent.sum(dim=2)
    facing = facing / facing.sum(dim=1, keepdim=True).clamp(min=1e-6)                 # (B, 4)
    pose = (facing[:, :, None] * where[:, None, :]).flatten(1)                       # (B, 4 * 25)
    offset = (pose @ POSE_OFFSET).view(-1, NUM_CELLS, OFFSETS)                        # (B, 25, 81)
    return offset, (occupied[:, :, None] * offset).sum(dim=1)


def code_tiles() -> torch.Tensor:
    """``(NUM_CODES, 3, 8, 8) float`` in [0, 1]: the tile each cell code renders, as a network's
    pixel layer reads it (the ``tiles`` buffer of :func:`tile_layer_at_cells`)."""
    return torch.tensor(tile_table(TILE_SIZE)).permute(0, 3, 1, 2).float().div_(255.0)


def tile_layer_at_cells(layer, tiles: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
    """``layer`` (a module whose kernel is one tile, and anything per cell after it) at every cell
    of ``(B, H, W)`` cell codes, without rendering them: run once on the ``(NUM_CODES, 3, 8, 8)``
    ``tiles`` a code can show and read off each cell's code by a one-hot product (the same values
    as indexing, and a backward that is a product too, not a slow scatter).

    Returns ``(B, C, H, W)``: what ``layer`` gives on the frames the codes render."""
    per_code = layer(tiles).flatten(1)                                          # (NUM_CODES, C)
    cells = F.one_hot(codes.long(), len(per_code)).to(per_code.dtype)           # (B, H, W, NUM_CODES)
    return (cells @ per_code).permute(0, 3, 1, 2)


class WVFNetwork(nn.Module):
    """``Q(s, task, g, a)`` for the min and max tasks over 18 goals and 7 actions.

    A goal is an object kind, and what the value of reaching it depends on is
    *where* such objects are, seen from the agent.  So the network factorises
    the goal through location, in the agent's frame:

    - ``pixels``: a convolution with kernel = stride = the 8-pixel tile, one
      feature vector per grid cell (BabyAI's ``pixels`` layer);
    - ``identity``: a 1x1 convolution and a softmax per cell inside the walls
      over the 18 object kinds, "empty" and "agent facing d" (``(B, 23, 5, 5)``,
      trained with labels the agent reads off its own observations, see
      :func:`cerlla.wvf.pretrain.identity_labels`).  Its agent classes locate
      the agent and its direction (soft), which turn the room into the
      agent's frame: every cell's offset from the agent (ahead, right) as a
      soft one-hot over 9 x 9 offsets, and the egocentric occupancy map (which
      offsets hold an object), ``(B, 81)``;
    - ``cell_values``: an MLP, the same for every cell ``c``, from c's offset
      and the occupancy map: ``V_c(task, a)``, the action values *if the goal
      were the object at c*, computed only at the cells whose most likely kind
      is an object (the only ones Q reads: about 5 of the 25), ``(n, 2 * 7)``;
      ``absent_values``, from the
      occupancy map: ``V_absent(task, a)``, the values when no goal object is
      in the room;
    - ``Q(s, task, g, a) = cover_g * max_{c holds a g} V_c(task, a) + (1 - cover_g) * V_absent(task, a)``,
      where ``cover_g = min(1, sum_c p(g at c))`` says whether a g is in the
      room and the cells holding a g are those whose most likely kind is g;
      the max over them picks the nearest of several objects of kind g.

    In the agent's frame the common case (the way to an object is clear) is a
    table over 81 offsets, the same wherever the agent stands and whichever way
    it faces, and one cell-value map serves all 18 goals: a hit on any object
    teaches the value of reaching any object at that offset.

    Input ``(B, 56, 56, 3) uint8`` frames, or the same frames as ``(B, 7, 7)`` cell codes
    (:class:`~cerlla.env.render.FrameCodec`, the replay's lossless form: the same function,
    faster, see :meth:`identity_logits`); output ``(B, 2, 18, 7) float32`` (task axis:
    :data:`MIN_TASK`, :data:`MAX_TASK`).
    """

    tiles: torch.Tensor
    """``(24, 3, 8, 8)`` float: the tile of every cell code (:func:`code_tiles`; a buffer, not saved)."""

    def __init__(self, channels: int = 32, hidden: int = 256):
        super().__init__()
        self.config = {"channels": channels, "hidden": hidden}
        self.pixels = nn.Conv2d(3, channels, kernel_size=TILE_SIZE, stride=TILE_SIZE)
        self.identity = nn.Conv2d(channels, NUM_KINDS, kernel_size=1)
        self.cell_values = nn.Sequential(nn.Linear(2 * OFFSETS, hidden), nn.ReLU(),
                                         nn.Linear(hidden, hidden), nn.ReLU(),
                                         nn.Linear(hidden, 2 * NUM_ACTIONS))
        self.absent_values = nn.Sequential(nn.Linear(OFFSETS, hidden), nn.ReLU(),
                                           nn.Linear(hidden, 2 * NUM_ACTIONS))
        self.register_buffer("tiles", code_tiles(), persistent=False)

    def init_values(self, value: float) -> None:
        """Start every output at ``value`` (e.g. the return of never finishing)."""
        with torch.no_grad():
            cast(nn.Linear, self.cell_values[-1]).bias.fill_(value)
            cast(nn.Linear, self.absent_values[-1]).bias.fill_(value)

    @torch.no_grad()
    def q_values(self, frames: np.ndarray, chunk: int = 4096) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, 56, 56, 3) uint8`` array -> ``(Q_min, Q_max)``, each ``(B, 18, 7)``.

        Runs ``chunk`` frames at a time, so memory stays bounded for any ``B``.
        """
        batch = torch.from_numpy(np.ascontiguousarray(frames))
        q = torch.cat([self(part) for part in batch.split(chunk)]) if len(batch) else self(batch)
        return q[:, MIN_TASK], q[:, MAX_TASK]

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.forward_with_identity(observations)[0]

    def identity_logits(self, observations: torch.Tensor) -> torch.Tensor:
        """The identity logits ``(B, 23, 5, 5)`` of the cells inside the walls, from
        ``(B, 56, 56, 3) uint8`` frames or their ``(B, 7, 7)`` cell codes.

        The pixel layer's kernel is one tile, so a cell's logits depend on its tile alone: for
        codes they are computed once for the 24 tiles a code can show (:func:`tile_layer_at_cells`;
        equal to the frames' logits up to float rounding, and so are the gradients)."""
        if observations.dim() == 3:
            return tile_layer_at_cells(self.tile_logits, self.tiles, observations[:, INNER, INNER])
        inner = slice(INNER.start * TILE_SIZE, INNER.stop * TILE_SIZE)       # the pixels of the cells inside the walls
        return self.tile_logits(observations[:, inner, inner].permute(0, 3, 1, 2).float().div_(255.0))

    def tile_logits(self, images: torch.Tensor) -> torch.Tensor:
        """The pixel layer and the identity head: ``(B, 3, 8h, 8w)`` float images in [0, 1] ->
        ``(B, 23, h, w)`` logits, one cell per 8x8 tile."""
        return self.identity(torch.relu(self.pixels(images)))

    def forward_with_identity(self, observations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q ``(B, 2, 18, 7)`` and the identity logits ``(B, 23, 5, 5)`` of frames or cell codes."""
        identity = self.identity_logits(observations)
        kinds = identity.softmax(dim=1).flatten(2)                                        # (B, 23, 25)
        cover = kinds[:, :NUM_OBJECTS].sum(dim=2).clamp(max=1.0)[:, None, :, None]      # (B, 1, 18, 1)
        occupied = kinds[:, :NUM_OBJECTS].sum(dim=1)                                      # (B, 25)
        offset, scene = agent_frame(kinds[:, AGENT_KIND:], occupied)                      # (B, 25, 81), (B, 81)
        kind = identity.argmax(dim=1).flatten(1)                                          # (B, 25)
        frame, cell = torch.nonzero(kind < NUM_OBJECTS, as_tuple=True)                    # the n object cells
        inputs = torch.cat([offset[frame, cell], scene[frame]], dim=1)                    # (n, 162)
        v_cells = self.cell_values(inputs)                                      # (n, 14)
        v_absent = self.absent_values(scene).view(-1, 2, NUM_ACTIONS)           # (B, 2, 7)
        slot = (frame * NUM_OBJECTS + kind[frame, cell])[:, None].expand(-1, 2 * NUM_ACTIONS)
        best = torch.full((len(observations) * NUM_OBJECTS, 2 * NUM_ACTIONS), -torch.inf).scatter_reduce(
            0, slot, v_cells, reduce="amax")                                              # (B * 18, 14)
        best = best.view(-1, NUM_OBJECTS, 2, NUM_ACTIONS).transpose(1, 2)                 # (B, 2, 18, 7)
        selected = torch.where(best.isinf(), v_absent[:, :, None], best)
        return cover * selected + (1 - cover) * v_absent[:, :, None], identity
