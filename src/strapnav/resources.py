"""Files shipped inside the package: the demo flight and the parameter presets.

They live in the repository's ``data/`` folder, which the package reaches as
``strapnav/data`` (a link in the source tree; a real folder in a built wheel, where
``pyproject.toml`` lists them as package data). Looked up with
:mod:`importlib.resources`, so they are found from an editable install, a wheel or a
source checkout alike.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

_PKG = "strapnav"


def data_path(*parts: str) -> Path:
    """Filesystem path of a shipped data file (``data_path("demo.tlog")``); it may not exist."""
    ref = resources.files(_PKG).joinpath("data", *parts)
    return Path(os.fspath(ref))  # package data of a regular (non-zip) install is a real file


def demo_log_path() -> Path:
    """The demo flight (``$STRAPNAV_DEMO`` overrides it)."""
    env = os.environ.get("STRAPNAV_DEMO")
    return Path(env) if env else data_path("demo.tlog")


def preset_names() -> list[str]:
    """Names of the shipped parameter presets (``multirotor``, ...)."""
    d = data_path("params")
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def preset_path(name: str) -> Path | None:
    """The shipped preset called ``name`` (with or without ``.toml``), or None."""
    stem = name[:-5] if name.endswith(".toml") else name
    if not stem or "/" in stem or os.sep in stem or stem not in preset_names():
        return None
    return data_path("params", f"{stem}.toml")
