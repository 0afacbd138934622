"""
The live estimate: GPS, IMU and rudder samples in, one state per grid time out, as they come.

One implementation serves the ``estimator`` node (messages from the sensor drivers or from
``ros2 bag play``) and the ``player``'s ``causal: true`` (the same samples read from the bag):
:class:`LiveEstimator` takes the samples that :class:`ship_ident.bagio.read.SensorDecoder`
accepted, in the order they arrive, and returns the grid states that became complete.

Model: the Kalman filter of :mod:`ship_ident.bagio.estimate` (state ``[x_N, y_E, u, v, b_x, b_y]``,
driven by the IMU's heading, yaw rate and horizontal specific force, updated by the fixes), with

* **Order**: the samples are processed in stamp order. A stream may lag the others (a GPS fix
  reaches the log some 0.1 s after its time of validity): the filter only advances to the *safe
  time*, the IMU's latest stamp or, when the GPS has not yet reported that far, the GPS's latest
  stamp, but never more than ``max_wait_s`` behind the IMU. A sample stamped before the safe time
  arrives too late and is rejected (counted). So the result depends on the stamps alone, not on how
  the topics interleave on the way (what makes ``ros2 bag play`` + estimator equal the player).
* **Fixed lag** (``output_lag_s``, L): the state at grid time t is published once the safe time
  has reached t + L, and it is the Rauch-Tung-Striebel smoother's estimate over the filter's
  history from t to the safe time (Rauch, Tung & Striebel 1965; a fixed-lag smoother, Simon 2006,
  "Optimal State Estimation", Sec. 9.3): the fixes and accelerations of the next L seconds correct
  the state at t, which is what costs a forward filter its lag on v. L = 0 is the forward filter.
  The heading and yaw rate at t are the mean of the IMU samples in the grid interval centred on t
  when L >= dt/2 (as offline), else in the trailing interval [t - dt, t].
* **Lever arm**: a fix is the antenna's position; the antenna's offset R(psi) l is removed from it
  (``gps_antenna_x_m``, ``gps_antenna_y_m``: body FLU, from the IMU), else yaw rate appears as a
  false sway of r times the lever arm.
* **GPS noise**: each fix's own covariance when it has one (``gps_covariance: message``), else
  ``gps_sigma_m``. The normalised innovation squared (NIS) of each fix is kept for diagnostics.
* **Gyro bias**: a two-state Kalman filter on the heading and the gyro's bias
  (:class:`GyroBiasKF`) from the first sample on, its prior ``gyro_bias_sigma_deg_s``, the
  heading's and the gyro's white noise measured from the samples; r at t is corrected with the
  bias estimated from the samples up to the time it is published (t + L). The earlier running
  mean (integral of r - change of heading) / elapsed time, applied from 10 s on, left r 0.5 deg/s
  off for the first 10 s on a bag with a 0.5 deg/s bias (benchmarks/estimator.py).
* **Impossible jumps**: a fix implying more than ``max_speed_mps`` (+ ``jump_tolerance_m``) from
  the last accepted one is rejected; 10 consecutive ones consistent among themselves re-acquire
  the track there (the filter's position is reset to it), counted.
* **GPS velocity** (``gps_velocity_topic``, when set): the receiver's NED velocity of the
  antenna, fused at its stamp as ``R(psi) (u, v) = v_antenna - R(psi) (r x l)``
  (:meth:`BodyVelocityKF.update_velocity`, the lever arm by
  :func:`ship_ident.bagio.estimate.antenna_velocity_ned`), its noise the message's covariance or
  ``gps_velocity_sigma``; an innovation beyond the chi-square gate VEL_GATE is rejected (counted)
  and leaves the filter as it was, VEL_GATE_RESET outliers in a row and the next is fused. Its
  stream is waited for as the fixes' (``max_wait_s``). Without the topic nothing changes.
* **Outages**: a grid point is not published (counted by reason) inside a gap of more than
  ``max_gps_gap_s`` between good fixes (so dead reckoning is bounded by it: the state is published
  again by itself when fixes return), more than ``max_imu_gap_s`` between IMU samples, with a
  rudder reading older than ``max_rudder_age_s``, or with a non-finite value. Nothing is published
  while the IMU is silent (it drives the grid).
* **Start-up** (``startup_s``): the grid points of the filter's first seconds after the fix that
  started it (again after a restart) are not published (counted): its velocity starts diffuse and
  its accelerometer bias at the prior, and over those seconds the estimate wanders within its own
  (wide) error bars. What is published after them is unchanged by the setting.
* **Rudder**: the last reading stamped at or before the grid time (``rudder_mode`` 'interp' is
  offline only).

Lag of what is published: the state at t leaves at safe time t + L, i.e. L after t when the GPS is
on time (its fix stamped past t + L has arrived), at most ``max_wait_s`` more when it is not; the
estimate itself has no lag beyond the trailing heading window when L < dt/2 (measured by
benchmarks/estimator.py).
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections import Counter, deque
from itertools import islice
from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import pymap3d

from ship_ident.bagio.estimate import (
    JUMP_REACQUIRE,
    NS,
    BodyVelocityKF,
    ExtractResult,
    VelocityGate,
    antenna_offset_ned,
    antenna_velocity_ned,
)
from ship_ident.bagio.read import MAX_ACCEL, BagReadError, ExtractSettings, SensorLog
from ship_ident.data import Trajectory

_IMU, _FIX, _GRID = 0, 1, 2  # order of events at equal stamps (as offline)
_VEL = 3  # a GPS velocity: after the fix of the same stamp (the grid is not in the queue)
MAX_PENDING = 20000  # samples waiting for the safe time (a silent IMU)
NIS_KEEP = 100
GYRO_BIAS_WALK = math.radians(0.0005)  # rad/s/sqrt(s): random walk of the gyro bias
HEADING_VAR0 = math.radians(5.0) ** 2  # the first heading sample's assumed variance
# prior of the measured noise variances: N_PRIOR pseudo-samples of these values (the conjugate
# prior of a variance), so the first few differences cannot make the filter overconfident
NOISE_N_PRIOR = 50
HEADING_NOISE_PRIOR = math.radians(1.0)  # rad, per sample
GYRO_NOISE_PRIOR = math.radians(0.3)  # rad/s, per sample
JUMP_SIGMAS = 6.0  # a heading difference beyond this many sigma is a jump, not noise


def _stamp(entry):
    """Return the stamp of a ``(t, ...)`` entry (the key of the bisections)."""
    return entry[0]


@dataclass
class LiveSample:
    """One published state: grid time (ns, sensor clock) and the core's quantities (NED/FRD)."""

    t_ns: int
    u: float
    v: float
    r: float
    psi: float
    x: float
    y: float
    delta: float
    sigma_u: float  # 1-sigma of u and v from the forward filter at t (m/s)
    sigma_v: float
    sigma_r: float  # standard error of the window mean of r (rad/s)


class GyroBiasKF:
    """
    The gyro's bias from the heading: a two-state Kalman filter on ``[psi, b]``.

    ``psi' = r_gyro - b`` (the gyro integrated, trapezoidal), ``b'`` a random walk
    (GYRO_BIAS_WALK); measured ``psi`` = the AHRS heading plus white noise. It is the classical
    gyro/compass complementary filter with a bias state (Fossen 2011, *Handbook of Marine Craft
    Hydrodynamics and Motion Control*, Ch. 11, the heading observers with a gyro-bias state; the
    bias walk from the simulated MEMS gyro's Gauss-Markov bias, 0.005 deg/s over 300 s:
    0.005 sqrt(2 / 300) = 0.0004 deg/s/sqrt(s)). The heading's white noise and the gyro's are
    not settings:
    they are measured from the samples themselves, the running mean square of the first
    differences (the true heading and rate change little in one IMU interval): the heading's
    ``(d psi - r dt)^2 / 2``, the gyro's ``(d r)^2 / 2`` per sample, each with NOISE_N_PRIOR
    pseudo-samples of a conservative value (the conjugate prior of a variance: without it the
    first few differences can make the filter overconfident, which doubled the bias error after
    3 s in test/bagio/test_live.py). The bias prior is ``gyro_bias_sigma_deg_s`` (the gyro's
    turn-on bias, 1 sigma). A heading difference beyond JUMP_SIGMAS of its noise is a jump of the
    AHRS (a reset, a magnetic disturbance), not a rate: the filter takes the new heading as is and
    keeps its bias (counted by the caller); a rate difference beyond it stays out of the noise
    statistics.
    """

    def __init__(self, t_ns, psi, r, bias_sigma):
        self.t, self.r = int(t_ns), float(r)
        self.psi_prev = float(psi)
        self.x0, self.b = float(psi), 0.0
        self.p00, self.p01, self.p11 = HEADING_VAR0, 0.0, float(bias_sigma) ** 2
        self.n = 0
        self.sum_dpsi2 = 0.0
        self.sum_dr2 = 0.0
        self.jumps = 0  # heading jumps taken as the new heading

    def step(self, t_ns, psi, r):
        """Advance to the sample ``(t_ns, psi, r)`` and fuse its heading."""
        dt = (int(t_ns) - self.t) / NS
        if dt <= 0:
            return
        inc = 0.5 * (r + self.r) * dt
        n = self.n + NOISE_N_PRIOR
        r_var = (0.5 * self.sum_dpsi2 + NOISE_N_PRIOR * HEADING_NOISE_PRIOR**2) / n
        g_var = (0.5 * self.sum_dr2 + NOISE_N_PRIOR * GYRO_NOISE_PRIOR**2) / n
        d_psi, d_r = psi - self.psi_prev - inc, r - self.r
        jump = d_psi * d_psi > JUMP_SIGMAS**2 * 2.0 * r_var
        if not jump:  # the noise statistics: a heading jump or a rate spike is no noise sample
            if d_r * d_r <= JUMP_SIGMAS**2 * 2.0 * g_var:
                self.n += 1
                self.sum_dpsi2 += d_psi * d_psi
                self.sum_dr2 += d_r * d_r
        self.t, self.r, self.psi_prev = int(t_ns), float(r), float(psi)
        # the trapezoidal integral of the gyro's white noise over dt: half its variance times dt^2
        q_psi = 0.5 * g_var * dt * dt
        # predict: psi += (r - b) dt
        self.x0 += inc - self.b * dt
        p00 = self.p00 - 2.0 * dt * self.p01 + dt * dt * self.p11 + q_psi
        p01 = self.p01 - dt * self.p11
        p11 = self.p11 + GYRO_BIAS_WALK**2 * dt
        if jump:  # the AHRS's heading jumped (a reset, a magnetic disturbance): take it as is
            self.jumps += 1
            self.x0, self.p00, self.p01, self.p11 = float(psi), r_var, 0.0, p11
            return
        # update with the heading
        s = p00 + r_var
        k0, k1 = p00 / s, p01 / s
        y = psi - self.x0
        self.x0 += k0 * y
        self.b += k1 * y
        self.p00, self.p01, self.p11 = (1 - k0) * p00, (1 - k0) * p01, p11 - k1 * p01


class LiveEstimator:
    """Streaming estimate (see the module doc); feed :meth:`gps`, :meth:`imu`, :meth:`rudder`."""

    def __init__(self, settings: Optional[ExtractSettings] = None):
        s = (settings or ExtractSettings()).validate()
        self.s = s
        self.dt_ns = int(round(NS / s.rate_hz))
        self.lag_ns = int(round(s.output_lag_s * NS))
        self.wait_ns = int(round(s.max_wait_s * NS))
        self.startup_ns = int(round(s.startup_s * NS))
        self._startup_end = None  # grid times before this are not published (the start-up)
        self.centred = self.lag_ns >= self.dt_ns // 2
        self.rejected: Counter = Counter()
        self.dropped: Counter = Counter()
        self.published = 0
        self.origin = None  # (lat, lon, alt) of the tangent plane
        self.aided = None  # decided by the first IMU sample
        self.gyro_bias = 0.0
        self.last = {'gps': None, 'imu': None, 'rudder': None, 'gps_velocity': None}
        self.nis = deque(maxlen=NIS_KEEP)
        self.vel_nis = deque(maxlen=NIS_KEEP)  # NIS of the fused GPS velocities
        self.vel_fused = 0
        self._vel_gate = VelocityGate()  # chi-square gate of the GPS velocities
        self._use_vel = bool(s.gps_velocity_topic)
        self.gps_keep_ns: List[int] = []
        self._pending = []  # heap of (t, kind, seq, payload)
        self._seq = 0
        self._t_done = None  # stamp of the last processed event
        self._kf = None
        self._acc = None  # (F, g): the IMU steps' transition since the last history entry
        self._held = None  # (psi, r, fx, fy) of the last processed IMU sample
        self._hist = []  # filter history: [t, kind, x, P, C, d, grid map]
        self._restart_at = 0  # absolute index of the entry that (re)started it
        self._seg_start = None  # absolute index of the last grid entry
        self._seg = None  # (A, b): x_s(that grid entry) = b + A x_s(latest)
        self._hist0 = 0  # index in _hist of the oldest grid point to publish
        self._grids = deque()  # absolute _hist indices of grid points to publish
        self._hist_base = 0  # absolute index of _hist[0]
        self._next_grid = None  # ns of the next grid time to enter the filter
        self._imu = deque()  # (t, psi, raw r, gyro bias after it) of the recent IMU samples
        self._imu_recv = deque()  # stamps of the recent IMU samples received
        self._fixes = deque()  # stamps of the recent accepted fixes
        self._rudders = deque()  # (t, delta)
        self._last_fix = None  # (t, n, e) of the last accepted fix (antenna)
        self._run = []  # consecutive rejected fixes (t, n, e)
        self._psi_prev = None
        self._f_prev = (0.0, 0.0)
        self._gb = None  # the gyro-bias filter (GyroBiasKF), from the first IMU sample

    # -- inputs ---------------------------------------------------------------------------------

    def gps(self, t_ns: int, lat: float, lon: float, alt: float, var: Optional[float] = None):
        """Take an accepted fix (stamp ns, degrees, m; horizontal variance m^2 or None)."""
        if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90 and abs(lon) <= 180):
            self.rejected['gps: non-finite or out-of-range position'] += 1
            return []
        alt = float(alt) if math.isfinite(alt) else 0.0
        if var is not None and not (math.isfinite(var) and var > 0):
            var = None
        if not self._accept('gps', t_ns):
            return []
        if self.origin is None:
            self.origin = (float(lat), float(lon), float(alt))
        n, e, _ = pymap3d.geodetic2ned(lat, lon, alt, *self.origin)
        v = float(var) if var is not None else float(self.s.gps_sigma_m) ** 2
        self._push(t_ns, _FIX, (float(n), float(e), v))
        return self._run_to_safe()

    def gps_velocity(self, t_ns: int, v_n: float, v_e: float, var_n: float, var_e: float):
        """
        Take an accepted GPS velocity.

        The sample is its stamp (ns), the antenna's North and East velocity (m/s) and their
        variances ((m/s)^2), as :meth:`SensorDecoder.gps_velocity` returns them.
        """
        if not all(math.isfinite(x) for x in (v_n, v_e)):
            self.rejected['gps_velocity: non-finite velocity'] += 1
            return []
        if math.hypot(v_n, v_e) >= self.s.max_speed_mps:
            self.rejected['gps_velocity: speed of max_speed_mps or more'] += 1
            return []
        sig2 = float(self.s.gps_velocity_sigma) ** 2
        var_n = float(var_n) if math.isfinite(var_n) and var_n > 0 else sig2
        var_e = float(var_e) if math.isfinite(var_e) and var_e > 0 else sig2
        if not self._accept('gps_velocity', t_ns):
            return []
        self._push(t_ns, _VEL, (float(v_n), float(v_e), var_n, var_e))
        return self._run_to_safe()

    def imu(self, t_ns: int, yaw: float, wz: float, f_n: float, f_e: float):
        """
        Take an accepted IMU sample.

        The sample is the ship's ENU yaw (rad), FLU z rate (rad/s) and specific force N, E.
        """
        if not self._accept('imu', t_ns):
            return []
        self._imu_recv.append(int(t_ns))
        self._push(t_ns, _IMU, (float(yaw), float(wz), float(f_n), float(f_e)))
        return self._run_to_safe()

    def rudder(self, t_ns: int, delta: float):
        """Take an accepted rudder reading (stamp ns, the core's delta in rad)."""
        if not math.isfinite(delta):
            self.rejected['rudder: non-finite value'] += 1
            return []
        if not self._accept('rudder', t_ns):
            return []
        self._rudders.append((int(t_ns), float(delta)))
        return self._emit()

    def _accept(self, stream, t_ns) -> bool:
        t_ns = int(t_ns)
        last = self.last[stream]
        if last is not None and t_ns <= last:
            self.rejected[f'{stream}: stamp not increasing'] += 1
            return False
        if stream != 'rudder' and self._t_done is not None and t_ns < self._t_done:
            self.rejected[
                f'{stream}: arrived after the estimate had passed its stamp '
                f'(more than max_wait_s late)'
            ] += 1
            self.last[stream] = t_ns
            return False
        self.last[stream] = t_ns
        return True

    def _push(self, t, kind, payload):
        if len(self._pending) >= MAX_PENDING:
            heapq.heappop(self._pending)
            self.rejected['dropped while waiting for the IMU (too many samples pending)'] += 1
        heapq.heappush(self._pending, (int(t), kind, self._seq, payload))
        self._seq += 1

    # -- the filter -----------------------------------------------------------------------------

    def safe_time(self) -> Optional[int]:
        """Stamp up to which every stream has reported (or was waited for); None before the IMU."""
        ti, tg = self.last['imu'], self.last['gps']
        if ti is None:
            return None
        if tg is None or tg < ti:
            T = max(tg if tg is not None else ti - self.wait_ns, ti - self.wait_ns)
        else:
            T = ti
        if self._use_vel:  # the GPS velocity is waited for as the fixes are
            tv = self.last['gps_velocity']
            T = min(T, max(tv if tv is not None else ti - self.wait_ns, ti - self.wait_ns))
        return T

    def _run_to_safe(self):
        T = self.safe_time()
        if T is None:
            return []
        while True:
            t_ev = self._pending[0][0] if self._pending else None
            g = self._next_grid
            if t_ev is not None and t_ev <= T and (g is None or t_ev <= g):
                t, kind, _, payload = heapq.heappop(self._pending)
                if kind == _IMU:
                    self._on_imu(t, *payload)
                elif kind == _FIX:
                    self._on_fix(t, *payload)
                else:
                    self._on_velocity(t, *payload)
            elif g is not None and g <= T:
                self._on_grid(g)
                self._next_grid = g + self.dt_ns
            else:
                break
        self._t_done = T if self._t_done is None else max(self._t_done, T)
        out = self._emit()
        self._forget(T)
        return out

    def _forget(self, T):
        """Bound the memory whatever is published (a silent GPS or rudder, no fix yet)."""
        keep = T - self.lag_ns - self.wait_ns - 2 * self.dt_ns - NS
        if self._grids:
            keep = min(keep, self._hist[self._grids[0] - self._hist_base][0] - 2 * self.dt_ns)
        for dq in (self._imu, self._imu_recv, self._fixes):
            while len(dq) > 2 and (dq[1][0] if isinstance(dq[1], tuple) else dq[1]) < keep:
                dq.popleft()
        while len(self._rudders) > 2 and self._rudders[1][0] < keep:
            self._rudders.popleft()
        if not self._grids and len(self._hist) > 1:
            self._hist_base += len(self._hist) - 1
            del self._hist[:-1]

    def _predict_to(self, t):
        """
        Advance the filter to ``t`` with the held input; the next history entry's F, g, Pp.

        F, g: the transition from the last history entry, the IMU steps since it composed (x(t) =
        F x + g); Pp: the predicted covariance at ``t``.
        """
        self._step_imu(t)
        F, g = self._acc if self._acc is not None else (np.eye(6), np.zeros(6))
        self._acc = None
        return F, g, self._kf.P.copy()

    def _step_imu(self, t):
        """
        Advance the filter to ``t`` (an IMU sample's stamp) without a history entry.

        An IMU sample changes only the held input, so the steps between two entries (fixes, GPS
        velocities, grid points) are composed into one transition (``_acc``): the RTS gain of a
        composed step is that of the steps in turn (no measurement between them), and the
        smoothed values at the entries are the same, for a fifth of the work per fix.
        """
        kf = self._kf
        dt = (t - self._t_kf) / NS
        if dt > 0:
            F, g = kf.predict(dt, *self._held)
            if self._acc is not None:
                A, b = self._acc
                F, g = F @ A, F @ b + g
            self._acc = (F, g)
        self._t_kf = t

    def _record(self, t, kind, F, g, Pp):
        """
        Append a history entry ``[t, kind, x, P, C, d]``.

        The previous entry's smoother gain C = P F^T Pp^-1 and offset d = x - C (F x + g)
        (Rauch-Tung-Striebel) are computed now, so that the backward pass is x_s = d + C x_s(next)
        per entry.
        """
        h = self._hist
        i_prev = len(h) + self._hist_base - 1
        if h and h[-1][4] is None and i_prev >= self._restart_at:
            prev = h[-1]
            C = np.linalg.solve(Pp, F @ prev[3]).T
            d = prev[2] - C @ (F @ prev[2] + g)
            prev[4], prev[5] = C, d
            # compose the maps from the last grid entry on: x_s(grid) = b + A x_s(this entry)
            if self._seg_start is not None:
                if i_prev == self._seg_start:
                    self._seg = (C, d)
                else:
                    A, b = self._seg
                    self._seg = (A @ C, b + A @ d)
        h.append([t, kind, self._kf.x.copy(), self._kf.P.copy(), None, None, None])
        if kind == _GRID:
            i_new = len(h) + self._hist_base - 1
            if (
                self._seg_start is not None
                and self._seg is not None
                and self._seg_start >= self._hist_base
            ):
                h[self._seg_start - self._hist_base][6] = self._seg
            self._seg_start, self._seg = i_new, None

    def _on_imu(self, t, yaw, wz, f_n, f_e):
        if not (math.isfinite(yaw) and math.isfinite(wz) and abs(wz) <= 10.0):
            self.rejected['imu: non-finite or absurd heading or rate'] += 1
            return
        if not (abs(f_n) <= MAX_ACCEL and abs(f_e) <= MAX_ACCEL):  # NaN (none), Inf, absurd
            if math.isfinite(f_n) and math.isfinite(f_e):
                self.rejected['imu: acceleration beyond 16 g (the sample used without it)'] += 1
            f_n = f_e = math.nan
        psi = math.pi / 2.0 - yaw
        if self._psi_prev is None:
            psi -= 2.0 * math.pi * round(psi / (2.0 * math.pi))
        else:
            psi = self._psi_prev + math.remainder(psi - self._psi_prev, 2.0 * math.pi)
        self._psi_prev = psi
        r = self._bias_corrected(t, psi, -wz)
        has_f = math.isfinite(f_n) and math.isfinite(f_e)
        if self.aided is None:
            self.aided = bool(self.s.use_accel) and has_f
        if self.aided:
            if has_f:
                self._f_prev = (f_n, f_e)
            f_n, f_e = self._f_prev
            c, sn = math.cos(psi), math.sin(psi)
            fx, fy = f_n * c + f_e * sn, -f_n * sn + f_e * c
        else:
            fx = fy = 0.0
        if self._kf is not None:
            self._step_imu(t)
        self._held = (psi, r, fx, fy)
        self._imu.append((t, psi, -wz, self.gyro_bias))  # raw r: corrected at publication

    def _bias_corrected(self, t, psi, r_raw):
        if not self.s.estimate_gyro_bias:
            return r_raw
        if self._gb is None:
            self._gb = GyroBiasKF(t, psi, r_raw, math.radians(self.s.gyro_bias_sigma_deg_s))
        else:
            jumps = self._gb.jumps
            self._gb.step(t, psi, r_raw)
            if self._gb.jumps > jumps:
                self.rejected[
                    'imu: heading jump beyond 6 sigma of its noise (taken as the new heading by '
                    'the gyro-bias filter)'
                ] += 1
        self.gyro_bias = self._gb.b
        return r_raw - self.gyro_bias

    def _on_fix(self, t, n, e, var):
        if self._held is None:  # no heading yet: the fix cannot be placed
            self.rejected['gps: before the first IMU sample'] += 1
            return
        s = self.s
        if self._last_fix is not None:
            tl, nl, el = self._last_fix
            if math.hypot(n - nl, e - el) > s.max_speed_mps * (t - tl) / NS + s.jump_tolerance_m:
                self.rejected['gps: impossible jump'] += 1
                run = self._run
                if (
                    run
                    and math.hypot(n - run[-1][1], e - run[-1][2])
                    <= s.max_speed_mps * (t - run[-1][0]) / NS + s.jump_tolerance_m
                ):
                    run.append((t, n, e))
                else:
                    self._run = [(t, n, e)]
                if len(self._run) < JUMP_REACQUIRE:
                    return
                self.rejected['gps: re-acquired after a jump'] += 1
                self._run = []
                self._last_fix = (t, n, e)
                self._fixes.append(t)
                self.gps_keep_ns.append(t)
                dn, de = antenna_offset_ned(self._held[0], s.gps_antenna_x_m, s.gps_antenna_y_m)
                F, g, Pp = self._predict_to(t)
                self._kf.x[0], self._kf.x[1] = n - dn, e - de
                self._kf.P[0:2, :] = 0.0
                self._kf.P[:, 0:2] = 0.0
                self._kf.P[0, 0] = self._kf.P[1, 1] = var
                self._record(t, _FIX, F, g, Pp)
                return
        self._run = []
        self._last_fix = (t, n, e)
        self._fixes.append(t)
        self.gps_keep_ns.append(t)
        dn, de = antenna_offset_ned(self._held[0], s.gps_antenna_x_m, s.gps_antenna_y_m)
        if self._kf is None:
            self._restart_at = self._hist_base + len(self._hist)
            self._seg_start = self._seg = None
            self._acc = None
            self._kf = BodyVelocityKF(
                n - dn,
                e - de,
                math.sqrt(var),
                s.accel_noise,
                s.accel_bias_walk,
                self.aided,
                s.no_accel_noise,
                s.accel_bias_sigma,
            )
            self._t_kf = t
            self._startup_end = t + self.startup_ns
            self._record(t, _FIX, np.eye(6), np.zeros(6), self._kf.P.copy())
            self._next_grid = -(-t // self.dt_ns) * self.dt_ns
            return
        F, g, Pp = self._predict_to(t)
        self.nis.append(self._kf.update(n - dn, e - de, var))
        self._record(t, _FIX, F, g, Pp)

    def _on_velocity(self, t, v_n, v_e, var_n, var_e):
        """
        Fuse a GPS velocity: ``z = R(psi) (u - r l_y, v + r l_x) + noise``.

        The antenna's velocity is the body origin's plus r x l (l = (l_x, l_y) the lever arm in
        FRD, Fossen 2011, Eq. 2.40 differentiated at constant l), so its known part R(psi) r x l
        (psi, r the held IMU input) is removed and the filter's u, v are measured through R(psi).
        Gated by :class:`VelocityGate` (chi-square, 2 dof): a rejection is counted.
        """
        if self._kf is None:  # the filter starts at the first fix
            self.rejected['gps_velocity: before the first fix'] += 1
            return
        s = self.s
        psi, r = self._held[0], self._held[1]
        dn, de = antenna_velocity_ned(psi, r, s.gps_antenna_x_m, s.gps_antenna_y_m)
        z_n, z_e = v_n - dn, v_e - de
        kf = self._kf
        before = (kf.x.copy(), kf.P.copy(), self._t_kf, self._acc)
        F, g, Pp = self._predict_to(t)
        fuse, reason = self._vel_gate.judge(kf.velocity_nis(z_n, z_e, var_n, var_e, psi))
        if reason is not None:  # a rejection, or the note of a forced fusion
            self.rejected[reason] += 1
        if not fuse:  # the filter as if the sample had not come
            kf.x, kf.P, self._t_kf, self._acc = before
            return
        self.vel_nis.append(kf.update_velocity(z_n, z_e, var_n, var_e, psi))
        self.vel_fused += 1
        self._record(t, _VEL, F, g, Pp)

    def _on_grid(self, t):
        F, g, Pp = self._predict_to(t)
        self._record(t, _GRID, F, g, Pp)
        self._grids.append(self._hist_base + len(self._hist) - 1)

    # -- output ---------------------------------------------------------------------------------

    def _emit(self):
        out = []
        T = self._t_done
        while self._grids and T is not None:
            j = self._grids[0]
            t = self._hist[j - self._hist_base][0]
            if T < t + self.lag_ns:
                break
            last_r = self.last['rudder']
            if (last_r is None or last_r < t) and T < t + max(self.lag_ns, self.wait_ns):
                break  # a rudder reading at or before t may still come
            self._grids.popleft()
            sample = self._sample(j, t, T)
            if sample is not None:
                out.append(sample)
            self._prune(t)
        self.published += len(out)
        return out

    def _smoothed(self, j, t_end):
        """
        Return the RTS estimate at history index ``j`` (absolute).

        It runs from the last entry stamped at or before ``t_end`` backwards: the data up to
        ``t_end`` exactly, however far the filter has run.
        """
        h = self._hist
        k = j - self._hist_base
        e = len(h) - 1
        while e > k and h[e][0] > t_end:
            e -= 1
        x_s = h[e][2]
        i = e
        while i > k and h[i][1] != _GRID:  # back to the last grid entry, entry by entry
            i -= 1
            x_s = h[i][5] + h[i][4] @ x_s  # x_s(i) = d_i + C_i x_s(i + 1)
        while i > k:  # then grid to grid, with the composed maps
            i -= 1
            while h[i][1] != _GRID:
                i -= 1
            A, b = h[i][6]
            x_s = b + A @ x_s
        return x_s, h[k][3]

    def _sample(self, j, t, T):
        s = self.s
        if self._startup_end is not None and t < self._startup_end:
            self.dropped[f'start-up: the first {s.startup_s:g} s of the filter'] += 1
            return None
        # validity, as offline: the gaps around t between good fixes, IMU samples; the rudder's age
        prev = nxt = None
        for tf in self._fixes:
            if tf <= t:
                prev = tf
            elif nxt is None:
                nxt = tf
        t_end = t + self.lag_ns
        if nxt is not None and nxt > t_end:
            nxt = None
        gap = ((nxt if nxt is not None else t_end) - prev) / NS if prev is not None else math.inf
        if gap > s.max_gps_gap_s:
            self.dropped[f'gap of more than {s.max_gps_gap_s:g} s between good GPS fixes'] += 1
            return None
        # (every stream is strictly increasing in stamp: _accept; searched by bisection)
        recv = self._imu_recv
        i = bisect.bisect_right(recv, t)
        ip = recv[i - 1] if i else None
        inx = recv[i] if i < len(recv) else None
        if ip == t:
            igap = 0.0
        else:
            igap = (inx - ip) / NS if ip is not None and inx is not None else math.inf
        if igap > s.max_imu_gap_s:
            self.dropped[f'gap of more than {s.max_imu_gap_s:g} s between IMU samples'] += 1
            return None
        i = bisect.bisect_right(self._rudders, t, key=_stamp)
        delta = self._rudders[i - 1] if i else None
        if delta is None or (t - delta[0]) / NS > s.max_rudder_age_s:
            self.dropped[f'rudder reading older than {s.max_rudder_age_s:g} s'] += 1
            return None
        # heading and yaw rate: window means
        imu = self._imu
        if self.centred:
            lo, hi = t - self.dt_ns // 2, t + self.dt_ns - self.dt_ns // 2
            a = bisect.bisect_left(imu, lo, key=_stamp)
            b = bisect.bisect_left(imu, hi, key=_stamp)
        else:
            a = bisect.bisect_left(imu, t - self.dt_ns, key=_stamp)
            b = bisect.bisect_right(imu, t, key=_stamp)
        win = [(p, r) for _, p, r, _ in islice(imu, a, b)]
        sigma_r = 0.0
        if win:
            psi = sum(p for p, _ in win) / len(win)
            r = sum(q for _, q in win) / len(win)
            if len(win) > 1:
                sigma_r = math.sqrt(sum((q - r) ** 2 for _, q in win) / (len(win) - 1) / len(win))
        else:  # no sample inside: interpolate (the gap test above bounds it)
            before = [(ti, p, q) for ti, p, q, _ in self._imu if ti <= t][-1]
            after = [(ti, p, q) for ti, p, q, _ in self._imu if ti > t][0]
            w = (t - before[0]) / (after[0] - before[0])
            psi = before[1] + w * (after[1] - before[1])
            r = before[2] + w * (after[2] - before[2])
        # the bias estimated from the samples up to t + lag exactly (however far the filter ran)
        i = bisect.bisect_right(imu, t_end, key=_stamp)
        r -= imu[i - 1][3] if i else 0.0
        if self.lag_ns > 0:
            x, P = self._smoothed(j, t_end)
        else:
            entry = self._hist[j - self._hist_base]
            x, P = entry[2], entry[3]
        vals = (float(x[2]), float(x[3]), float(r), float(psi), float(x[0]), float(x[1]), delta[1])
        if not all(math.isfinite(v) for v in vals) or not np.all(np.isfinite(P)):
            self.dropped['non-finite estimate (filter restarted at the next fix)'] += 1
            self._kf = None
            self._grids.clear()
            self._next_grid = None
            self._last_fix = None
            return None
        return LiveSample(
            t,
            *vals,
            sigma_u=math.sqrt(max(P[2, 2], 0.0)),
            sigma_v=math.sqrt(max(P[3, 3], 0.0)),
            sigma_r=sigma_r,
        )

    def _prune(self, t_emitted):
        """Forget what no later grid point needs."""
        keep_from = self._grids[0] if self._grids else self._hist_base + len(self._hist) - 1
        cut = keep_from - self._hist_base
        if cut > 0:
            del self._hist[:cut]
            self._hist_base += cut

    def diagnostics(self) -> dict:
        """
        Return the counts and innovation statistics.

        The statistics are the mean NIS of the recent fixes: 2 when consistent.
        """
        nis = list(self.nis)
        return {
            'published': self.published,
            'pending': len(self._pending),
            'rejected': dict(self.rejected),
            'dropped': dict(self.dropped),
            'nis_mean': float(np.mean(nis)) if nis else float('nan'),
            'nis_above_13.8': int(sum(1 for x in nis if x > 13.8)),
            'nis_n': len(nis),
            'gyro_bias_deg_s': math.degrees(self.gyro_bias),
            'velocity_fused': self.vel_fused,
            'velocity_nis_mean': float(np.mean(self.vel_nis)) if self.vel_nis else float('nan'),
            'aided': bool(self.aided),
            'initialised': self._kf is not None,
        }


def live_estimate(log: SensorLog) -> ExtractResult:
    """
    Return the live estimate over a whole log (what the estimator node publishes from it).

    The samples are fed in stamp order; the result does not depend on the order (see the module
    doc) as long as no stream is later than ``max_wait_s``.
    """
    s = log.settings
    est = LiveEstimator(s)
    ev = (
        [(int(t), 0, i) for i, t in enumerate(log.imu_t)]
        + [(int(t), 1, i) for i, t in enumerate(log.gps_t)]
        + [(int(t), 2, i) for i, t in enumerate(log.rudder_t)]
    )
    if s.gps_velocity_topic and log.vel_t is not None:
        ev += [(int(t), 3, i) for i, t in enumerate(log.vel_t)]
    ev.sort()
    out: List[LiveSample] = []
    gv = log.gps_var
    for t, kind, i in ev:
        if kind == 0:
            out += est.imu(t, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])
        elif kind == 1:
            out += est.gps(
                t, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i], None if gv is None else gv[i]
            )
        elif kind == 2:
            out += est.rudder(t, log.rudder[i])
        else:
            out += est.gps_velocity(
                t, log.vel_n[i], log.vel_e[i], log.vel_var_n[i], log.vel_var_e[i]
            )
    if len(out) < 2:
        raise BagReadError(
            f'{log.path}: the live estimate published fewer than 2 states '
            f'(dropped: {dict(est.dropped)}; rejected: {dict(est.rejected)})'
        )
    t_origin = (int(log.start_ns) // NS) * NS
    g = np.array([o.t_ns for o in out], dtype=np.int64)
    a = np.array([[o.u, o.v, o.r, o.psi, o.x, o.y, o.delta] for o in out])
    traj = Trajectory(
        t=(g - t_origin) / NS,
        u=a[:, 0],
        v=a[:, 1],
        r=a[:, 2],
        psi=a[:, 3],
        x=a[:, 4],
        y=a[:, 5],
        delta=a[:, 6],
        source=log.path,
    )
    rejected = Counter(log.rejected)
    rejected.update(est.rejected)
    return ExtractResult(
        traj=traj,
        grid_ns=g,
        t_origin_ns=t_origin,
        origin=est.origin,
        rejected=rejected,
        dropped=Counter(est.dropped),
        counts=Counter(log.counts),
        causal=True,
        gyro_bias=est.gyro_bias,
        aided=bool(est.aided),
        gps_keep_ns=np.array(est.gps_keep_ns, dtype=np.int64),
        velocity_fused=est.vel_fused,
    )
