"""Optional numba compilation.

``jit`` compiles a function with ``numba.njit(cache=True)`` when numba is importable
and ``STRAPNAV_NO_NUMBA`` is not set; otherwise it returns the function unchanged, so
the same source is the readable reference path and the compiled one. The pure-Python
original is always reachable as ``f.py_func``.

Where numba cannot write its cache next to the sources or in the user's cache folder
(a read-only install run by another user, e.g. ``nobody``), numba refuses ``cache=True``
("cannot cache function ...: no locator available"). Then the cache goes to a private
folder under the system temp dir (``$TMPDIR/strapnav-numba-<uid>``); when even that is
impossible the kernels are compiled for this run only. Either is said once on stderr.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:  # pragma: no cover - exercised through both paths in the test-suite
    if os.environ.get("STRAPNAV_NO_NUMBA"):
        raise ImportError
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False

#: None while numba caches where it likes; else the temp folder the cache went to ("" = nowhere)
_FALLBACK: str | None = None


def _say(text: str) -> None:
    print(f"strapnav: note: {text}", file=sys.stderr, flush=True)


def _temp_cache_dir() -> str | None:
    """A private, writable cache folder under the temp dir, or None."""
    uid = os.getuid() if hasattr(os, "getuid") else 0
    d = os.path.join(tempfile.gettempdir(), f"strapnav-numba-{uid}")
    try:
        os.makedirs(d, mode=0o700, exist_ok=True)
        st = os.stat(d)
        if hasattr(os, "getuid") and st.st_uid != uid:  # someone else's folder: not ours to trust
            return None
        probe = tempfile.NamedTemporaryFile(dir=d, delete=True)  # noqa: SIM115
        probe.close()
    except OSError:
        return None
    return d


def njit_cached(func: F, **options: Any) -> F:
    """``numba.njit(cache=True, **options)(func)``, falling back as the module says."""
    global _FALLBACK
    import numba as nb  # also when STRAPNAV_NO_NUMBA is set: a caller that asks wants it compiled

    if _FALLBACK == "":  # no cache anywhere: do not try again for every function
        return nb.njit(cache=False, **options)(func)  # type: ignore[return-value]
    try:
        return nb.njit(cache=True, **options)(func)  # type: ignore[return-value]
    except RuntimeError as exc:
        if "cannot cache" not in str(exc):
            raise
    if _FALLBACK is None:
        d = _temp_cache_dir()
        if d is not None:
            nb.config.CACHE_DIR = d
            try:
                out = nb.njit(cache=True, **options)(func)
            except RuntimeError:
                pass
            else:
                _FALLBACK = d
                _say(f"numba cannot write its cache next to strapnav or in your cache folder; "
                     f"caching compiled kernels in {d}")
                return out  # type: ignore[return-value]
        _FALLBACK = ""
        _say("numba cannot write a cache anywhere; kernels are compiled for this run only "
             "(set NUMBA_CACHE_DIR to a writable folder to keep them)")
    return nb.njit(cache=False, **options)(func)  # type: ignore[return-value]


def jit(func: F) -> F:
    if HAVE_NUMBA:
        return njit_cached(func, fastmath=False, error_model="numpy")
    func.py_func = func  # type: ignore[attr-defined]
    return func



def jit_inline(func: F) -> F:
    """:func:`jit`, inlined into its compiled callers (numba ``inline='always'``)."""
    if HAVE_NUMBA:
        return njit_cached(func, fastmath=False, error_model="numpy", inline="always")
    func.py_func = func  # type: ignore[attr-defined]
    return func


#: said before a run whose kernels are not in numba's cache (:func:`will_compile`)
COMPILE_NOTICE = ("compiling the filter's numba kernels: the first run after an install or an upgrade "
                  "takes 1-2 min; later runs load them from the cache")


def will_compile(*funcs: Any) -> bool:
    """True when a compiled function of ``funcs`` has nothing compiled in this process and
    no fresh entry in numba's on-disk cache, so that its first call compiles (the replay
    kernel: about a minute on a 2-core machine). False without numba, and when numba's
    cache internals are not what this reads (a note is not worth an error)."""
    if not HAVE_NUMBA:
        return False
    try:
        for f in funcs:
            if f.signatures:
                continue
            cache_file = getattr(f._cache, "_cache_file", None)
            if cache_file is None or not cache_file._load_index():  # no cache, or empty / stale
                return True
    except Exception:  # noqa: BLE001 - numba internals changed: say nothing
        return False
    return False
