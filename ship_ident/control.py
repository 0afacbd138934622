"""
Heading control (no ROS): Nomoto PID autopilot, model-predictive controller, closed-loop runs.

Conventions are the core's (Fossen NED/FRD): heading psi clockwise from North (rad), r + to
starboard, rudder delta + turns the ship to starboard.

Nomoto model and PID tuning
---------------------------
:func:`fit_nomoto` identifies the first-order Nomoto model (Nomoto, Taguchi, Honda & Hirano 1957;
Fossen 2011 §7.2, Eq. 7.53)::

    T r_dot + r = K (delta - delta_0)

by least squares on a simulated ±5° rudder step of the ship (the actual, servo-limited rudder as
input; delta_0 is the rudder that keeps a straight course, from the single-screw bias terms of
the Mariner). :class:`PIDAutopilot` is the PID heading autopilot of Fossen (2011) §15.3.1
("PID pole placement" for the Nomoto model)::

    delta = delta_0 - Kp e - Kd r - Ki int(e) dt,    e = ssa(psi - psi_d)

with the closed loop of the PD part ``T psi'' + (1 + K Kd) psi' + K Kp psi = ...`` placed at the
natural frequency wn and damping zeta (Fossen 2011 Eq. 15.47-15.49)::

    Kp = T wn^2 / K,   Kd = (2 zeta wn T - 1) / K,   Ki = wn Kp / 10.

Design choice (ours, written down): zeta = 0.9 and wn such that the proportional part alone puts
the rudder at its limit at a heading error of ``saturation_error_deg`` = 20°, i.e.
Kp = delta_max / 20°, wn = sqrt(K Kp / T). The integral is frozen while the rudder command is
saturated (conditional integration, an anti-windup rule; Fossen 2011 §15.3.1) and only integrates
within ±``integral_band_deg`` of the setpoint.

Model-predictive control
------------------------
:class:`HeadingMPC` plans a rudder-command sequence over a horizon through any predictor with the
:class:`~ship_ident.learning.base.Method` interface (``predict`` of [u, v, r, delta] -> next
[u, v, r] at the model's dt), rolled out step after step from its own predictions; heading by
Eq. 2 of Zhu et al. (2023), ``psi(k+1) = psi(k) + r_k dt`` (as the predictor node's predicted
path). The command sequence is piecewise constant over ``blocks`` intervals (move blocking; the
first interval is one control period, the others split the rest of the horizon equally) and goes
through a model of the ship's rudder servo (:class:`RudderServo`: angle limit, rate limit, time
constant) to the rudder the predictor sees, so angle and rate limits hold by construction. Cost
(per second of horizon, heading error in rad)::

    J = sum_k dt [ e_k^2 + w_r (r_k t_r)^2 + w_d delta_dot_k^2 t_r^2 ] + w_c sum_j (c_j - c_j-1)^2
        + terminal: w_T (e_H^2 + (r_H t_r)^2) t_r

with e_k the wrapped heading error, t_r the ship's yaw time scale (L/U). It is a sum of
squares, minimised by ``scipy.optimize.least_squares`` (trust-region reflective, bounds = the
rudder limit, at most ``max_iter`` evaluations) with the Jacobian by forward differences computed
in one batched rollout (all perturbed sequences advance together through ``predict`` on an
(N, 4) batch), warm-started from the previous plan shifted by a control period.
Each solve's wall time is measured (:attr:`HeadingMPC.solve_times`).

Offset-free MPC (``disturbance_gain`` > 0, the default): an identified model is biased somewhere
(a zigzag-trained model predicts too little yaw for a rudder held off zero), and an MPC with a
biased model settles off the setpoint. As in offset-free MPC with an integrating disturbance model
(Pannocchia & Rawlings 2003, AIChE J. 49(2); Maeder, Borrelli & Morari 2009, Automatica 45(10)),
the plan's rollout adds a constant disturbance ``d`` to every predicted [u, v, r] step, estimated
at each solve from the last control period: the measured state against the model's prediction
of it from the previous solve's state with the command then sent (through the servo model),
``d <- d + disturbance_gain * (s_measured - s_predicted) / n`` with ``n`` the period's model
steps. The true model keeps ``d`` near 0; an update is skipped after a gap (more than 4 periods)
or a non-finite error.

:class:`TrueModelPredictor` wraps a simulator ship model as such a predictor (RK4 with the ship's
sub-step over one dt, rudder held): MPC on the true model, through the same interface.

Closed-loop runs
----------------
:func:`heading_change` steers the simulator (:class:`ship_ident.maneuvers.ManeuverRun` with
``maneuver='external'``) through a heading change and measures it with :func:`step_metrics`;
:func:`model_heading_change` runs the same controller on a predictor instead of the simulator
(the identified model used as a simulator of the closed loop).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import numpy as np

from ship_ident.dynamics import make_ship
from ship_ident.dynamics.integrator import rk4_step
from ship_ident.errors import ShipIdentError


class ControlError(ShipIdentError):
    """Bad controller arguments or a predictor the controller cannot use."""


def ssa(angle):
    """Smallest signed angle: ``angle`` wrapped to [-pi, pi) (Fossen 2011 §2.2, ssa)."""
    return (np.asarray(angle) + math.pi) % (2.0 * math.pi) - math.pi


# ------------------------------------------------------------------------------------ servo
@dataclass(frozen=True)
class RudderServo:
    """
    The rudder machine: |delta| <= max_angle, |delta_dot| <= max_rate, first-order lag T.

    ``delta_dot = sat((c - delta) / time_constant)`` with the command c saturated at ``max_angle``
    (the servo of MSS ``mariner.m``: T = 1 s; the USV's: T = 0.2 s).
    """

    max_angle: float  # rad
    max_rate: float  # rad/s
    time_constant: float  # s

    @classmethod
    def of_ship(cls, ship: str) -> 'RudderServo':
        m = make_ship(ship)
        return cls(
            float(m.max_rudder),
            float(m.max_rudder_rate),
            float(getattr(m, 'rudder_time_constant', 1.0)),
        )

    def step(self, delta, command, dt: float):
        """Rudder after ``dt`` s (explicit Euler of the servo; exact while rate-limited)."""
        c = np.clip(command, -self.max_angle, self.max_angle)
        rate = np.clip((c - delta) / self.time_constant, -self.max_rate, self.max_rate)
        step = rate * dt
        # never step past the command (a time constant shorter than dt)
        step = np.where(np.abs(step) > np.abs(c - delta), c - delta, step)
        return delta + step


# ----------------------------------------------------------------------------- Nomoto model
@dataclass(frozen=True)
class Nomoto:
    """First-order Nomoto model ``T r_dot + r = K (delta - delta_0)``."""

    K: float  # 1/s
    T: float  # s
    delta_0: float  # rad, rudder for a straight course


@functools.lru_cache(maxsize=8)
def fit_nomoto(ship: str, step_deg: float = 5.0, duration_s: Optional[float] = None) -> Nomoto:
    """
    K, T, delta_0 of ``ship``'s simulator from ±``step_deg`` rudder steps (least squares).

    Each step starts straight ahead at the design speed; r(t) is simulated and the Nomoto model,
    driven by the same actual rudder delta(t), is fitted to both responses together
    (``scipy.optimize.least_squares`` on K, T, delta_0). ``duration_s`` defaults to 8 L/U.
    """
    from scipy.optimize import least_squares
    from ship_ident.maneuvers import ManeuverRun

    model = make_ship(ship)
    dur = duration_s or 8.0 * model.length / model.design_speed
    rate = 10.0 if ship == 'mariner' else 50.0
    runs = []
    for sign in (1.0, -1.0):
        run = ManeuverRun(ship, 'turning', sign * step_deg, rate_hz=rate)
        rows = np.array([run.step()[:8] for _ in range(int(dur * rate) + 1)])
        runs.append((rows[:, 0], rows[:, 3], rows[:, 7]))
    dt = 1.0 / rate

    def simulate(p, delta):
        K, T, d0 = p
        r = np.zeros_like(delta)
        a = math.exp(-dt / T)
        for k in range(len(delta) - 1):  # exact discretisation with delta held over dt
            r[k + 1] = a * r[k] + (1.0 - a) * K * (delta[k] - d0)
        return r

    def residual(p):
        return np.concatenate([simulate(p, d) - r for (_, r, d) in runs])

    T0 = model.length / model.design_speed
    sol = least_squares(residual, x0=[0.1, T0, 0.0], bounds=([1e-4, 0.05, -0.2], [10.0, 1e4, 0.2]))
    K, T, d0 = (float(v) for v in sol.x)
    return Nomoto(K, T, d0)


# ------------------------------------------------------------------------------------- PID
@dataclass
class PIDGains:
    Kp: float  # rad of rudder per rad of heading error
    Kd: float  # s
    Ki: float  # 1/s
    wn: float  # rad/s
    zeta: float

    @classmethod
    def pole_placement(cls, nomoto: Nomoto, wn: float, zeta: float = 0.9) -> 'PIDGains':
        """Fossen (2011) Eq. 15.47-15.49 for the first-order Nomoto model."""
        if not (wn > 0 and zeta > 0):
            raise ControlError(f'wn and zeta must be positive, got {wn!r}, {zeta!r}')
        K, T = nomoto.K, nomoto.T
        kp = T * wn * wn / K
        kd = (2.0 * zeta * wn * T - 1.0) / K
        if kd < 0.0:
            kd = 0.0
        return cls(kp, kd, wn * kp / 10.0, wn, zeta)

    @classmethod
    def for_ship(
        cls,
        ship: str,
        nomoto: Optional[Nomoto] = None,
        zeta: float = 0.9,
        saturation_error_deg: float = 20.0,
    ) -> 'PIDGains':
        """Design the gains by the module docstring's rule: Kp = delta_max / saturation_error."""
        nomoto = nomoto or fit_nomoto(ship)
        kp = make_ship(ship).max_rudder / math.radians(saturation_error_deg)
        wn = math.sqrt(nomoto.K * kp / nomoto.T)
        return cls.pole_placement(nomoto, wn, zeta)


class PIDAutopilot:
    """PID heading autopilot (Fossen 2011 §15.3.1): ``command(t, psi, r, psi_d)`` -> rudder."""

    name = 'pd'

    def __init__(
        self,
        gains: PIDGains,
        max_rudder: float,
        delta_0: float = 0.0,
        integral_band_deg: float = 5.0,
    ):
        self.gains = gains
        self.max_rudder = float(max_rudder)
        self.delta_0 = float(delta_0)
        self.band = math.radians(integral_band_deg)
        self.integral = 0.0
        self._t = None
        self.solve_times: List[float] = []

    @classmethod
    def for_ship(cls, ship: str, **kwargs) -> 'PIDAutopilot':
        nomoto = fit_nomoto(ship)
        return cls(
            PIDGains.for_ship(ship, nomoto, **kwargs), make_ship(ship).max_rudder, nomoto.delta_0
        )

    def reset(self) -> None:
        self.integral = 0.0
        self._t = None

    def command(self, t: float, psi: float, r: float, psi_d: float, state=None) -> float:
        t0 = time.perf_counter()
        g = self.gains
        e = float(ssa(psi - psi_d))
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        raw = self.delta_0 - g.Kp * e - g.Kd * r - g.Ki * self.integral
        saturated = abs(raw) >= self.max_rudder
        if abs(e) < self.band and not saturated:
            self.integral += e * dt
        out = self.delta_0 - g.Kp * e - g.Kd * r - g.Ki * self.integral
        out = max(-self.max_rudder, min(self.max_rudder, out))
        self.solve_times.append(time.perf_counter() - t0)
        return out


# ------------------------------------------------------------------------- true-model predictor
class TrueModelPredictor:
    """
    Wrap a simulator ship model behind the Method interface.

    ``predict([u, v, r, delta])`` -> the [u, v, r] after ``dt`` s (RK4, rudder held at delta).

    ``max_step`` defaults to ``dt`` (one RK4 step per prediction, for speed; its difference from
    the simulator's sub-stepped integration is checked by test/test_control.py); pass the ship's
    ``max_step`` for the simulator's own integration.
    """

    name = 'true-model'
    context_length = 1
    ready = True

    def __init__(self, ship: str, dt: float, max_step: Optional[float] = None):
        self.model = make_ship(ship)
        self.dt = float(dt)
        step = float(max_step) if max_step else self.dt
        n = max(1, int(math.ceil(self.dt / step - 1e-9)))
        self._n, self._h = n, self.dt / n
        self._f = self.model.rates

    def predict(self, s):
        s = np.asarray(s, dtype=float)
        single = s.ndim == 1
        rows = s.reshape(-1, 4)
        out = np.empty((rows.shape[0], 3))
        f, h = self._f, self._h
        for i, (u, v, r, d) in enumerate(rows):
            d = max(-self.model.max_rudder, min(self.model.max_rudder, d))
            x = (u, v, r, 0.0, 0.0, 0.0, d)
            for _ in range(self._n):
                x = rk4_step(f, x, d, h)  # command = rudder: the servo holds it (delta_dot = 0)
            out[i] = x[:3]
        return out[0] if single else out


# ------------------------------------------------------------------------------------- MPC
@dataclass
class MPCConfig:
    horizon_s: float = 30.0  # s
    control_period_s: float = 2.0  # s (a multiple of the model's dt)
    blocks: int = 5  # piecewise-constant command intervals over the horizon
    w_r: float = 0.5  # yaw-rate weight (r t_r)^2
    w_rate: float = 0.05  # rudder-rate weight (delta_dot t_r)^2
    w_change: float = 0.01  # command-change weight per block (rad^2)
    w_terminal: float = 5.0  # terminal heading-error and yaw-rate weight
    max_iter: int = 6  # residual evaluations per solve (least_squares max_nfev)
    fd_step: float = 1e-3  # rad, forward-difference step of the gradient
    disturbance_gain: float = 0.5  # offset-free MPC: integrating disturbance estimate (0 = off)

    @classmethod
    def for_ship(cls, ship: str, **kw) -> 'MPCConfig':
        """Horizon and control period from the yaw time scale L/U (Mariner 21 s, USV 3 s)."""
        m = make_ship(ship)
        tl = m.length / m.design_speed
        base = dict(horizon_s=round(1.5 * tl, 1), control_period_s=2.0 if tl > 10 else 0.2)
        base.update(kw)
        return cls(**base)


class HeadingMPC:
    """Heading MPC through a predictor's multi-step prediction (see the module docstring)."""

    name = 'mpc'

    def __init__(
        self, predictor, dt: float, servo: RudderServo, config: MPCConfig, yaw_time_scale: float
    ):
        if int(getattr(predictor, 'context_length', 1) or 1) != 1:
            raise ControlError(
                'the MPC needs a one-step model (context_length 1); '
                f'{getattr(predictor, "name", "this model")} takes a window'
            )
        if not getattr(predictor, 'ready', True):
            raise ControlError('the model cannot predict yet (not trained)')
        if not (dt > 0 and math.isfinite(dt)):
            raise ControlError(f'model dt must be positive, got {dt!r}')
        self.predictor = predictor
        self.dt = float(dt)
        self.servo = servo
        self.config = c = config
        self.tr = float(yaw_time_scale)
        self.H = max(2, int(round(c.horizon_s / self.dt)))
        first = max(1, int(round(c.control_period_s / self.dt)))
        if c.blocks < 1:
            raise ControlError(f'blocks must be >= 1, got {c.blocks}')
        rest = self.H - first
        nb = max(1, min(c.blocks, 1 + rest)) if rest > 0 else 1
        edges = [0, first] + [first + int(round(rest * j / (nb - 1))) for j in range(1, nb)]
        edges = sorted(set(min(e, self.H) for e in edges))
        self.block_of_step = np.searchsorted(
            np.asarray(edges[1:]), np.arange(self.H), side='right'
        )
        self.n_blocks = len(edges) - 1
        self.period_steps = first
        self._plan: Optional[np.ndarray] = None
        self.solve_times: List[float] = []
        self.n_evaluations: List[int] = []
        self.disturbance = np.zeros(3)  # d per model step, [u, v, r] (core units)
        self._previous = None  # (t, state, command) of the last solve

    def reset(self) -> None:
        self._plan = None
        self.disturbance = np.zeros(3)
        self._previous = None

    def _advance(self, s: np.ndarray, cmds: np.ndarray) -> np.ndarray:
        """
        Return the next states (N, 4) of states ``s`` (N, 4) under the rudder commands ``cmds``.

        The model's prediction plus the disturbance estimate, the rudder through the servo model.
        """
        d_new = self.servo.step(s[:, 3], cmds, self.dt)
        nxt = np.asarray(self.predictor.predict(s), dtype=float).reshape(s.shape[0], 3)
        return np.column_stack([nxt + self.disturbance, d_new])

    def _rollout_held(self, s0, command: float, steps: int) -> np.ndarray:
        """State [u, v, r, delta] after ``steps`` model steps from ``s0`` with ``command`` held."""
        s = np.asarray(s0, dtype=float).reshape(1, 4)
        cmd = np.array([command])
        for _ in range(steps):
            s = self._advance(s, cmd)
        return s[0]

    def _update_disturbance(self, t: float, s0: np.ndarray) -> None:
        """Offset-free MPC: move ``disturbance`` by the last period's prediction error."""
        gain = self.config.disturbance_gain
        prev, self._previous = self._previous, None
        if gain <= 0 or prev is None:
            return
        t_prev, s_prev, cmd_prev = prev
        n = int(round((t - t_prev) / self.dt))
        if n < 1 or n > 4 * self.period_steps:
            return  # a gap: the estimate keeps its value
        err = s0[:3] - self._rollout_held(s_prev, cmd_prev, n)[:3]
        if np.all(np.isfinite(err)):
            self.disturbance = self.disturbance + gain * err / n

    def residuals(self, s0, psi0: float, psi_d: float, plans: np.ndarray) -> np.ndarray:
        """
        Return the weighted residuals of the command plans (N, blocks), shape (N, M).

        The plans start from state s0 [u, v, r, delta] and heading psi0; the cost of a plan is
        the sum of squares of its row.
        """
        c, dt, tr = self.config, self.dt, self.tr
        n = plans.shape[0]
        s = np.repeat(np.asarray(s0, dtype=float).reshape(1, 4), n, axis=0)
        psi = np.full(n, float(psi0))
        H = self.H
        out = np.empty((n, 3 * H + 2 + self.n_blocks))
        we, wr, wd = math.sqrt(dt), math.sqrt(dt * c.w_r) * tr, math.sqrt(dt * c.w_rate) * tr
        cmds = plans[:, self.block_of_step]
        for k in range(H):
            nxt = self._advance(s, cmds[:, k])
            psi = psi + s[:, 2] * dt
            out[:, 3 * k] = we * ssa(psi - psi_d)
            out[:, 3 * k + 1] = wr * nxt[:, 2]
            out[:, 3 * k + 2] = (wd / dt) * (nxt[:, 3] - s[:, 3])
            s = nxt
        wt = math.sqrt(c.w_terminal * tr)
        out[:, 3 * H] = wt * ssa(psi - psi_d)
        out[:, 3 * H + 1] = wt * tr * s[:, 2]
        prev = np.concatenate([np.full((n, 1), self._last_command), plans], axis=1)
        out[:, 3 * H + 2:] = math.sqrt(c.w_change) * np.diff(prev, axis=1)
        out[~np.isfinite(out)] = 1e6
        return out

    def cost(self, s0, psi0: float, psi_d: float, plans: np.ndarray) -> np.ndarray:
        """Costs (N,) of the command plans (N, blocks)."""
        return np.sum(self.residuals(s0, psi0, psi_d, plans) ** 2, axis=1)

    def command(self, t: float, psi: float, r: float, psi_d: float, state=None) -> float:
        """
        Solve and return the first command, in rad.

        ``state`` is [u, v, r, delta] (core units).
        """
        from scipy.optimize import least_squares

        t0 = time.perf_counter()
        c = self.config
        s0 = np.asarray(state, dtype=float).reshape(4)
        self._update_disturbance(float(t), s0)
        self._last_command = float(s0[3]) if self._plan is None else float(self._plan[0])
        nb = self.n_blocks
        bound = self.servo.max_angle
        if self._plan is None:
            x0 = np.full(nb, float(np.clip(s0[3], -bound, bound)))
        else:  # shift the previous plan by one control period (its block 0)
            x0 = np.concatenate([self._plan[1:], self._plan[-1:]])[:nb]
        x0 = np.clip(x0, -bound + 1e-9, bound - 1e-9)
        h = c.fd_step
        cache = {}
        evals = [0]

        def fun(x):
            evals[0] += 1
            res = self.residuals(s0, psi, psi_d, x.reshape(1, -1))[0]
            cache[x.tobytes()] = res
            return res

        def jac(x):
            base = cache.get(x.tobytes())
            if base is None:
                base = fun(x)
            # step inward at the bounds so that every perturbed plan is feasible
            steps = np.where(x + h > bound, -h, h)
            evals[0] += 1
            pert = self.residuals(s0, psi, psi_d, x + np.diag(steps))
            return ((pert - base) / steps[:, None]).T

        res = least_squares(
            fun,
            x0,
            jac=jac,
            bounds=(-bound, bound),
            method='trf',
            max_nfev=c.max_iter,
            x_scale=bound,
        )
        plan = np.clip(res.x, -bound, bound)
        self._plan = plan
        self._previous = (float(t), s0.copy(), float(plan[0]))
        self.solve_times.append(time.perf_counter() - t0)
        self.n_evaluations.append(evals[0])
        return float(plan[0])


def make_mpc(ship: str, predictor, dt: float, **config) -> HeadingMPC:
    """Build a :class:`HeadingMPC` with the ship's servo, yaw time scale and default horizon."""
    m = make_ship(ship)
    return HeadingMPC(
        predictor,
        dt,
        RudderServo.of_ship(ship),
        MPCConfig.for_ship(ship, **config),
        m.length / m.design_speed,
    )


# ------------------------------------------------------------------------------ measurements
@dataclass
class StepResult:
    t: np.ndarray  # s, from the setpoint change
    psi: np.ndarray  # rad
    delta: np.ndarray  # rad (actual rudder)
    command: np.ndarray  # rad
    psi_d: float  # rad
    change_deg: float
    metrics: Dict[str, float] = field(default_factory=dict)


def step_metrics(
    t,
    psi,
    delta,
    psi0: float,
    psi_d: float,
    band_deg: float = 1.0,
    steady_window_s: Optional[float] = None,
) -> Dict[str, float]:
    """
    Return the step-response metrics of a heading change.

    Overshoot (deg, past the setpoint in the direction of the change), settling time (s, to
    stay within ±band_deg), steady error (deg, mean |error| over the last ``steady_window_s``,
    default the last 10 % of the run), rudder travel ∫|delta_dot| dt (deg).
    """
    t = np.asarray(t, dtype=float)
    e = np.degrees(ssa(np.asarray(psi, dtype=float) - psi_d))
    sign = 1.0 if ssa(psi_d - psi0) >= 0 else -1.0
    overshoot = max(0.0, float(np.max(sign * e)))
    outside = np.flatnonzero(np.abs(e) > band_deg)
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == e.size - 1:
        settle = math.inf
    else:
        settle = float(t[outside[-1] + 1] - t[0])
    win = steady_window_s if steady_window_s is not None else 0.1 * (t[-1] - t[0])
    tail = t >= t[-1] - win
    return {
        'overshoot_deg': overshoot,
        'settling_s': settle,
        'steady_error_deg': float(np.mean(np.abs(e[tail]))),
        'rudder_travel_deg': float(np.degrees(np.sum(np.abs(np.diff(delta))))),
    }


def _solve_percentiles(times) -> Dict[str, float]:
    a = np.asarray(times, dtype=float)
    if a.size == 0:
        return {'solve_p50_ms': math.nan, 'solve_p99_ms': math.nan, 'solves': 0}
    return {
        'solve_p50_ms': float(np.percentile(a, 50) * 1e3),
        'solve_p99_ms': float(np.percentile(a, 99) * 1e3),
        'solves': int(a.size),
    }


def heading_change(
    ship: str,
    controller,
    change_deg: float,
    duration_s: float,
    rate_hz: float = 10.0,
    control_period_s: Optional[float] = None,
    run=None,
    hold_s: float = 0.0,
) -> StepResult:
    """
    Steer the simulator through a heading change of ``change_deg`` (+ to starboard).

    ``run`` continues an existing external :class:`~ship_ident.maneuvers.ManeuverRun` (its last
    sample is the start); otherwise a new one starts straight ahead. The controller is asked for a
    command every ``control_period_s`` (default: every sample) with the true state; it is applied
    at once (the simulator holds it). ``hold_s`` seconds of holding the initial heading first.
    """
    from ship_ident.maneuvers import ManeuverRun

    if run is None:
        run = ManeuverRun(ship, 'external', rate_hz=rate_hz)
        sample = run.step()
    else:
        sample = run.last_sample
    dt = run.dt
    every = max(1, int(round((control_period_s or dt) / dt)))
    psi_start = sample.psi
    controller.solve_times.clear()
    rows = []
    cmd = 0.0
    n_hold = int(round(hold_s / dt))
    n = n_hold + int(round(duration_s / dt)) + 1
    psi_d = psi_start
    for k in range(n):
        if k == n_hold:
            psi_d = psi_start + math.radians(change_deg)
            psi0 = sample.psi
        if k % every == 0 or k == n_hold:
            state = (sample.u, sample.v, sample.r, sample.delta)
            cmd = controller.command(sample.t, sample.psi, sample.r, psi_d, state)
            cmd = float(np.clip(cmd, -run.model.max_rudder, run.model.max_rudder))
            run.set_command(cmd)
        if k >= n_hold:
            rows.append((sample.t, sample.psi, sample.delta, cmd))
        sample = run.step()
    run.last_sample = sample
    a = np.asarray(rows)
    res = StepResult(a[:, 0] - a[0, 0], a[:, 1], a[:, 2], a[:, 3], psi_d, change_deg)
    res.metrics = step_metrics(res.t, res.psi, res.delta, psi0, psi_d)
    res.metrics.update(
        _solve_percentiles(controller.solve_times[1:] if n_hold else controller.solve_times)
    )
    return res


def model_heading_change(
    ship: str,
    predictor,
    dt: float,
    controller,
    change_deg: float,
    duration_s: float,
    control_period_s: Optional[float] = None,
) -> StepResult:
    """
    Run the same heading change with ``predictor`` (an identified model) as the ship.

    The state comes from the model's own multi-step prediction, the heading from Eq. 2, the
    rudder through the ship's servo model.
    """
    m = make_ship(ship)
    servo = RudderServo.of_ship(ship)
    every = max(1, int(round((control_period_s or dt) / dt)))
    s = np.array([m.design_speed, 0.0, 0.0, 0.0])
    psi = 0.0
    psi_d = math.radians(change_deg)
    rows = []
    cmd = 0.0
    for k in range(int(round(duration_s / dt)) + 1):
        t = k * dt
        if k % every == 0:
            cmd = float(
                np.clip(
                    controller.command(t, psi, s[2], psi_d, s.copy()),
                    -servo.max_angle,
                    servo.max_angle,
                )
            )
        rows.append((t, psi, s[3], cmd))
        nxt = np.asarray(predictor.predict(s), dtype=float).reshape(3)
        d_new = float(servo.step(s[3], cmd, dt))
        psi = psi + s[2] * dt
        s = np.array([nxt[0], nxt[1], nxt[2], d_new])
        if not np.all(np.isfinite(s)):
            raise ControlError(f'the model diverged at t = {t:.1f} s')
    a = np.asarray(rows)
    res = StepResult(a[:, 0], a[:, 1], a[:, 2], a[:, 3], psi_d, change_deg)
    res.metrics = step_metrics(res.t, res.psi, res.delta, 0.0, psi_d)
    return res


# ------------------------------------------------------------------------ autopilot (node core)
AUTOPILOT_REJECTIONS = (
    'state_nonfinite',
    'heading_nonfinite',
    'rudder_nonfinite',
    'setpoint_nonfinite',
    'stale_state',
    'command_error',
)


class Autopilot:
    """
    What the ``autopilot`` node does between its topics (no ROS).

    Inputs (core units): :meth:`on_state` (t, u, v, r), :meth:`on_heading` (t, psi),
    :meth:`on_rudder` (the actual rudder), :meth:`set_setpoint` (psi_d; the latest call wins,
    whether it came from the parameter or the topic). :meth:`step` returns the rudder command when
    a control period has passed since the last one (on the state stamps' clock) and a heading no
    older than ``max_heading_age_s`` is known, else None. Bad inputs are counted by reason
    (:attr:`counts`) and ignored.
    """

    def __init__(
        self,
        controller,
        max_rudder: float,
        control_period_s: float = 0.0,
        max_heading_age_s: float = 1.0,
        setpoint: Optional[float] = None,
    ):
        self.controller = controller
        self.max_rudder = float(max_rudder)
        self.period = float(control_period_s)
        self.max_heading_age = float(max_heading_age_s)
        self.setpoint = setpoint
        self.counts = dict.fromkeys(AUTOPILOT_REJECTIONS, 0)
        self.state = None  # (t, u, v, r)
        self.heading = None  # (t, psi)
        self.rudder = 0.0
        self._last_t = None
        self.n_commands = 0
        self.last_command = None

    def set_controller(self, controller) -> None:
        """Swap the controller (a reloaded model); the next state gets a command at once."""
        self.controller = controller
        self._last_t = None

    def set_setpoint(self, psi_d: float) -> bool:
        if not math.isfinite(psi_d):
            self.counts['setpoint_nonfinite'] += 1
            return False
        self.setpoint = float(psi_d)
        return True

    def on_rudder(self, delta: float) -> None:
        if not math.isfinite(delta):
            self.counts['rudder_nonfinite'] += 1
            return
        self.rudder = float(delta)

    def on_heading(self, t: float, psi: float) -> None:
        if not (math.isfinite(t) and math.isfinite(psi)):
            self.counts['heading_nonfinite'] += 1
            return
        self.heading = (float(t), float(psi))

    def on_state(self, t: float, u: float, v: float, r: float) -> Optional[float]:
        """Take a state; returns the command to publish now, or None."""
        if not all(math.isfinite(x) for x in (t, u, v, r)):
            self.counts['state_nonfinite'] += 1
            return None
        self.state = (float(t), float(u), float(v), float(r))
        return self.step()

    def step(self) -> Optional[float]:
        if self.state is None or self.heading is None or self.setpoint is None:
            return None
        t, u, v, r = self.state
        if self._last_t is not None and t - self._last_t < self.period - 1e-6:
            return None
        th, psi = self.heading
        if abs(t - th) > self.max_heading_age:
            self.counts['stale_state'] += 1
            return None
        psi = psi + r * (t - th)  # heading at the state's stamp (Eq. 2)
        try:
            cmd = float(self.controller.command(t, psi, r, self.setpoint, (u, v, r, self.rudder)))
        except (ShipIdentError, ValueError, ArithmeticError):
            self.counts['command_error'] += 1
            return None
        if not math.isfinite(cmd):
            self.counts['command_error'] += 1
            return None
        self._last_t = t
        self.n_commands += 1
        self.last_command = max(-self.max_rudder, min(self.max_rudder, cmd))
        return self.last_command
