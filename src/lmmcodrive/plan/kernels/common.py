"""What every compiled kernel shares: the compilation options and angle wrapping."""

from __future__ import annotations

import numba as nb
import numpy as np

#: numba options of every kernel: compiled on first use and cached on disk.
JIT = {"cache": True, "nogil": True, "fastmath": False}


@nb.njit(**JIT)
def wrap(angle):
    """``angle`` wrapped into [-pi, pi) (``geometry.wrap_to_pi``)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi
