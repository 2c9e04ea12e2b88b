"""Tiles of the top-down RGB view, taken from Minigrid's own renderer.

A *cell code* says what a tile shows: :data:`EMPTY`, :data:`WALL`, an object
(``OBJECT_CODE + object index``) or the agent on an empty cell
(``AGENT_CODE + direction``; the agent never stands on an object).  Building
the table with ``minigrid.core.grid.Grid.render_tile`` makes the batched
renderer bit-for-bit equal to Minigrid's.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from cerlla.domain.attributes import NUM_OBJECTS, OBJECTS

TILE_SIZE = 8
"""Pixels per cell side: 7 cells give the 56x56 image."""
EMPTY, WALL, OBJECT_CODE = 0, 1, 2
AGENT_CODE = OBJECT_CODE + NUM_OBJECTS
NUM_CODES = AGENT_CODE + 4


def make_object(index: int):
    """The Minigrid ``WorldObj`` of object ``index``."""
    from minigrid.core.world_object import Ball, Box, Key

    colour, kind = OBJECTS[index]
    return {"key": Key, "ball": Ball, "box": Box}[kind](colour)


@cache
def tile_table(tile_size: int = TILE_SIZE) -> np.ndarray:
    """``(NUM_CODES, tile_size, tile_size, 3) uint8``: the tile of each cell code."""
    from minigrid.core.grid import Grid
    from minigrid.core.world_object import Wall

    def tile(obj=None, agent_dir=None):
        return Grid.render_tile(obj, agent_dir=agent_dir, highlight=False, tile_size=tile_size)

    tiles = [tile(), tile(Wall())] + [tile(make_object(i)) for i in range(NUM_OBJECTS)]
    tiles += [tile(agent_dir=d) for d in range(4)]
    # Minigrid's tiles are float after anti-aliasing; writing them into its uint8
    # frame truncates, and so does this cast.
    table = np.stack(tiles).astype(np.uint8)
    table.setflags(write=False)
    return table


def render_codes(codes: np.ndarray, tile_size: int = TILE_SIZE) -> np.ndarray:
    """Images of grids of cell codes.

    Args:
        codes: ``(B, H, W) int``, indexed ``[b, y, x]``.

    Returns:
        ``(B, H * tile_size, W * tile_size, 3) uint8``.
    """
    b, h, w = codes.shape
    tiles = tile_table(tile_size)[codes]  # (B, H, W, t, t, 3)
    return tiles.transpose(0, 1, 3, 2, 4, 5).reshape(b, h * tile_size, w * tile_size, 3)


def caption_frame(image: np.ndarray, caption: str, scale: int = 4):
    """A PIL image of ``image`` ``(H, W, 3) uint8`` scaled up, with ``caption`` below it."""
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    lines = _wrap(caption, 2 * w * scale // 12)
    canvas = Image.new("RGB", (w * scale, h * scale + 14 * len(lines) + 6), (255, 255, 255))
    canvas.paste(Image.fromarray(image).resize((w * scale, h * scale), Image.Resampling.NEAREST))
    draw = ImageDraw.Draw(canvas)
    for k, line in enumerate(lines):
        draw.text((4, h * scale + 3 + 14 * k), line, fill=(0, 0, 0))
    return canvas


def _wrap(text: str, width: int) -> list[str]:
    lines: list[str] = []
    for paragraph in text.split("\n"):
        line = ""
        for word in paragraph.split():
            if line and len(line) + 1 + len(word) > width:
                lines.append(line)
                line = word
            else:
                line = f"{line} {word}".strip()
        lines.append(line)
    return lines


def save_gif(frames: list, path: str, ms_per_frame: int = 300) -> None:
    """Write PIL frames as a looping GIF."""
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=ms_per_frame, loop=0)


class FrameCodec:
    """Lossless compression of frames to cell codes and back.

    Every 8x8 tile of a frame is one of the :data:`NUM_CODES` tiles, so a
    ``(B, 56, 56, 3)`` frame is exactly a ``(B, 7, 7)`` grid of codes (49 bytes
    instead of 9,408): replay buffers store codes and hand the learner frames.
    Tiles are told apart by a fixed random projection, checked at build time to
    separate every tile of the table.
    """

    def __init__(self, tile_size: int = TILE_SIZE):
        self.tile_size = tile_size
        self.table = tile_table(tile_size)
        weights = np.random.default_rng(12345).random(tile_size * tile_size * 3)
        self._weights = weights
        keys = self.table.reshape(NUM_CODES, -1) @ weights
        self._order = np.argsort(keys)
        self._keys = keys[self._order]
        if np.min(np.diff(self._keys)) < 1.0:
            raise RuntimeError("tile projection does not separate the tiles")
        self._boundaries = (self._keys[1:] + self._keys[:-1]) / 2

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """``(B, H*t, W*t, 3) uint8`` -> ``(B, H, W) uint8`` cell codes.

        Raises ValueError on a tile that is not in the table.
        """
        b, hp, wp, _ = frames.shape
        t = self.tile_size
        tiles = frames.reshape(b, hp // t, t, wp // t, t, 3).transpose(0, 1, 3, 2, 4, 5)
        keys = tiles.reshape(b, hp // t, wp // t, -1) @ self._weights
        pos = np.searchsorted(self._boundaries, keys)
        if not np.allclose(self._keys[pos], keys, rtol=0, atol=1e-3):
            raise ValueError("frame holds a tile that no cell code renders")
        return self._order[pos].astype(np.uint8)

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """``(B, H, W)`` cell codes -> ``(B, H*t, W*t, 3) uint8`` frames."""
        return render_codes(codes.astype(np.int64), self.tile_size)
