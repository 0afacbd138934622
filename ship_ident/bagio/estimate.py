"""
From GPS, IMU and rudder samples to the core's ``t,u,v,r,psi,x,y,delta`` on a uniform grid.

Conventions (REP 103/145 in the bag, Fossen NED/FRD in the core, see ship_ident.ros.conversions):

* **Position**: latitude/longitude/altitude -> local tangent plane with ``pymap3d.geodetic2ned``
  about the first good fix (x North, y East). A fix whose implied speed from the last accepted one
  exceeds ``max_speed_mps`` (plus ``jump_tolerance_m`` for noise) is an impossible jump: rejected
  and counted. After 10 consecutive rejections the track is re-acquired at the new position (the
  earlier fixes, not the new ones, were the odd ones) and that is counted too.
* **Heading**: the IMU orientation's ENU yaw, mounting offset removed (:mod:`.read`), gives
  psi = pi/2 - yaw (clockwise from North), unwrapped; on the grid, the mean of the IMU samples in a
  window of one grid interval centred on the grid time (the decimation's anti-alias filter: no lag,
  it averages the AHRS noise down by sqrt(imu_rate/rate)).
* **Yaw rate**: r = -omega_z (FLU z up -> FRD z down), averaged over the same window.
* **Body velocities**: a linear Kalman filter (the heading, yaw rate and accelerations are known
  inputs) with state ``[x_N, y_E, u, v, b_x, b_y]``: position integrates the body velocity rotated
  by the measured heading, ``x' = u cos psi - v sin psi``, ``y' = u sin psi + v cos psi`` (Fossen
  2011, Eq. 2.40, 3-DOF); the body velocity integrates the IMU's horizontal specific force
  (accelerometer rotated into the level frame with the IMU's full orientation, then into the
  heading's axes) with the rigid-body coupling, ``u' = f_x - b_x + r v``, ``v' = f_y - b_y - r u``
  (Fossen 2011, Eq. 6.9: a_x = u' - v r, a_y = v' + u r for a level accelerometer at the origin);
  ``b`` are accelerometer biases (random walks). The accelerometer's white noise (``accel_noise``)
  is the process noise; the GPS (``gps_sigma_m``) measures the position. This is the standard
  loosely coupled GPS/INS filter reduced to the horizontal plane: the accelerometer carries the
  fast changes of u and v, the GPS removes the drift, so the filter needs no long averaging window
  (a GPS-only filter of the 1 m / 5 Hz fixes cannot reach 0.05 m/s on a zigzag: averaging long
  enough lags the turns). Without accelerations in the IMU (covariance[0] = -1 or all zeros) the
  filter falls back to u, v as random walks of density ``no_accel_noise`` (GPS only; worse, ~0.1
  m/s). Offline (``causal=False``, what ``ship-ident extract`` does) the Rauch-Tung-Striebel
  smoother runs backwards over the filtered states: a zero-lag, two-sided estimate. The forward
  filter alone (``causal=True``) is what a live node can compute: it converges in about 10 s from
  the start and then lags the truth by some 0.2-0.6 s on v (benchmarks/bags.py measures it).
  The antenna's and the IMU's lever arms are neglected (both assumed at the body origin).
* **Gyro bias**: offline, the mean gyro bias over the bag is (integral of r - change of heading) /
  duration, removed from r (``estimate_gyro_bias``; bags of 30 s or more). Causal: the same
  estimate from the data up to each IMU sample, applied once 30 s have passed.
* **Rudder**: ``rudder_mode='hold'`` (default) takes the last reading at or before the grid time
  (what a causal consumer sees, and the indicator is read faster than the grid); ``'interp'``
  interpolates linearly between the readings around it (offline only).
* **Grid**: times ``k * dt`` on the bag's clock (dt = 1/rate, whole ns), from the first time all
  three streams have started to the last time all three still run. A grid point is dropped (and the
  drop counted by reason) inside a gap of more than ``max_gps_gap_s`` between good fixes, of more
  than ``max_imu_gap_s`` between IMU samples, or with a rudder reading older than
  ``max_rudder_age_s``; the CSV then has a time gap, which ``data.transitions`` never bridges.
* **CSV time**: ``t = grid time - t_origin``, ``t_origin`` the bag's first message time rounded
  down to a whole second (so a bag made by ``make-bag`` has t equal to its simulation time).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ship_ident.bagio.read import BagReadError, ExtractSettings, SensorLog, read_sensors
from ship_ident.data import Trajectory

NS = 1_000_000_000
JUMP_REACQUIRE = 10
MIN_BIAS_SPAN_S = 30.0


@dataclass
class ExtractResult:
    traj: Trajectory
    grid_ns: np.ndarray  # absolute bag time of each row (int64 ns)
    t_origin_ns: int
    origin: tuple  # (lat, lon, alt) of the local tangent plane
    rejected: Counter = field(default_factory=Counter)  # messages, by stream and reason
    dropped: Counter = field(default_factory=Counter)  # grid points, by reason
    counts: Counter = field(default_factory=Counter)  # messages read, by stream
    causal: bool = False
    gyro_bias: float = 0.0  # rad/s (FRD r), removed from r
    gps_keep_ns: np.ndarray = field(
        default_factory=lambda: np.zeros(0, np.int64)
    )  # fixes used (times)
    aided: bool = False  # the velocity filter used the accelerometer
    velocity_fused: int = 0  # GPS velocities (gps_velocity_topic) fused

    def summary(self) -> str:
        rej = sum(self.rejected.values())
        lines = [
            f'{len(self.traj)} samples at '
            f'{1.0 / self.traj.dt if len(self.traj) > 1 else float("nan"):.3g} Hz, '
            f't_origin {self.t_origin_ns / NS:.3f} s (bag clock), origin lat {self.origin[0]:.7f} '
            f'lon {self.origin[1]:.7f}; messages read: '
            + ', '.join(f'{k} {v}' for k, v in sorted(self.counts.items()))
            + f'; rejected: {rej}; velocity filter '
            + ('GPS + accelerometer' if self.aided else 'GPS only (no accelerations in the IMU)')
            + (
                f' + {self.velocity_fused} GPS velocities'
                if self.velocity_fused
                else ''
            )
            + f'; gyro bias removed {math.degrees(self.gyro_bias):.4f} deg/s'
            + ('; causal (forward filter only)' if self.causal else '; smoothed (RTS)')
        ]
        for k, v in sorted(self.rejected.items()):
            lines.append(f'  rejected {k}: {v}')
        for k, v in sorted(self.dropped.items()):
            lines.append(f'  grid points dropped, {k}: {v}')
        return '\n'.join(lines)


def project(log: SensorLog, i0: int = 0):
    """NED positions (m) of the fixes about fix ``i0``; the origin (lat, lon, alt)."""
    import pymap3d

    lat0, lon0, alt0 = float(log.gps_lat[i0]), float(log.gps_lon[i0]), float(log.gps_alt[i0])
    n, e, _ = pymap3d.geodetic2ned(log.gps_lat, log.gps_lon, log.gps_alt, lat0, lon0, alt0)
    return np.asarray(n, float), np.asarray(e, float), (lat0, lon0, alt0)


def reject_jumps(t_ns, n, e, s: ExtractSettings, rejected: Counter) -> np.ndarray:
    """
    Boolean mask of the fixes kept (impossible jumps out).

    Each fix is tested against the last accepted one. Rejected fixes that are consistent among
    themselves form a run; a run of JUMP_REACQUIRE fixes means the track really is there: it is
    accepted (re-acquired), and if the accepted stretch before it was shorter than the run (an
    outlier at the start, say), that stretch is rejected instead.
    """
    keep = np.ones(t_ns.size, dtype=bool)

    def ok(i, j):
        dt = abs(t_ns[j] - t_ns[i]) / NS
        return math.hypot(n[j] - n[i], e[j] - e[i]) <= s.max_speed_mps * dt + s.jump_tolerance_m

    last = 0
    seg = [0]  # the accepted stretch since the start or the last re-acquisition
    run = []
    n_jump = n_reacq = 0
    for k in range(1, t_ns.size):
        if ok(last, k):
            last = k
            seg.append(k)
            run = []
            continue
        keep[k] = False
        n_jump += 1
        run = run + [k] if run and ok(run[-1], k) else [k]
        if len(run) >= JUMP_REACQUIRE:
            for j in run:
                keep[j] = True
            n_jump -= len(run)
            n_reacq += 1
            if len(seg) < len(run):
                for j in seg:
                    keep[j] = False
                n_jump += len(seg)
            last = run[-1]
            seg = list(run)
            run = []
    if n_jump:
        rejected['gps: impossible jump'] += n_jump
    if n_reacq:
        rejected['gps: re-acquired after a jump'] += n_reacq
    return keep


class BodyVelocityKF:
    """
    Kalman filter on ``[x_N, y_E, u, v, b_x, b_y]`` (see the module doc).

    Inputs held between IMU samples: heading psi (rad), yaw rate r (rad/s, FRD) and the body-frame
    horizontal specific force ``f = (f_x, f_y)`` (FRD, m/s^2). Aided (``aided=True``):
    ``u' = f_x - b_x + r v``, ``v' = f_y - b_y - r u`` (Fossen 2011, Eq. 6.9 with the specific
    force a_x = u' - v r, a_y = v' + u r of a level accelerometer), the biases random walks; the
    accelerometer noise is the process noise. Unaided: u, v are random walks of density ``q_free``.
    Positions integrate ``R(psi) (u, v)``; the GPS measures them.
    """

    def __init__(
        self,
        n0: float,
        e0: float,
        sigma_gps: float,
        accel_noise: float,
        bias_walk: float,
        aided: bool,
        q_free: float,
        bias_sigma: float = 0.02,
    ):
        self.x = np.array([n0, e0, 0.0, 0.0, 0.0, 0.0])
        b0 = float(bias_sigma) ** 2
        self.P = np.diag([sigma_gps**2, sigma_gps**2, 25.0, 25.0, b0, b0])
        self.R = np.eye(2) * sigma_gps**2
        self.aided = aided
        self.qa = (accel_noise if aided else q_free) ** 2
        self.qb = bias_walk**2 if aided else 0.0
        self.H = np.zeros((2, 6))
        self.H[0, 0] = self.H[1, 1] = 1.0
        self._I = np.eye(6)

    def transition(self, dt: float, psi: float, r: float, fx: float, fy: float):
        """
        Return ``(F, g, Q)`` of a step ``dt`` with the held inputs.

        ``x' = A x + B f`` discretised to second order, ``F = I + A dt + (A dt)^2 / 2`` (A: the
        position rows ``R(psi)`` on u, v; aided, the rotation ``r`` between u and v and the
        biases' ``-1``), ``g`` the specific force integrated, ``Q`` the white-acceleration noise
        (Simon 2006, Sec. 1.4). Written out entry by entry: one array each, no 6 x 6 products
        (this runs for every IMU sample).
        """
        c, s = math.cos(psi), math.sin(psi)
        cd, sd = c * dt, s * dt
        h = 0.5 * dt * dt
        if self.aided:
            rd = r * dt
            F = np.array(
                [
                    [1.0, 0.0, cd + h * s * r, -sd + h * c * r, -h * c, h * s],
                    [0.0, 1.0, sd - h * c * r, cd + h * s * r, -h * s, -h * c],
                    [0.0, 0.0, 1.0 - h * r * r, rd, -dt, -h * r],
                    [0.0, 0.0, -rd, 1.0 - h * r * r, h * r, -dt],
                    [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                ]
            )
            g = np.array(
                [h * (c * fx - s * fy), h * (s * fx + c * fy), dt * fx, dt * fy, 0.0, 0.0]
            )
        else:
            F = np.array(
                [
                    [1.0, 0.0, cd, -sd, 0.0, 0.0],
                    [0.0, 1.0, sd, cd, 0.0, 0.0],
                    [0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
                ]
            )
            g = np.zeros(6)
        qa = self.qa
        q3, q2, q1, qb = qa * dt**3 / 3.0, qa * dt**2 / 2.0, qa * dt, self.qb * dt
        Q = np.array(
            [
                [q3, 0.0, q2 * c, -q2 * s, 0.0, 0.0],
                [0.0, q3, q2 * s, q2 * c, 0.0, 0.0],
                [q2 * c, q2 * s, q1, 0.0, 0.0, 0.0],
                [-q2 * s, q2 * c, 0.0, q1, 0.0, 0.0],
                [0.0, 0.0, 0.0, 0.0, qb, 0.0],
                [0.0, 0.0, 0.0, 0.0, 0.0, qb],
            ]
        )
        return F, g, Q

    def predict(self, dt: float, psi: float, r: float, fx: float, fy: float):
        F, g, Q = self.transition(dt, psi, r, fx, fy)
        self.x = F @ self.x + g
        self.P = F @ self.P @ F.T + Q
        return F, g

    def update(self, n: float, e: float, var: Optional[float] = None) -> float:
        """
        Fuse a fix (NED, m; horizontal variance ``var`` or the constructor's).

        Returns its normalised innovation squared (chi-square with 2 degrees of freedom when
        consistent).
        """
        R = self.R if var is None else np.eye(2) * float(var)
        return self._fuse(self.H, R, np.array([n, e]))

    def _fuse(self, H, R, z) -> float:
        """Kalman update with measurement ``z = H x + noise(R)``; returns the NIS of ``z``."""
        y = z - H @ self.x
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ y
        IKH = self._I - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form
        self.P = 0.5 * (self.P + self.P.T)
        return float(y @ np.linalg.solve(S, y))

    def _velocity_model(self, psi: float):
        c, s = math.cos(psi), math.sin(psi)
        H = np.zeros((2, 6))
        H[0, 2], H[0, 3], H[1, 2], H[1, 3] = c, -s, s, c
        return H

    def velocity_nis(self, vn: float, ve: float, var_n: float, var_e: float, psi: float):
        """Return the NIS of a NED velocity measurement of ``R(psi) (u, v)`` (no update)."""
        H = self._velocity_model(psi)
        y = np.array([vn, ve]) - H @ self.x
        S = H @ self.P @ H.T + np.diag([float(var_n), float(var_e)])
        return float(y @ np.linalg.solve(S, y))

    def update_velocity(self, vn: float, ve: float, var_n: float, var_e: float, psi: float):
        """
        Fuse a NED velocity (m/s) measured as ``R(psi) (u, v)``, variances ``var_n, var_e``.

        Returns its normalised innovation squared.
        """
        R = np.diag([float(var_n), float(var_e)])
        return self._fuse(self._velocity_model(psi), R, np.array([vn, ve]))


VEL_GATE = 13.8  # chi-square, 2 degrees of freedom, p = 0.001: a GPS velocity beyond is an outlier
VEL_GATE_RESET = 10  # this many consecutive outliers: the next one is fused (the filter was off)


class VelocityGate:
    """
    Chi-square gate of the GPS velocities, for the smoother and the live filter alike.

    A velocity whose NIS is beyond VEL_GATE is rejected; after VEL_GATE_RESET rejections in a row
    the next one is fused all the same (the filter, not the receiver, was off).
    """

    BEYOND = f'gps_velocity: innovation beyond the chi-square gate ({VEL_GATE:g}, 2 dof)'
    FORCED = f'gps_velocity: fused after {VEL_GATE_RESET} consecutive outliers'
    NONFINITE = 'gps_velocity: non-finite innovation'

    def __init__(self):
        self.outliers = 0  # consecutive velocities beyond the gate

    def judge(self, nis: float):
        """Return ``(fuse, reason)``: the reason of a rejection, or FORCED for a forced fusion."""
        if not math.isfinite(nis):
            return False, self.NONFINITE
        if nis > VEL_GATE and self.outliers < VEL_GATE_RESET:
            self.outliers += 1
            return False, self.BEYOND
        forced = nis > VEL_GATE
        self.outliers = 0
        return True, self.FORCED if forced else None


def antenna_offset_ned(psi: float, x_fwd: float, y_port: float):
    """
    NED offset (m) of a GPS antenna at body FLU ``(x_fwd, y_port)`` for heading ``psi``.

    The antenna's position is the body origin's plus R(psi) l with l = (x_fwd, -y_port) in FRD
    (Fossen 2011, Eq. 2.40): subtracting it from a fix gives the origin's position, so yaw rate
    no longer shows up as a false sway of r times the lever arm.
    """
    lx, ly = float(x_fwd), -float(y_port)
    c, s = math.cos(psi), math.sin(psi)
    return c * lx - s * ly, s * lx + c * ly


def antenna_velocity_ned(psi: float, r: float, x_fwd: float, y_port: float):
    """
    NED velocity (m/s) of a GPS antenna at body FLU ``(x_fwd, y_port)`` relative to the origin's.

    It is R(psi) (r x l), l = (x_fwd, -y_port) in FRD, r the yaw rate (FRD): the time derivative
    of :func:`antenna_offset_ned` (Fossen 2011, Eq. 2.40 at constant l), ``(-r l_y, r l_x)`` in
    the body frame. Subtracted from a GPS velocity it leaves R(psi) (u, v).
    """
    lx, ly = float(x_fwd), -float(y_port)
    bx, by = -r * ly, r * lx
    c, s = math.cos(psi), math.sin(psi)
    return c * bx - s * by, s * bx + c * by


def _window_mean(t_ns, y, centres_ns, half_lo_ns, half_hi_ns):
    """Mean of ``y`` over ``[c - half_lo, c + half_hi)`` for each centre; NaN where empty."""
    csum = np.concatenate([[0.0], np.cumsum(y)])
    lo = np.searchsorted(t_ns, centres_ns - half_lo_ns, side='left')
    hi = np.searchsorted(t_ns, centres_ns + half_hi_ns, side='left')
    cnt = hi - lo
    out = np.full(centres_ns.size, np.nan)
    ok = cnt > 0
    out[ok] = (csum[hi[ok]] - csum[lo[ok]]) / cnt[ok]
    return out


def _bracket_gap(t_ns, centres_ns):
    """For each centre, the interval (s) between the samples just before/at and just after it."""
    idx = np.searchsorted(t_ns, centres_ns, side='right')
    prev = np.where(idx > 0, t_ns[np.maximum(idx - 1, 0)], np.iinfo(np.int64).min // 2)
    nxt = np.where(
        idx < t_ns.size, t_ns[np.minimum(idx, t_ns.size - 1)], np.iinfo(np.int64).max // 2
    )
    exact = (idx > 0) & (t_ns[np.maximum(idx - 1, 0)] == centres_ns)
    gap = (nxt - prev) / NS
    return np.where(exact, 0.0, gap)


def estimate(log: SensorLog, causal: bool = False) -> ExtractResult:
    """
    Return the grid trajectory from ``log`` (see the module doc).

    ``causal`` gives the live estimate instead (:mod:`ship_ident.bagio.live`: what the
    ``estimator`` node publishes from the same messages).
    """
    if causal:
        from ship_ident.bagio.live import live_estimate

        return live_estimate(log)
    return batch_estimate(log)


def batch_estimate(log: SensorLog, causal: bool = False) -> ExtractResult:
    """
    Return the whole-log estimate.

    That is the smoother, or with ``causal`` the forward filter run over the whole log (trailing
    means, the grid where the streams overlap; the benchmark's baseline for the live estimate).
    """
    s = log.settings
    rejected = Counter(log.rejected)
    dropped: Counter = Counter()
    n, e, origin = project(log)
    keep = reject_jumps(log.gps_t, n, e, s, rejected)
    if not keep[0]:  # the origin is the first good fix
        n, e, origin = project(log, int(np.argmax(keep)))
    gt, gn, ge = log.gps_t[keep], n[keep], e[keep]
    gv = log.gps_var[keep] if log.gps_var is not None else None
    if gt.size < 2:
        raise BagReadError(
            f'{log.path}: fewer than 2 GPS fixes left on {s.gps_topic!r} after rejecting jumps'
        )

    it = log.imu_t
    psi_i = np.unwrap(math.pi / 2.0 - log.imu_yaw)
    psi_i -= (
        2.0 * math.pi * round(float(psi_i[0]) / (2.0 * math.pi))
    )  # the first heading in [-pi, pi]
    r_i = -log.imu_wz
    gyro_bias = 0.0
    span = (it[-1] - it[0]) / NS
    if s.estimate_gyro_bias and not causal and span >= MIN_BIAS_SPAN_S:
        # mean gyro bias = (integral of r - heading change) / duration; the AHRS heading error
        # enters only through its end values (averaged over 1 s at each end)
        dt_i = np.diff(it) / NS
        integral = float(np.sum(0.5 * (r_i[1:] + r_i[:-1]) * dt_i))
        w = max(1, int(np.searchsorted(it, it[0] + NS)))
        d_psi = float(np.mean(psi_i[-w:]) - np.mean(psi_i[:w]))
        d_t = (float(np.mean(it[-w:])) - float(np.mean(it[:w]))) / NS
        gyro_bias = (integral * d_t / span - d_psi) / d_t
        r_i = r_i - gyro_bias
    elif s.estimate_gyro_bias and causal and span >= MIN_BIAS_SPAN_S:
        # the same estimate from the data so far, once 30 s have passed (0 before): causal
        dt_i = np.diff(it) / NS
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (r_i[1:] + r_i[:-1]) * dt_i)])
        psi_bar = _window_mean(it, psi_i, it, NS, 1)  # trailing 1 s means
        w = max(1, int(np.searchsorted(it, it[0] + NS)))
        elapsed = (it - it[0]) / NS
        d_t = elapsed - 0.5 * (it[w - 1] - it[0]) / NS
        b = np.where(
            elapsed >= MIN_BIAS_SPAN_S,
            (integral - (psi_bar - np.mean(psi_i[:w]))) / np.maximum(d_t, 1e-9),
            0.0,
        )
        gyro_bias = float(b[-1])
        r_i = r_i - b

    dt_ns = int(round(NS / s.rate_hz))
    t0 = max(gt[0], it[0], log.rudder_t[0])
    t1 = min(gt[-1], it[-1], log.rudder_t[-1])
    if t1 <= t0:
        raise BagReadError(
            f'{log.path}: the GPS, IMU and rudder streams do not overlap in time '
            f'(GPS {gt[0] / NS:.3f}-{gt[-1] / NS:.3f} s, IMU {it[0] / NS:.3f}-{it[-1] / NS:.3f} '
            's, '
            f'rudder {log.rudder_t[0] / NS:.3f}-{log.rudder_t[-1] / NS:.3f} s)'
        )
    k0 = -(-int(t0) // dt_ns)
    k1 = int(t1) // dt_ns
    grid = np.arange(k0, k1 + 1, dtype=np.int64) * dt_ns
    if grid.size < 2:
        raise BagReadError(
            f'{log.path}: the streams overlap for less than two grid intervals at {s.rate_hz} Hz'
        )

    # heading and yaw rate: window means (centred offline, trailing when causal)
    if causal:
        lo_w, hi_w = dt_ns, 1  # [t - dt, t]
    else:
        lo_w, hi_w = dt_ns // 2, dt_ns - dt_ns // 2
    psi_g = _window_mean(it, psi_i, grid, lo_w, hi_w)
    r_g = _window_mean(it, r_i, grid, lo_w, hi_w)
    empty = np.isnan(psi_g)
    psi_g[empty] = np.interp(grid[empty], it, psi_i)
    r_g[empty] = np.interp(grid[empty], it, r_i)

    # Kalman filter over IMU, fix and grid events
    fn, fe = log.imu_fn, log.imu_fe
    has_f = np.isfinite(fn) & np.isfinite(fe)
    aided = bool(s.use_accel) and has_f.mean() > 0.5
    if aided and not has_f.all():
        fn = np.interp(it, it[has_f], fn[has_f])
        fe = np.interp(it, it[has_f], fe[has_f])
    cps, sps = np.cos(psi_i), np.sin(psi_i)
    fx_i = np.where(np.isfinite(fn), fn * cps + fe * sps, 0.0) if aided else np.zeros(it.size)
    fy_i = np.where(np.isfinite(fn), -fn * sps + fe * cps, 0.0) if aided else np.zeros(it.size)
    KIND_IMU, KIND_FIX, KIND_GRID, KIND_VEL = 0, 1, 3, 2
    # the receiver's velocity: the smoother only (the causal run is the previous filter, kept)
    use_vel = bool(s.gps_velocity_topic) and log.vel_t is not None and not causal
    vt = log.vel_t if use_vel else np.zeros(0, dtype=np.int64)
    ev_t = np.concatenate([it, gt, grid, vt])
    ev_kind = np.concatenate(
        [
            np.full(it.size, KIND_IMU),
            np.full(gt.size, KIND_FIX),
            np.full(grid.size, KIND_GRID),
            np.full(vt.size, KIND_VEL),
        ]
    )
    ev_idx = np.concatenate(
        [np.arange(it.size), np.arange(gt.size), np.arange(grid.size), np.arange(vt.size)]
    )
    order = np.lexsort(
        (ev_kind, ev_t)
    )  # at equal times: the IMU sample, the fix, the GPS velocity, then the grid point
    ev_t, ev_kind, ev_idx = ev_t[order], ev_kind[order], ev_idx[order]
    first_fix = int(np.argmax(ev_kind == KIND_FIX))
    dn0, de0 = antenna_offset_ned(
        psi_i[max(int(np.searchsorted(it, gt[0], side='right')) - 1, 0)],
        s.gps_antenna_x_m,
        s.gps_antenna_y_m,
    )
    kf = BodyVelocityKF(
        gn[0] - dn0,
        ge[0] - de0,
        s.gps_sigma_m,
        s.accel_noise,
        s.accel_bias_walk,
        aided,
        s.no_accel_noise,
        s.accel_bias_sigma,
    )
    m = ev_t.size
    xf = np.zeros((m, 6))
    Pf = np.zeros((m, 6, 6))
    Fs = np.zeros((m, 6, 6))
    gs = np.zeros((m, 6))
    Pp = np.zeros((m, 6, 6))
    cur = max(int(np.searchsorted(it, ev_t[first_fix], side='right')) - 1, 0)  # IMU input held
    t_prev = ev_t[first_fix]
    eye = np.eye(6)
    gate, n_vel = VelocityGate(), 0  # GPS velocities: the gate; those fused
    for j in range(first_fix, m):
        dt = (ev_t[j] - t_prev) / NS
        if dt > 0:
            Fs[j], gs[j] = kf.predict(dt, psi_i[cur], r_i[cur], fx_i[cur], fy_i[cur])
        else:
            Fs[j] = eye
        Pp[j] = kf.P
        kind = ev_kind[j]
        if kind == KIND_IMU:
            cur = ev_idx[j]
        elif kind == KIND_FIX and j > first_fix:  # the first fix initialised the filter
            i = ev_idx[j]
            dn, de = antenna_offset_ned(psi_i[cur], s.gps_antenna_x_m, s.gps_antenna_y_m)
            kf.update(gn[i] - dn, ge[i] - de, None if gv is None else gv[i])
        elif kind == KIND_VEL and j > first_fix:
            i = ev_idx[j]
            dn, de = antenna_velocity_ned(
                psi_i[cur], r_i[cur], s.gps_antenna_x_m, s.gps_antenna_y_m
            )
            zn, ze = log.vel_n[i] - dn, log.vel_e[i] - de
            vn, ve = log.vel_var_n[i], log.vel_var_e[i]
            fuse, reason = gate.judge(kf.velocity_nis(zn, ze, vn, ve, psi_i[cur]))
            if fuse:
                n_vel += 1
                kf.update_velocity(zn, ze, vn, ve, psi_i[cur])
            else:
                rejected[reason] += 1
        xf[j], Pf[j] = kf.x, kf.P
        t_prev = ev_t[j]

    if causal:
        xs = xf
    else:
        xs = xf.copy()
        for j in range(m - 2, first_fix - 1, -1):
            C = Pf[j] @ Fs[j + 1].T @ np.linalg.inv(Pp[j + 1])
            xs[j] = xf[j] + C @ (xs[j + 1] - Fs[j + 1] @ xf[j] - gs[j + 1])
    gsel = ev_kind == KIND_GRID
    gidx = ev_idx[gsel]
    state = np.zeros((grid.size, 6))
    state[gidx] = xs[gsel]

    # rudder
    rt, rv = log.rudder_t, log.rudder
    idx = np.searchsorted(rt, grid, side='right') - 1
    if s.rudder_mode == 'hold':
        delta = rv[np.maximum(idx, 0)]
        age = (grid - rt[np.maximum(idx, 0)]) / NS
        bad_r = (idx < 0) | (age > s.max_rudder_age_s)
    else:
        delta = np.interp(grid, rt, rv)
        bad_r = _bracket_gap(rt, grid) > s.max_rudder_age_s

    # validity of each grid point
    bad_g = _bracket_gap(gt, grid) > s.max_gps_gap_s
    bad_i = _bracket_gap(it, grid) > s.max_imu_gap_s
    ok = ~(bad_g | bad_i | bad_r)
    if bad_g.any():
        dropped[f'gap of more than {s.max_gps_gap_s:g} s between good GPS fixes'] = int(
            bad_g.sum()
        )
    if bad_i.any():
        dropped[f'gap of more than {s.max_imu_gap_s:g} s between IMU samples'] = int(
            (bad_i & ~bad_g).sum()
        )
    if bad_r.any():
        dropped[f'rudder reading older than {s.max_rudder_age_s:g} s'] = int(
            (bad_r & ~bad_g & ~bad_i).sum()
        )
    dropped = Counter({k: v for k, v in dropped.items() if v})
    if ok.sum() < 2:
        raise BagReadError(
            f'{log.path}: fewer than 2 usable grid points '
            f'({", ".join(f"{k}: {v}" for k, v in dropped.items())})'
        )

    t_origin = (int(log.start_ns) // NS) * NS
    g = grid[ok]
    traj = Trajectory(
        t=(g - t_origin) / NS,
        u=state[ok, 2],
        v=state[ok, 3],
        r=r_g[ok],
        psi=psi_g[ok],
        x=state[ok, 0],
        y=state[ok, 1],
        delta=delta[ok],
        source=log.path,
    )
    counts = Counter({k: v for k, v in log.counts.items()})
    return ExtractResult(
        traj=traj,
        grid_ns=g,
        t_origin_ns=t_origin,
        origin=origin,
        rejected=rejected,
        dropped=dropped,
        counts=counts,
        causal=causal,
        gyro_bias=gyro_bias,
        aided=aided,
        gps_keep_ns=gt.copy(),
        velocity_fused=n_vel,
    )


def extract(
    path, settings: Optional[ExtractSettings] = None, causal: bool = False
) -> ExtractResult:
    """Read the bag at ``path`` and estimate the grid trajectory."""
    return estimate(read_sensors(path, settings), causal=causal)


def errors_vs_truth(traj: Trajectory, truth: Trajectory) -> dict:
    """
    Return the RMSE of u, v (m/s), r (deg/s), psi (deg) of ``traj`` against ``truth``.

    ``truth`` is interpolated to traj.t.
    """
    tt = truth.t
    inside = (traj.t >= tt[0]) & (traj.t <= tt[-1])
    t = traj.t[inside]
    out = {}
    for name in ('u', 'v'):
        d = getattr(traj, name)[inside] - np.interp(t, tt, getattr(truth, name))
        out[name] = float(np.sqrt(np.mean(d**2)))
    d = traj.r[inside] - np.interp(t, tt, truth.r)
    out['r_deg_s'] = float(np.degrees(np.sqrt(np.mean(d**2))))
    d = traj.psi[inside] - np.interp(t, tt, truth.psi)
    d = np.arctan2(np.sin(d), np.cos(d))
    out['psi_deg'] = float(np.degrees(np.sqrt(np.mean(d**2))))
    d = traj.delta[inside] - np.interp(t, tt, truth.delta)
    out['delta_deg'] = float(np.degrees(np.sqrt(np.mean(d**2))))
    out['n'] = int(inside.sum())
    return out
