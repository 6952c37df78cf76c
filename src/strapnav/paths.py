"""Guards on the files a command writes (SPEC: never overwrite an input; fail before the
work, not after it, when an output cannot be written)."""

from __future__ import annotations

import os
import tempfile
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
    under another name (a symlink, a hard link, ``./x`` vs ``x``) counts as the same.
    Then each output must be writable (:func:`check_writable`): a command calls this
    before its work, so that nothing computed is lost to an output that fails at the end."""
    ins = [(w, Path(p)) for w, p in inputs if p]
    outs = [(w, Path(p)) for w, p in outputs if p]
    for i, (wo, po) in enumerate(outs):
        for wi, pi in ins:
            if _same(po, pi):
                raise InputError(f"{wo} {po}: is also the input {wi} {pi}; refusing to overwrite an input")
        for wo2, po2 in outs[:i]:
            if _same(po, po2):
                raise InputError(f"{wo} {po}: is also the output {wo2} {po2}; give different files")
    check_writable(outs)


def check_writable(outputs: Iterable[tuple[str, str | os.PathLike[str] | None]]) -> None:
    """Raise :class:`InputError` (one line) for an output that could not be written, before
    any work is done. An existing file (or device: ``/dev/stdout``) must be writable; for
    a new one, its folder, or the nearest folder above it that exists, must be a folder
    where a file can be created (probed with a temporary file, removed at once; no folder
    is created here). ``outputs`` as for :func:`refuse_overwrite`."""
    for what, path in outputs:
        if not path:
            continue
        p = Path(path)
        if p.is_dir():
            raise InputError(f"{what} {p}: is a folder; give a file name")
        if p.exists():  # opened in place (a file to replace, /dev/stdout): its own permission
            if not os.access(p, os.W_OK):
                raise InputError(f"{what} {p}: cannot write to it (permission denied)")
            continue
        d = p.parent
        while not d.exists() and d != d.parent:
            d = d.parent
        if not d.is_dir():
            raise InputError(f"{what} {p}: cannot create folder {p.parent} ({d} is not a folder)")
        try:
            with tempfile.TemporaryFile(dir=d):
                pass
        except OSError as exc:
            raise InputError(f"{what} {p}: cannot write in {d} ({exc.strerror or exc})") from None
