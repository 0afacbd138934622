"""
Test ship_ident.control.

Nomoto fit, PID pole placement, the true-model predictor, MPC, the autopilot core; short
closed-loop runs on the simulator core.
"""

import math

import numpy as np
import pytest

from ship_ident import control as C
from ship_ident.maneuvers import ManeuverRun


def test_nomoto_fit_and_pole_placement():
    n = C.fit_nomoto('mariner')
    assert 0.01 < n.K < 1.0 and 5.0 < n.T < 200.0
    g = C.PIDGains.pole_placement(n, wn=0.05, zeta=0.8)
    # the PD closed loop T s^2 + (1 + K Kd) s + K Kp has the placed poles
    poles = np.roots([n.T, 1.0 + n.K * g.Kd, n.K * g.Kp])
    assert np.allclose(np.abs(poles), 0.05) and np.allclose(-poles.real / 0.05, 0.8)
    assert g.Ki == pytest.approx(0.05 * g.Kp / 10.0)


def test_true_model_predictor_matches_the_simulator():
    run = ManeuverRun('mariner', 'turning', 20.0, rate_hz=10.0)
    rows = np.array([run.step()[:8] for _ in range(300)])
    s = rows[:-1][:, [1, 2, 3, 7]]
    pred = C.TrueModelPredictor('mariner', 0.1).predict(s)
    # the rudder moves inside a sample while slewing; compare where it is held
    held = np.abs(np.diff(rows[:, 7])) < 1e-12
    err = np.abs(pred[held] - rows[1:][held][:, 1:4])
    assert err.max() < 1e-6
    assert pred.shape == (299, 3) and C.TrueModelPredictor('mariner', 0.1).predict(s[0]).shape == (
        3,
    )


def test_pd_on_the_simulator_settles_a_30_degree_change():
    res = C.heading_change('mariner', C.PIDAutopilot.for_ship('mariner'), 30.0, 300.0)
    m = res.metrics
    assert m['settling_s'] < 200.0 and m['overshoot_deg'] < 5.0 and m['steady_error_deg'] < 0.5
    assert np.max(np.abs(res.delta)) <= math.radians(40.0) + 1e-9


def test_mpc_on_the_true_model_settles_a_30_degree_change():
    # the USV (short horizon, fast) on a short run
    mpc = C.make_mpc('usv', C.TrueModelPredictor('usv', 0.1), 0.1, max_iter=4)
    res = C.heading_change('usv', mpc, 30.0, 15.0, control_period_s=mpc.config.control_period_s)
    m = res.metrics
    assert m['settling_s'] < 15.0 and m['overshoot_deg'] < 3.0, m
    assert np.all(np.abs(np.diff(res.delta)) <= math.radians(20.0) * 0.1 + 1e-9)
    assert len(mpc.solve_times) == m['solves'] > 0


class _BiasedYaw:
    """The true USV model with a constant bias of its predicted r (rad/s per model step)."""

    context_length = 1
    ready = True

    def __init__(self, bias):
        self.base, self.bias = C.TrueModelPredictor('usv', 0.1), bias

    def predict(self, s):
        p = np.array(self.base.predict(s), dtype=float)
        p[..., 2] += self.bias
        return p


@pytest.mark.parametrize('gain', [0.0, 0.5])
def test_offset_free_mpc_removes_a_model_bias(gain):
    """
    Check the integrating disturbance estimate on a biased model.

    Without it (gain 0) a model that predicts a yaw drift makes the MPC hold the ship off the
    setpoint; with it the disturbance converges to minus the bias and the change settles.
    """
    mpc = C.make_mpc('usv', _BiasedYaw(1e-3), 0.1, max_iter=4, disturbance_gain=gain)
    res = C.heading_change('usv', mpc, 30.0, 25.0, control_period_s=mpc.config.control_period_s)
    m = res.metrics
    if gain == 0.0:
        assert m['steady_error_deg'] > 0.5 and not math.isfinite(m['settling_s']), m
        assert np.all(mpc.disturbance == 0.0)
    else:
        assert m['steady_error_deg'] < 0.1 and m['settling_s'] < 12.0, m
        assert abs(mpc.disturbance[2] + 1e-3) < 1e-5, mpc.disturbance
    mpc.reset()
    assert np.all(mpc.disturbance == 0.0)


def test_mpc_refuses_window_models_and_untrained_ones():
    class Seq:
        context_length = 10
        ready = True

    with pytest.raises(C.ControlError, match='one-step'):
        C.make_mpc('usv', Seq(), 0.1)

    class Untrained:
        context_length = 1
        ready = False

    with pytest.raises(C.ControlError, match='not trained'):
        C.make_mpc('usv', Untrained(), 0.1)


def test_step_metrics():
    t = np.arange(0, 100.0, 1.0)
    psi = np.radians(np.where(t < 20, t * 1.6, 30.0 + 2.0 * np.exp(-(t - 20) / 5.0)))
    m = C.step_metrics(t, psi, np.zeros_like(t), 0.0, math.radians(30.0))
    assert m['overshoot_deg'] == pytest.approx(2.0, abs=0.1)
    assert 20.0 < m['settling_s'] < 25.0 and m['steady_error_deg'] < 0.01


def test_autopilot_core_setpoints_periods_and_bad_inputs():
    pd = C.PIDAutopilot.for_ship('usv')
    ap = C.Autopilot(pd, math.radians(35.0), control_period_s=0.5, setpoint=0.0)
    assert ap.on_state(0.0, 2.5, 0.0, 0.0) is None  # no heading yet
    ap.on_heading(0.0, 0.0)
    assert ap.on_state(0.0, 2.5, 0.0, 0.0) == pytest.approx(pd.delta_0)
    assert ap.set_setpoint(math.radians(30.0))
    assert ap.on_state(0.1, 2.5, 0.0, 0.0) is None  # within the control period
    c = ap.on_state(0.5, 2.5, 0.0, 0.0)
    assert c is not None and c > 0.3  # starboard, towards 30 deg
    assert not ap.set_setpoint(math.nan) and ap.setpoint == pytest.approx(math.radians(30.0))
    ap.on_state(1.0, math.nan, 0.0, 0.0)
    ap.on_heading(1.0, math.inf)
    ap.on_rudder(math.nan)
    assert ap.on_state(5.0, 2.5, 0.0, 0.0) is None  # heading 5 s old: stale
    assert ap.counts['setpoint_nonfinite'] == 1 and ap.counts['state_nonfinite'] == 1
    assert ap.counts['heading_nonfinite'] == 1 and ap.counts['rudder_nonfinite'] == 1
    assert ap.counts['stale_state'] == 1
    # the short way round: setpoint 350 deg from heading 10 deg turns to port
    ap2 = C.Autopilot(C.PIDAutopilot.for_ship('usv'), 0.6, setpoint=math.radians(350.0))
    ap2.on_heading(0.0, math.radians(10.0))
    assert ap2.on_state(0.0, 2.5, 0.0, 0.0) < 0.0
