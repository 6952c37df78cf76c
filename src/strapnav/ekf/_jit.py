"""The numba helpers live in :mod:`strapnav._jit` (the readers use them too); the
filter's modules import them from here."""

from __future__ import annotations

from .._jit import HAVE_NUMBA, jit, jit_inline, njit_cached

__all__ = ["HAVE_NUMBA", "jit", "jit_inline", "njit_cached"]
