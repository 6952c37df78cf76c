"""The arrays of one innovation record before a source fills them in."""

from __future__ import annotations

import numpy as np

from .._jit import jit
from ..state import M_MAX, N_ERROR


@jit
def blank() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(z, z_pred, H, R) of zeros, sized M_MAX / M_MAX x N_ERROR / M_MAX x M_MAX."""
    return np.zeros(M_MAX), np.zeros(M_MAX), np.zeros((M_MAX, N_ERROR)), np.zeros((M_MAX, M_MAX))
