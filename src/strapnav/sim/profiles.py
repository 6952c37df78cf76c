"""Smooth scalar time profiles built from polynomial smooth steps.

A :class:`StepProfile` is ``x(t) = x0 + sum_i dx_i S((t - t_i) / T_i)`` where ``S`` is
the degree-9 smooth step

    S(u) = 126 u^5 - 420 u^6 + 540 u^7 - 315 u^8 + 70 u^9,   0 <= u <= 1,

(``S = 0`` for ``u < 0``, ``S = 1`` for ``u > 1``), whose first four derivatives vanish
at both ends: a profile is C4 everywhere and a polynomial between breakpoints. Its
derivatives and its antiderivative are exact closed forms, so positions, velocities
and accelerations built from profiles are mutually exact (no numerical integration).
``max S' = S'(1/2) = 630/256 ~ 2.461``: a step of ``dx`` over ``T`` seconds has a peak
rate ``2.461 dx / T``. ``integral_0^1 S = 1/2``: after a velocity step of ``dv`` over
``T`` starting at ``t_i``, the position gained by time ``t > t_i + T`` is
``dv (t - t_i - T/2)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial import polynomial as P
from numpy.typing import ArrayLike, NDArray

_S = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=np.float64)
_S_DERIVS = [_S] + [P.polyder(_S, m) for m in range(1, 6)]
_S_INT = P.polyint(_S)  # antiderivative, zero at u = 0; equals 1/2 at u = 1
S_PEAK_RATE: float = float(P.polyval(0.5, _S_DERIVS[1]))  # 2.4609375


def smoothstep(u: ArrayLike, deriv: int = 0) -> NDArray[np.float64]:
    """``S(u)`` or its ``deriv``-th derivative with respect to ``u`` (0 outside (0, 1))."""
    u = np.asarray(u, dtype=np.float64)
    inside = (u > 0.0) & (u < 1.0)
    out = np.zeros_like(u)
    out[inside] = P.polyval(u[inside], _S_DERIVS[deriv])
    if deriv == 0:
        out[u >= 1.0] = 1.0
    return out


@dataclass
class StepProfile:
    """Sum of smooth steps; ``add(t_start, duration, delta)`` appends one."""

    x0: float = 0.0
    steps: list[tuple[float, float, float]] = field(default_factory=list)

    def add(self, t_start: float, duration: float, delta: float) -> StepProfile:
        if duration <= 0:
            raise ValueError("step duration must be positive")
        if t_start < 0:
            raise ValueError("steps start at t >= 0")
        self.steps.append((float(t_start), float(duration), float(delta)))
        return self

    def pulse(self, t_start: float, ramp: float, width: float, amplitude: float) -> StepProfile:
        """Rise by ``amplitude`` at ``t_start`` and fall back at ``t_start + width`` (both
        over ``ramp`` seconds); the pulse integrates to ``amplitude * width``."""
        if width < ramp:
            raise ValueError("pulse narrower than its ramps")
        self.add(t_start, ramp, amplitude)
        self.add(t_start + width, ramp, -amplitude)
        return self

    @property
    def breakpoints(self) -> list[float]:
        return sorted({b for t, d, _ in self.steps for b in (t, t + d)})

    def value_at_end(self) -> float:
        return self.x0 + sum(d for _, _, d in self.steps)

    def __call__(self, t: ArrayLike, deriv: int = 0) -> NDArray[np.float64]:
        """Value (``deriv`` = 0) or ``deriv``-th time derivative at times ``t`` [s]."""
        t = np.asarray(t, dtype=np.float64)
        fast = _on_sorted(t, lambda ts: self._call_sorted(ts, deriv)) if t.size >= _FAST_MIN else None
        if fast is not None:
            return fast
        out = np.full(t.shape, self.x0 if deriv == 0 else 0.0)
        for ts, dur, dx in self.steps:
            if deriv == 0:
                out += dx * smoothstep((t - ts) / dur)
            else:
                out += dx / dur**deriv * smoothstep((t - ts) / dur, deriv)
        return out

    def integral(self, t: ArrayLike) -> NDArray[np.float64]:
        """``integral_0^t x(s) ds`` (exact)."""
        t = np.asarray(t, dtype=np.float64)
        fast = _on_sorted(t, self._integral_sorted) if t.size >= _FAST_MIN else None
        if fast is not None:
            return fast
        out = self.x0 * t
        for ts, dur, dx in self.steps:
            out = out + dx * dur * _integral_unit((t - ts) / dur)
        return out

    # The same sums on non-decreasing 1-D times, each step's polynomial evaluated only on
    # its own span (:func:`_window`): element by element the very operations of the loops
    # above (so the same bits), without a dozen passes over every sample per step.
    def _call_sorted(self, t: NDArray[np.float64], deriv: int) -> NDArray[np.float64]:
        out = np.full(t.shape, self.x0 if deriv == 0 else 0.0)
        for ts, dur, dx in self.steps:
            c = dx if deriv == 0 else dx / dur**deriv
            i0, i1 = _window(t, ts, dur)
            out[:i0] += c * 0.0
            out[i0:i1] += c * smoothstep((t[i0:i1] - ts) / dur, deriv)
            out[i1:] += c * (1.0 if deriv == 0 else 0.0)
        return out

    def _integral_sorted(self, t: NDArray[np.float64]) -> NDArray[np.float64]:
        out = self.x0 * t
        for ts, dur, dx in self.steps:
            c = dx * dur
            i0, i1 = _window(t, ts, dur)
            out[:i0] += c * 0.0
            out[i0:i1] += c * _integral_unit((t[i0:i1] - ts) / dur)
            out[i1:] += c * (0.5 + ((t[i1:] - ts) / dur - 1.0))
        return out


#: below this many samples the plain loops are as fast
_FAST_MIN = 64


def _on_sorted(t: NDArray[np.float64],
               fn: Callable[[NDArray[np.float64]], NDArray[np.float64]]) -> NDArray[np.float64] | None:
    """``fn`` (elementwise in its times, which it needs non-decreasing and 1-D) applied to
    ``t`` of any shape and order: sorted first when it is not (a time grid is; the
    quadrature nodes of a fixed-wing position are not), the results put back in place.
    None when ``t`` holds NaN (the plain loops give it the value they always did)."""
    flat = t.reshape(-1)
    if bool(np.all(flat[1:] >= flat[:-1])):
        return fn(flat).reshape(t.shape)
    if np.isnan(flat).any():
        return None
    order = np.argsort(flat, kind="stable")
    out = np.empty(flat.shape)
    out[order] = fn(flat[order])
    return out.reshape(t.shape)


def _integral_unit(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """``integral_0^u S``: 0 before the step, 1/2 + (u - 1) after it."""
    inside = (u > 0.0) & (u < 1.0)
    j = np.zeros_like(u)
    j[inside] = P.polyval(u[inside], _S_INT)
    after = u >= 1.0
    j[after] = 0.5 + (u[after] - 1.0)
    return j


def _window(flat: NDArray[np.float64], ts: float, dur: float) -> tuple[int, int]:
    """``[i0, i1)`` of sorted ``flat``: the samples that may lie in a step's span
    ``(ts, ts + dur)`` (a 600-s 200-Hz flight simulates 2-3x faster for it). Before
    ``i0`` the step's ``u = (t - ts) / dur`` is negative; from ``i1`` on it is >= 1 however
    the division rounds (the margin is far above rounding at any time of day)."""
    i0 = int(np.searchsorted(flat, ts, side="left"))
    end = ts + dur * (1.0 + 1e-9) + 1e-12 * abs(ts)
    return i0, int(np.searchsorted(flat, end, side="right"))
