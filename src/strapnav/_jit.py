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

numba keys a cached function on its own source file only, so a compiled function that
calls one in another module, or reads its constants, would load its stale cached code
after that module changed (an edited ``aiding/baro.py`` left both the replay kernel and
the filterpy engine running the old measurement). strapnav's functions are therefore
cached under a stamp of every module with compiled code and every strapnav module those
import (:func:`compiled_sources`): a change to any of them recompiles them all.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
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

_PACKAGE = Path(__file__).resolve().parent


_IMPORT = re.compile(r"^from[ \t]+(\.*)([\w.]*)[ \t]+import[ \t]+\(?([\w, \t]*)", re.M)
_COMPILED = re.compile(r"^@jit|njit_cached\(", re.M)


def _imported_modules(path: Path, text: str, root: Path, modules: dict[Path, str]) -> set[Path]:
    """The modules (keys of ``modules``) that module ``path`` (source ``text``) imports at
    module level (``from`` imports, relative or by the package's name: the only kind this
    package uses). Imports inside functions are left out: compiled code sees only module
    globals."""
    package = list(path.relative_to(root.parent).parts[:-1])  # the module's package
    out: set[Path] = set()
    for dots, module, names in _IMPORT.findall(text):
        if dots:
            base = package[: len(package) - len(dots) + 1] + (module.split(".") if module else [])
        elif module.split(".")[0] == root.name:
            base = module.split(".")
        else:
            continue
        for mod in [base] + [base + [n.strip()] for n in names.split(",") if n.strip()]:
            f = root.parent.joinpath(*mod)
            for cand in (f / "__init__.py", f.with_suffix(".py")):
                if cand in modules:
                    out.add(cand)
                    break
    return out


def _compiled_texts(root: Path) -> dict[Path, str]:
    """:func:`compiled_sources` with their sources, each file read once."""
    texts = {f: f.read_text(encoding="utf-8") for f in root.rglob("*.py")}
    todo = [f for f, text in texts.items() if f.name != "_jit.py" and _COMPILED.search(text)]
    seen = set(todo)
    while todo:
        f = todo.pop()
        for g in _imported_modules(f, texts[f], root, texts):
            if g not in seen:
                seen.add(g)
                todo.append(g)
    return {f: texts[f] for f in sorted(seen)}


def compiled_sources(root: Path = _PACKAGE) -> list[Path]:
    """The modules of the package at ``root`` that define compiled functions (``@jit``,
    ``njit_cached(...)``) and every module of the package they import, directly or not:
    the sources a compiled function's machine code can depend on."""
    return list(_compiled_texts(root))


@functools.cache
def package_stamp(root: Path = _PACKAGE) -> str:
    """sha256 over the names and contents of :func:`compiled_sources`."""
    h = hashlib.sha256()
    for f, text in _compiled_texts(root).items():
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + text.encode() + b"\0")
    return h.hexdigest()


def _install_package_stamp() -> None:
    """Put a locator before each of numba's file-backed ones in its list that caches
    strapnav's functions as that one does, but stamped with :func:`package_stamp` too.
    Where numba's cache internals are not what this expects, numba's own per-file stamps
    stay."""
    try:
        from numba.core import caching as nc

        bases = (nc.UserProvidedCacheLocator, nc.InTreeCacheLocator, nc.UserWideCacheLocator)
        locators = nc.CacheImpl._locator_classes
    except (ImportError, AttributeError):  # pragma: no cover - another numba
        return
    if any(getattr(c, "_strapnav", False) for c in locators):
        return
    prefix = str(_PACKAGE) + os.sep

    def stamped(base: type) -> type:
        class Locator(base):  # type: ignore[misc, valid-type]
            _strapnav = True

            @classmethod
            def from_function(cls, py_func: Any, py_file: str) -> Any:
                if not os.path.realpath(py_file).startswith(prefix):
                    return None  # not strapnav's: numba's own locators
                return super().from_function(py_func, py_file)

            def get_source_stamp(self) -> Any:
                return (super().get_source_stamp(), package_stamp())

        Locator.__name__ = Locator.__qualname__ = f"Strapnav{base.__name__}"
        return Locator

    # each before the numba locator it extends, where that one is in the list (functions
    # from elsewhere still find numba's own)
    locators[:] = [c for base in locators for c in ((stamped(base), base) if base in bases else (base,))]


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

    _install_package_stamp()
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
