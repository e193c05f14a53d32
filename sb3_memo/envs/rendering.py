"""Small numpy drawing helpers for the ``rgb_array`` frames of the benchmark envs (no OpenGL needed)."""

import numpy as np

FLOOR = (225, 225, 225)
GRID = (200, 200, 200)
WALL = (90, 70, 55)
AGENT = (40, 110, 220)
START = (190, 205, 235)
KEY = (235, 190, 30)
DOOR = (150, 85, 35)
GOOD = (60, 170, 75)
BAD = (205, 70, 60)
CLUE = (170, 120, 210)
# Object colours for the maze, chosen to stay distinct from the wall, floor and agent colours.
PALETTE = (
    (230, 60, 60),
    (245, 160, 20),
    (150, 70, 200),
    (30, 170, 160),
    (230, 100, 190),
    (120, 170, 40),
    (110, 80, 40),
    (20, 120, 240),
)


def upscale(cells: np.ndarray, cell_px: int) -> np.ndarray:
    """
    Turn a ``(rows, cols, 3)`` colour-per-cell grid into an image with ``cell_px`` pixels per cell.

    :param cells: uint8 colours, one per grid cell
    :param cell_px: side length in pixels of one cell
    :return: uint8 array of shape ``(rows * cell_px, cols * cell_px, 3)``
    """
    return np.repeat(np.repeat(cells, cell_px, axis=0), cell_px, axis=1)


def grid_lines(frame: np.ndarray, cell_px: int, colour: tuple[int, int, int] = GRID) -> None:
    """
    Draw one-pixel cell borders into an upscaled frame in place, so cells can be counted.

    :param frame: image from :func:`upscale`
    :param cell_px: pixels per cell used by :func:`upscale`
    :param colour: RGB colour of the lines
    """
    frame[::cell_px, :] = colour
    frame[:, ::cell_px] = colour


def inset(frame: np.ndarray, row: int, col: int, cell_px: int, colour: tuple[int, int, int], margin: float) -> None:
    """
    Paint a square inside one cell of an upscaled frame, leaving ``margin`` (a fraction of the cell) on each side.

    :param frame: image from :func:`upscale`, modified in place
    :param row: cell row
    :param col: cell column
    :param cell_px: pixels per cell used by :func:`upscale`
    :param colour: RGB colour
    :param margin: fraction of the cell left unpainted on each side, in ``[0, 0.5)``
    """
    pad = round(cell_px * margin)
    top, left = row * cell_px + pad, col * cell_px + pad
    size = max(cell_px - 2 * pad, 1)
    frame[top : top + size, left : left + size] = colour


def disk(
    frame: np.ndarray, centre: tuple[float, float], radius: float, colour: tuple[int, int, int], ring: float = 0.0
) -> None:
    """
    Paint a filled disk, or a ring of width ``ring`` pixels when ``ring > 0``, into ``frame`` in place.

    :param frame: uint8 image of shape ``(H, W, 3)``
    :param centre: ``(row, col)`` of the centre in pixels (fractional allowed)
    :param radius: radius in pixels
    :param colour: RGB colour
    :param ring: ring width in pixels; ``0`` fills the disk
    """
    height, width = frame.shape[:2]
    rows = np.arange(height)[:, None] + 0.5 - centre[0]
    cols = np.arange(width)[None, :] + 0.5 - centre[1]
    dist = np.sqrt(rows**2 + cols**2)
    mask = dist <= radius if ring <= 0 else np.abs(dist - radius) <= ring / 2
    frame[mask] = colour
