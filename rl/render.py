"""Drawing one pursuit grid: a text grid (``ansi``), an RGB image (``rgb_array``) and animated GIFs.

Only numpy and Pillow; no pygame, no ffmpeg.

Text grid: ``.`` empty, a predator's index digit (``P`` when there are more than 10
predators), ``e`` a live prey, ``*`` a prey sharing its cell with a predator. Row 0 is the top line.

Image: one ``cell`` x ``cell`` pixel square per grid cell with a one-pixel grid line; predators
are blue squares, live prey red squares, a shared cell a blue square with a red centre.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence

import numpy as np

BACKGROUND = (240, 240, 240)
GRID_LINE = (190, 190, 190)
PREDATOR = (40, 90, 220)
PREY = (220, 50, 50)


def _cells(predators, prey, prey_alive):
    pred = [tuple(int(x) for x in p) for p in np.asarray(predators).reshape(-1, 2)]
    prey = np.asarray(prey).reshape(-1, 2)
    alive = np.ones(len(prey), dtype=bool) if prey_alive is None else np.asarray(prey_alive, dtype=bool).ravel()
    live_prey = [tuple(int(x) for x in q) for q, a in zip(prey, alive) if a]
    return pred, live_prey


def ansi(shape, predators, prey, prey_alive=None) -> str:
    """The grid as text, one line per row (see the module docstring)."""
    H, W = shape
    pred, live_prey = _cells(predators, prey, prey_alive)
    grid = [["."] * W for _ in range(H)]
    digits = len(pred) <= 10
    for i, (r, c) in enumerate(pred):
        grid[r][c] = str(i) if digits else "P"
    for r, c in live_prey:
        grid[r][c] = "*" if (r, c) in pred else "e"
    return "\n".join(" ".join(row) for row in grid)


def rgb_array(shape, predators, prey, prey_alive=None, cell: int = 24) -> np.ndarray:
    """The grid as an (H*cell+1, W*cell+1, 3) uint8 image."""
    H, W = shape
    if cell < 4:
        raise ValueError(f"cell must be at least 4 pixels, got {cell}")
    pred, live_prey = _cells(predators, prey, prey_alive)
    img = np.empty((H * cell + 1, W * cell + 1, 3), dtype=np.uint8)
    img[:] = BACKGROUND
    img[::cell, :] = GRID_LINE
    img[:, ::cell] = GRID_LINE
    m = max(1, cell // 8)  # margin of an agent's square inside its cell
    inner = max(1, cell // 4)  # margin of a prey's square inside a shared cell

    def square(r, c, margin, colour):
        y, x = r * cell + 1, c * cell + 1
        img[y + margin : y + cell - 1 - margin, x + margin : x + cell - 1 - margin] = colour

    for r, c in pred:
        square(r, c, m, PREDATOR)
    for r, c in live_prey:
        square(r, c, inner if (r, c) in pred else m, PREY)
    return img


RENDER_MODES = ("ansi", "rgb_array")


def check_render_mode(render_mode):
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {list(RENDER_MODES)}, got {render_mode!r}")


def render_grid(core, b: int, render_mode, cell: int = 24):
    """Grid `b` of a PursuitCore as text (``"ansi"``), an image (``"rgb_array"``) or None."""
    if render_mode is None:
        return None
    args = (core.shape, core.predators[b], core.prey[b], core.prey_alive[b])
    return ansi(*args) if render_mode == "ansi" else rgb_array(*args, cell=cell)


def write_gif(frames: Iterable[np.ndarray] | Sequence[np.ndarray], path, fps: float = 5) -> str:
    """Write RGB frames (H, W, 3) uint8 as an animated GIF (loops forever); returns the path.

    Pillow stores identical consecutive frames once, with their durations added, so the
    animation's timing is kept but the file may hold fewer frames than given.
    """
    from PIL import Image

    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("write_gif needs at least one frame")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    for i, f in enumerate(frames):
        if f.ndim != 3 or f.shape[2] != 3 or f.shape != frames[0].shape:
            raise ValueError(f"frame {i} has shape {f.shape}; expected (H, W, 3) like frame 0 {frames[0].shape}")
    images = [Image.fromarray(f.astype(np.uint8)) for f in frames]
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0, optimize=False
    )
    return path
