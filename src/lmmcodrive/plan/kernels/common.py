"""What every compiled kernel shares: the compilation options (``lmmcodrive.jit``) and angle wrapping."""

from __future__ import annotations

import numba as nb
import numpy as np

from lmmcodrive.jit import JIT

__all__ = ["JIT", "wrap"]


@nb.njit(**JIT)
def wrap(angle):
    """``angle`` wrapped into [-pi, pi) (``geometry.wrap_to_pi``)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi
