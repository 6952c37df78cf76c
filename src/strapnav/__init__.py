"""strapnav: GPS/IMU strapdown navigation EKF for MAVLink streams and flight logs.

Python API (see the README's "Python" section): :func:`open_log`, :func:`replay`, then
``Solution.to_pandas()``, ``Solution.innovations[source]`` and ``Solution.comparison()``.
The names are loaded on first use, so ``import strapnav`` stays cheap.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_API = ("open_log", "replay", "solution_frame", "innovation_frames", "comparison_frame",
        "comparison_stats_frame")
__all__ = ["__version__", *_API, "Solution", "FilterParams", "InputError"]


def __getattr__(name: str) -> Any:
    if name in _API:
        from . import api

        return getattr(api, name)
    if name == "Solution":
        from .pipeline.solution import Solution

        return Solution
    if name == "FilterParams":
        from .params import FilterParams

        return FilterParams
    if name == "InputError":
        from .errors import InputError

        return InputError
    raise AttributeError(f"module 'strapnav' has no attribute {name!r}")
