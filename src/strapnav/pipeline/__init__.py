"""The navigation pipeline: log or link -> time-ordered samples -> filter -> solution.

One set of policies for every way the filter runs: the sample order
(:mod:`.order`), output epochs (:mod:`.epochs`), log-specific parameters
(:mod:`.profile`), alignment, re-initialisation after divergence, and the smoother's
recording. :func:`replay` runs a whole log through the compiled kernel;
:class:`Navigator` runs the same steps sample by sample (the filterpy engine), and the
live session (:mod:`.live`) drives a Navigator from a MAVLink link.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .replay import align_log, build_events, replay
from .solution import OutputRow, Solution

if TYPE_CHECKING:
    from .stream import Navigator, NavigatorSnapshot


def __getattr__(name: str) -> Any:
    # the Navigator (filterpy, which imports scipy.stats: about 2 s) only when asked for,
    # so that a replay does not pay for it
    if name in ("Navigator", "NavigatorSnapshot"):
        from . import stream

        return getattr(stream, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["replay", "align_log", "build_events", "Navigator", "NavigatorSnapshot", "Solution", "OutputRow"]
