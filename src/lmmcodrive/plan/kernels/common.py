"""What every compiled kernel shares: the compilation options (``lmmcodrive.jit``) and angle wrapping."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.jit import JIT

__all__ = ["JIT", "wrap"]


@nb.njit(**JIT)
def wrap(angle):
    """``angle`` wrapped into [-pi, pi) (``geometry.wrap_to_pi``). An angle already there skips the floating-point
    remainder (a library call, a twentieth of an ADMM outer iteration): ``x % m`` is ``x`` itself for ``0 <= x <
    m``, so the numbers are the same to the bit."""
    x = angle + np.pi
    if 0.0 <= x < 2.0 * np.pi:
        return x - np.pi
    return x % (2.0 * np.pi) - np.pi
