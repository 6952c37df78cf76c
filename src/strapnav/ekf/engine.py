"""Step-by-step engine: a :class:`filterpy.kalman.ExtendedKalmanFilter` subclass.

Users and tuning scripts get filterpy's ``x``, ``P``, ``F``, ``Q``, ``y``, ``S``, ``K``
and ``log_likelihood``. It calls the same step functions as the compiled kernel
(:mod:`strapnav.ekf.step`). Differences from plain filterpy, all forced by the model:

* ``x`` is the nominal state (a 1-D array, see :mod:`strapnav.ekf.state`); ``P``,
  ``F``, ``Q``, ``K`` and ``H`` are over the error state, whose position block is in
  NED metres. ``update`` therefore applies ``K y`` through
  :func:`strapnav.ekf.model.boxplus` rather than ``x + K y``, and gates with a
  chi-square test (``gate``); it keeps filterpy's Joseph form.
* ``predict`` propagates the state at every IMU sample but the covariance over the
  accumulated interval only at the first sample of each 1/``covariance_rate_hz`` bin of
  the boot clock (``flush`` forces it, and every update does).
* :meth:`snapshot` / :meth:`restore` copy the whole filter memory, the EKF-GSF bank in
  ``work`` included (the live session re-runs a step when a measurement arrives late).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from ..params import FilterParams
from . import aiding
from .innovation import Innovation
from .model import error_jacobian_full, process_noise
from .packing import pack
from .state import (
    KIND_NAMES,
    N_ERROR,
    N_NOMINAL,
    W_ACCEL,
    W_COV_ACC,
    W_DT_IMU,
    W_GYRO,
)
from .step import epoch_diverged, fuse, gsf_row, imu_step, new_memory, output_row
from .step import flush as step_flush
from .update import kalman_update

_NO_PHI = np.zeros((0, 0))


@dataclass
class EngineSnapshot:
    """Everything :class:`StrapdownEKF` needs to resume from a point."""

    x: np.ndarray
    P: np.ndarray
    aux: np.ndarray
    work: np.ndarray
    hist_t: np.ndarray
    hist_x: np.ndarray
    t_us: int


class StrapdownEKF(ExtendedKalmanFilter):
    """The strapnav EKF, one IMU sample or one measurement at a time."""

    def __init__(
        self,
        params: FilterParams,
        ref_e: np.ndarray,
        c_ref: np.ndarray,
        x0: np.ndarray,
        P0: np.ndarray,
        aux0: np.ndarray,
        t0_us: int,
        gsf0: np.ndarray | None = None,
    ) -> None:
        super().__init__(dim_x=N_ERROR, dim_z=3)
        self.params = params
        self.p = pack(params)
        self.ref_e = np.asarray(ref_e, dtype=np.float64)
        self.c_ref = np.asarray(c_ref, dtype=np.float64)
        self.x = np.array(x0, dtype=np.float64).reshape(N_NOMINAL)
        self.P = np.array(P0, dtype=np.float64)
        self.aux = np.array(aux0, dtype=np.float64)
        self.t_us = int(t0_us)
        self.work, self.hist_t, self.hist_x = new_memory(gsf0)
        self.nis = float("nan")
        self.accepted = False
        self.gate = np.inf
        imu_step(self.x, self.P, self.aux, self.work, self.hist_t, self.hist_x, self.t_us, 0.0,
                 np.zeros(3), np.zeros(3), self.p, False, _NO_PHI)

    # ---------------------------------------------------------------- snapshots
    def snapshot(self) -> EngineSnapshot:
        return EngineSnapshot(self.x.copy(), self.P.copy(), self.aux.copy(), self.work.copy(),
                              self.hist_t.copy(), self.hist_x.copy(), self.t_us)

    def restore(self, s: EngineSnapshot) -> None:
        self.x = s.x.copy()
        self.P = s.P.copy()
        self.aux = s.aux.copy()
        self.work = s.work.copy()
        self.hist_t = s.hist_t.copy()
        self.hist_x = s.hist_x.copy()
        self.t_us = s.t_us

    # ------------------------------------------------------------------ predict
    def predict(self, u: tuple[float, np.ndarray, np.ndarray], t_us: int | None = None) -> None:  # type: ignore[override]
        """One IMU step ``u = (dt, gyro_mean, accel_mean)`` ending at ``t_us``."""
        dt, gyro, accel = u
        if t_us is not None:
            self.t_us = int(t_us)
        before = self.work[W_COV_ACC]
        imu_step(self.x, self.P, self.aux, self.work, self.hist_t, self.hist_x, self.t_us, float(dt),
                 np.asarray(gyro, dtype=np.float64), np.asarray(accel, dtype=np.float64), self.p,
                 False, _NO_PHI)
        if dt > 0.0 and self.work[W_COV_ACC] == 0.0:
            self._filterpy_FQ(before + dt)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def _filterpy_FQ(self, cov: float) -> None:
        """filterpy's ``F`` and ``Q`` attributes of the covariance step just taken over
        ``cov`` seconds (for users; the step itself is sparse,
        :func:`strapnav.ekf.model.propagate_covariance`)."""
        g = self.work[W_GYRO:W_GYRO + 3].copy()
        a = self.work[W_ACCEL:W_ACCEL + 3].copy()
        self.F = np.eye(N_ERROR) + error_jacobian_full(self.x, g, a, self.p) * cov
        self.Q = process_noise(self.x, cov, self.work[W_DT_IMU], self.p)

    def flush(self) -> None:
        """Propagate the covariance over the interval accumulated since the last flush."""
        cov = self.work[W_COV_ACC]
        step_flush(self.x, self.P, self.work, self.p, False, _NO_PHI)
        if cov > 0.0:
            self._filterpy_FQ(cov)

    # ------------------------------------------------------------------- update
    def update(  # type: ignore[override]
        self, z, HJacobian, Hx, R=None, args=(), hx_args=(), residual=np.subtract, gate: float = np.inf
    ) -> None:
        """filterpy's EKF update with the error-state correction and a chi-square gate.

        Sets ``y``, ``S``, ``SI``, ``K``, ``nis`` and ``accepted``; ``log_likelihood``
        follows from ``y`` and ``S`` as in filterpy. (Scheduled sensor measurements go
        through :meth:`process_event`, which runs the same update.)
        """
        if z is None:
            return
        if not isinstance(args, tuple):
            args = (args,)
        if not isinstance(hx_args, tuple):
            hx_args = (hx_args,)
        z = np.atleast_1d(np.asarray(z, dtype=np.float64))
        if R is None:
            R = self.R[: z.shape[0], : z.shape[0]]
        elif np.isscalar(R):
            R = np.eye(z.shape[0]) * R
        self.flush()
        H = np.ascontiguousarray(HJacobian(self.x, *args), dtype=np.float64)
        hx = Hx(self.x, *hx_args)
        y = np.ascontiguousarray(residual(z, hx), dtype=np.float64)
        nis, acc, S, K = kalman_update(self.x, self.P, y, H, np.ascontiguousarray(R, dtype=np.float64), float(gate))
        self._set_innovation(z, y, S, nis, acc)
        self.K = K

    def _set_innovation(self, z: np.ndarray, y: np.ndarray, S: np.ndarray, nis: float, acc: bool) -> None:
        self.y, self.S = y, S
        self.SI = np.linalg.inv(S)
        self.nis, self.accepted = float(nis), bool(acc)
        self.z = z.copy()
        self._log_likelihood = None
        self._likelihood = None
        self._mahalanobis = None
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    def process_event(
        self, kind: int, t_valid_us: int, z_in: np.ndarray, r_in: np.ndarray, dim: int
    ) -> Innovation | None:
        """Fuse one scheduled measurement (see :mod:`strapnav.ekf.kernel` for semantics).

        Returns the innovation record, or None when the source skipped the event.
        """
        cov = self.work[W_COV_ACC]
        used, acc, nis, m, z, zp, H, R, S = fuse(
            self.x, self.P, self.aux, self.work, self.hist_t, self.hist_x, self.t_us, int(kind),
            int(t_valid_us), np.asarray(z_in, dtype=np.float64), np.asarray(r_in, dtype=np.float64),
            int(dim), self.p, self.ref_e, self.c_ref, False, _NO_PHI)
        if used and cov > 0.0:
            self._filterpy_FQ(cov)
        if not used:
            return None
        zm, zpm = z[:m].copy(), zp[:m].copy()
        y = aiding.residual(int(kind), z, zp, m)
        self._set_innovation(zm, y, S[:m, :m].copy(), nis, acc)
        return Innovation(source=KIND_NAMES[kind], t_us=int(t_valid_us), z=zm, z_pred=zpm,
                          H=H[:m].copy(), R=R[:m, :m].copy(), S=S[:m, :m].copy(), nis=float(nis),
                          accepted=bool(acc))

    def gsf_yaw(self) -> tuple[float, float]:
        """The EKF-GSF bank's yaw and 1-sigma [rad] (NaN before its first fix); the bank
        is part of ``work``, so snapshots carry it."""
        y, s = gsf_row(self.work, self.p)
        return float(y), float(s)

    def epoch_diverged(self) -> bool:
        """After a step's measurements: has the filter diverged (tested at covariance
        epochs, as the kernel does, whatever the output rate)?"""
        return bool(epoch_diverged(self.x, self.P, self.aux, self.work))

    def output(self) -> tuple[bool, int, np.ndarray]:
        """An output epoch: (diverged, flags, 1-sigma of the error state). It leaves ``P``
        (and filterpy's ``F``/``Q``) as they are: rows do not step the filter."""
        sd = np.zeros(N_ERROR)
        div, f = output_row(self.x, self.P, self.aux, self.work, self.t_us, self.p, sd)
        return bool(div), int(f), sd
