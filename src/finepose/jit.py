"""numba compilation for the few measured hot loops (``render.raster``, the coarse search's HOG)."""

from __future__ import annotations

from typing import Callable


def compiled(fn: Callable) -> Callable:
    """``fn`` compiled by numba, its machine code cached on disk where numba finds a writable place
    (beside the source, or the user's cache); compiled afresh in each process where it finds none."""
    from numba import njit

    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return njit(nogil=True)(fn)
