"""Input and output cell positions of a control task on an H x W lattice (pure Python, a leaf).

Input cells are spread evenly along the ring one cell in from the border (cell k feeds
observation k % n_obs, so the cells of one observation lie apart); output cells sit on a small
circle around the centre, the first action on the left. Used by the NCA and by spec validation.
"""

from __future__ import annotations

import math

Cell = tuple[int, int]


def io_layout(height: int, width: int, n_obs: int, n_actions: int, input_repeat: int = 1) -> tuple[list[Cell], list[Cell]]:
    """Return (input cells [n_obs * input_repeat], output cells [n_actions]) as (row, col).

    Raises:
        ValueError: the lattice is too small for the cells, saying which cells collide.
    """
    h, w = height, width
    ring = ([(1, c) for c in range(1, w - 1)] + [(r, w - 2) for r in range(2, h - 1)]
            + [(h - 2, c) for c in range(w - 3, 0, -1)] + [(r, 1) for r in range(h - 3, 1, -1)])
    n_in = n_obs * input_repeat
    if n_in > len(ring):
        raise ValueError(f"a {h}x{w} lattice has room for {len(ring)} input cells on its inner ring, {n_in} needed")
    inputs = [ring[(k * len(ring)) // n_in] for k in range(n_in)]
    centre_r, centre_c = (h - 1) / 2, (w - 1) / 2
    radius = max(1.5, min(h, w) / 5)
    outputs = []
    for a in range(n_actions):
        angle = math.pi + 2 * math.pi * a / n_actions
        outputs.append((math.floor(centre_r - radius * math.sin(angle) + 0.5),
                        math.floor(centre_c + radius * math.cos(angle) + 0.5)))
    if len(set(outputs)) < n_actions:
        raise ValueError(f"a {h}x{w} lattice is too small for {n_actions} distinct output cells")
    overlap = sorted(set(outputs) & set(inputs))
    if overlap:
        raise ValueError(f"on a {h}x{w} lattice output cell(s) {overlap} overlap input cells; use a larger lattice")
    return inputs, outputs
