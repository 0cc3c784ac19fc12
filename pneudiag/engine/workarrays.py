"""Work arrays taken from one flat buffer: what lets a compiled loop allocate nothing per call.

A streaming caller keeps the buffer between calls (engine.fastpath's arena); each loop takes
its arrays from it in a fixed order, as views. A layout is the tuple of shapes in that order,
and its size (``layout_size``) is what the buffer must hold: the loop and its layout are written
side by side, and a buffer too short for the takes raises instead of reading past its end.
"""

from __future__ import annotations

import math

from numba import njit


def layout_size(shapes: tuple[tuple[int, ...], ...]) -> int:
    """The floats a layout of array shapes takes."""
    return sum(math.prod(s) for s in shapes)


@njit(cache=True, inline="always")
def take(W, o, k):
    """W[o:o+k] and the next offset (a view: no allocation)."""
    if o + k > W.shape[0]:
        raise ValueError("work buffer too short for its layout")
    return W[o: o + k], o + k


@njit(cache=True, inline="always")
def take2(W, o, rows, cols):
    """W[o:o+rows*cols] as a (rows, cols) view and the next offset."""
    if o + rows * cols > W.shape[0]:
        raise ValueError("work buffer too short for its layout")
    return W[o: o + rows * cols].reshape((rows, cols)), o + rows * cols
