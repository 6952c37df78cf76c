"""Output epochs: the first IMU sample in each 1/rate bin of the boot clock (batch and
streaming forms of one rule)."""

from __future__ import annotations

import numpy as np


def output_mask(t_us: np.ndarray, rate_hz: float) -> np.ndarray:
    """Rows to output among IMU steps ``t_us``: the first sample in each 1/rate bin (and
    always the first step)."""
    if rate_hz <= 0:
        raise ValueError("output rate must be > 0")
    period = 1e6 / rate_hz
    b = np.floor(t_us / period).astype(np.int64)
    mask = np.ones(t_us.shape[0], dtype=bool)
    mask[1:] = b[1:] != b[:-1]
    return mask


def output_due(t_us: int, last_bin: int | None, rate_hz: float) -> tuple[bool, int]:
    """Streaming twin of :func:`output_mask`: (output now?, this sample's bin); pass
    ``last_bin=None`` at the first step of a run."""
    b = int(np.floor(t_us / (1e6 / rate_hz)))
    return (last_bin is None or b != last_bin), b
