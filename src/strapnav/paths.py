"""Guards on the files a command writes (SPEC: never overwrite an input)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from .errors import InputError


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def refuse_overwrite(inputs: Iterable[tuple[str, str | os.PathLike[str] | None]],
                     outputs: Iterable[tuple[str, str | os.PathLike[str] | None]]) -> None:
    """Raise :class:`InputError` when an output path is also an input (or another output).

    ``inputs``/``outputs`` are ``(what, path)`` pairs, ``what`` being how the user gave
    it (``"LOG"``, ``"-o"``, ``"--plot"``); ``None`` paths are ignored. The same file
    under another name (a symlink, a hard link, ``./x`` vs ``x``) counts as the same."""
    ins = [(w, Path(p)) for w, p in inputs if p]
    outs = [(w, Path(p)) for w, p in outputs if p]
    for i, (wo, po) in enumerate(outs):
        for wi, pi in ins:
            if _same(po, pi):
                raise InputError(f"{wo} {po}: is also the input {wi} {pi}; refusing to overwrite an input")
        for wo2, po2 in outs[:i]:
            if _same(po, po2):
                raise InputError(f"{wo} {po}: is also the output {wo2} {po2}; give different files")
