"""The cell grid of a pyramid level, shared by the network, its targets and the artifact contract."""

from __future__ import annotations


def level_grid(input_size: tuple[int, int], stride: int) -> tuple[int, int]:
    """(rows, cols) of a level's grid for an input of (width, height) (ceil, as strided convs give)."""
    w, h = input_size
    return (h + stride - 1) // stride, (w + stride - 1) // stride
