"""Moved: the run of the filter lives in :mod:`strapnav.pipeline`. These names stay
importable from here for existing scripts."""

from __future__ import annotations

from typing import Any

_MOVED = {"replay": "replay", "Navigator": "stream", "Solution": "solution", "OutputRow": "solution",
          "align_log": "replay", "build_events": "replay", "log_specific": "profile"}


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(f"strapnav.pipeline.{_MOVED[name]}"), name)
    raise AttributeError(name)
