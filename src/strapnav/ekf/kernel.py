"""Compiled batch kernel: the step loop over a prepared schedule.

It is a loop over :mod:`strapnav.ekf.step` -- the very functions the filterpy engine
(:mod:`strapnav.ekf.engine`) calls for each sample; ``tests/test_engine_kernel.py``
checks that the two give the same solution. Without numba the same source runs as
plain Python/numpy (the "plain-numpy" path of ``scripts/bench_filter.py``).

Schedule conventions (built by :mod:`strapnav.pipeline.replay`):

* ``x0``/``P0`` hold at ``t_us[0]``; step ``k >= 1`` propagates from ``t_us[k-1]`` to
  ``t_us[k]`` with the interval's mean rate ``gyro[k]``, specific force ``accel[k]``
  and length ``dt[k]``.
* Measurement event ``e`` is processed right after step ``ev_k[e]``, the first step
  whose time is at or after the measurement is available (its stamp). Its prediction
  uses the state at its time of validity ``ev_t_us[e]`` (a GPS fix: stamp minus the
  GPS delay), interpolated in a short history of past states; the correction is
  applied to the current state (delayed-measurement fusion).
"""

from __future__ import annotations

import numpy as np

from . import aiding
from ._jit import jit
from .state import N_ERROR
from .step import epoch_diverged, fuse, gap_too_long, gsf_row, imu_step, new_memory, output_row
from .step import flush as flush_cov


@jit
def due_mask(t_step_us: np.ndarray, kind: np.ndarray, aux0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The events :func:`strapnav.ekf.aiding.due` lets through, given the step time each
    is processed at: the sources' own rate limits, run ahead of the loop so that it
    does not iterate over samples it would skip anyway."""
    n = kind.shape[0]
    keep = np.ones(n, dtype=np.bool_)
    aux = aux0.copy()
    for e in range(n):
        t_s = t_step_us[e] * 1e-6
        if aiding.due(kind[e], t_s, aux, p):
            aiding.mark(kind[e], t_s, aux)
        else:
            keep[e] = False
    return keep


@jit
def run_kernel(
    t_us: np.ndarray, dt: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
    ev_k: np.ndarray, ev_kind: np.ndarray, ev_t_us: np.ndarray, ev_z: np.ndarray,
    ev_r: np.ndarray, ev_dim: np.ndarray, out_mask: np.ndarray,
    x0: np.ndarray, P0: np.ndarray, aux0: np.ndarray, p: np.ndarray,
    ref_e: np.ndarray, c_ref: np.ndarray,
    w: np.ndarray, hist_t: np.ndarray, hist_x: np.ndarray,
    x_out: np.ndarray, sd_out: np.ndarray, flags_out: np.ndarray, t_out: np.ndarray, gsf_out: np.ndarray,
    in_used: np.ndarray, in_acc: np.ndarray, in_nis: np.ndarray, in_m: np.ndarray,
    in_z: np.ndarray, in_zp: np.ndarray, in_H: np.ndarray, in_R: np.ndarray, in_S: np.ndarray,
    smooth: bool, rec_row: np.ndarray, rec_xprior: np.ndarray, rec_Pprior: np.ndarray,
    rec_xpost: np.ndarray, rec_Ppost: np.ndarray, rec_phi: np.ndarray,
) -> tuple[int, int, int]:
    """Run the filter over the schedule, writing rows and innovation records in place.

    ``w``/``hist_t``/``hist_x`` are the step memory (:func:`strapnav.ekf.step.new_memory`,
    the EKF-GSF bank included). ``gsf_out`` (rows, 2): the bank's yaw and 1-sigma [rad]
    per row (NaN before its first fix).
    Returns (rows written, IMU index reached, smoother epochs recorded): the index is
    ``len(t_us)`` when the whole schedule ran, else the step at which the filter
    diverged or an IMU gap was too long (:func:`strapnav.ekf.step.gap_too_long`); that
    row is not written, and the pipeline re-initialises there.

    With ``smooth``, every step that has a measurement or an output row is a smoother
    epoch: its prior and posterior state and covariance, and the transition from the
    previous epoch, go to the ``rec_*`` arrays (:mod:`strapnav.ekf.smoother`).
    """
    n = t_us.shape[0]
    n_ev = ev_k.shape[0]
    x = x0.copy()
    P = P0.copy()
    aux = aux0.copy()
    e = 0
    n_out = 0
    nr = 0
    phi_acc = np.eye(N_ERROR) if smooth else np.zeros((0, 0))
    sd = np.zeros(N_ERROR)
    for k in range(n):
        if k > 0 and gap_too_long(dt[k], p):
            return n_out, k, nr
        imu_step(x, P, aux, w, hist_t, hist_x, t_us[k], dt[k] if k > 0 else 0.0, gyro[k], accel[k], p,
                 smooth, phi_acc)
        epoch = smooth and (out_mask[k] or (e < n_ev and ev_k[e] == k))
        if epoch:
            flush_cov(x, P, w, p, smooth, phi_acc)
            rec_xprior[nr, :] = x
            rec_Pprior[nr, :, :] = P
            rec_phi[nr, :, :] = phi_acc
            rec_row[nr] = -1
            phi_acc[:, :] = np.eye(N_ERROR)
        while e < n_ev and ev_k[e] == k:
            used, acc, nis, m, z, zp, H, R, S = fuse(
                x, P, aux, w, hist_t, hist_x, t_us[k], ev_kind[e], ev_t_us[e], ev_z[e], ev_r[e],
                ev_dim[e], p, ref_e, c_ref, smooth, phi_acc)
            in_used[e] = used
            if used:
                in_acc[e] = acc
                in_nis[e] = nis
                in_m[e] = m
                in_z[e, :] = z
                in_zp[e, :] = zp
                in_H[e, :, :] = H
                in_R[e, :, :] = R
                in_S[e, :, :] = S
            e += 1
        if epoch_diverged(x, P, aux, w):
            return n_out, k, nr
        if out_mask[k]:
            div, f = output_row(x, P, aux, w, t_us[k], p, sd)
            if div:
                return n_out, k, nr
            x_out[n_out, :] = x
            sd_out[n_out, :] = sd
            flags_out[n_out] = f
            t_out[n_out] = t_us[k]
            gy, gs = gsf_row(w, p)
            gsf_out[n_out, 0] = gy
            gsf_out[n_out, 1] = gs
            if epoch:
                rec_row[nr] = n_out
            n_out += 1
        if epoch:
            rec_xpost[nr, :] = x
            rec_Ppost[nr, :, :] = P
            nr += 1
    return n_out, n, nr


__all__ = ["run_kernel", "due_mask", "new_memory"]
