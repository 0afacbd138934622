"""The live estimate (ship_ident/bagio/live.py): what it computes, independent of arrival order."""

import dataclasses
import random

import numpy as np
import pytest

from ship_ident.bagio.estimate import NS, batch_estimate, errors_vs_truth
from ship_ident.bagio.live import _IMU, LiveEstimator, live_estimate
from ship_ident.bagio.read import ExtractSettings, read_sensors
from ship_ident.commands.make_bag import make_bag


@pytest.fixture(scope='module')
def log40(tmp_path_factory):
    d = tmp_path_factory.mktemp('live')
    path, truth, _ = make_bag('usv', 'zigzag', 15.0, None, 40.0, 12, str(d / 'zz40'))
    return read_sensors(path), truth


def _feed(est, items):
    out = []
    for kind, args in items:
        out += (est.imu, est.gps, est.rudder)[kind](*args)
    return out


def _items(log):
    ev = (
        [(int(t), 0, i) for i, t in enumerate(log.imu_t)]
        + [(int(t), 1, i) for i, t in enumerate(log.gps_t)]
        + [(int(t), 2, i) for i, t in enumerate(log.rudder_t)]
    )
    out = []
    for t, kind, i in sorted(ev):
        if kind == 0:
            out.append((t, 0, (t, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])))
        elif kind == 1:
            out.append((t, 1, (t, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i], log.gps_var[i])))
        else:
            out.append((t, 2, (t, log.rudder[i])))
    return out


def test_lag_zero_is_the_forward_filter(log40):
    """
    Check that output_lag_s 0 gives the forward filter of the whole-log code.

    The forward filter is the previous causal estimate; they agree wherever both publish (gyro
    bias estimation off in both: the live estimate has its own bias filter).
    """
    log, _ = log40
    log.settings = dataclasses.replace(
        ExtractSettings(), output_lag_s=0.0, estimate_gyro_bias=False, startup_s=0.0
    )
    a = live_estimate(log)
    b = batch_estimate(log, causal=True)
    common, ia, ib = np.intersect1d(a.grid_ns, b.grid_ns, return_indices=True)
    assert len(common) > 350
    for col in ('u', 'v', 'r', 'psi', 'x', 'y', 'delta'):
        assert np.allclose(getattr(a.traj, col)[ia], getattr(b.traj, col)[ib], atol=1e-9), col


def test_stream_interleaving_does_not_matter(log40):
    """
    Check that the result depends on the stamps alone.

    Each stream in its own order, the streams delayed against each other by up to 0.3 s (less
    than max_wait_s) in any interleaving.
    """
    log, _ = log40
    log.settings = ExtractSettings()
    items = _items(log)
    ref = _feed(LiveEstimator(log.settings), [(k, a) for _, k, a in items])
    rng = random.Random(3)
    delay = {0: 0, 1: 0.3 * NS, 2: 0.1 * NS}
    shuffled = sorted(items, key=lambda it: (it[0] + delay[it[1]] * rng.random(), it[1]))
    # keep each stream in its own order (as a driver publishes it)
    per = {k: [it for it in items if it[1] == k] for k in (0, 1, 2)}
    pos = {k: 0 for k in per}
    merged = []
    for it in shuffled:
        k = it[1]
        merged.append((k, per[k][pos[k]][2]))
        pos[k] += 1
    got = _feed(LiveEstimator(log.settings), merged)
    assert [s.t_ns for s in got] == [s.t_ns for s in ref]
    assert np.allclose(
        [[s.u, s.v, s.r, s.psi, s.x, s.y, s.delta] for s in got],
        [[s.u, s.v, s.r, s.psi, s.x, s.y, s.delta] for s in ref],
        atol=1e-12,
    )


def test_fixed_lag_is_the_rts_smoother_over_the_data_up_to_t_plus_lag(log40):
    """The composed maps give the Rauch-Tung-Striebel recursion entry by entry."""
    log, _ = log40
    log.settings = dataclasses.replace(ExtractSettings(), output_lag_s=1.0)
    est = LiveEstimator(log.settings)
    checked = 0
    for _, kind, args in _items(log):
        (est.imu, est.gps, est.rudder)[kind](*args)
        if est._grids and checked < 50 and len(est._hist) > 10:
            j = est._grids[0]
            t = est._hist[j - est._hist_base][0]
            t_end = t + est.lag_ns
            h, k = est._hist, j - est._hist_base
            e = max(i for i in range(k, len(h)) if h[i][0] <= t_end)
            if any(h[i][4] is None for i in range(k, e)):
                continue
            x = h[e][2]
            for i in range(e - 1, k - 1, -1):
                x = h[i][5] + h[i][4] @ x
            assert np.allclose(est._smoothed(j, t_end)[0], x, atol=1e-9)
            checked += 1
    assert checked == 50


class _EveryImuStep(LiveEstimator):
    """The estimator with a history entry at every IMU sample (before they were composed)."""

    def _predict_to(self, t):  # one step from the last entry, as every IMU sample is one
        dt = (t - self._t_kf) / NS
        F, g = self._kf.predict(dt, *self._held) if dt > 0 else (np.eye(6), np.zeros(6))
        self._t_kf = t
        return F, g, self._kf.P.copy()

    def _step_imu(self, t):
        F, g, Pp = self._predict_to(t)
        self._record(t, _IMU, F, g, Pp)


@pytest.mark.parametrize('lag', [0.0, 1.0, 2.0])
def test_composed_imu_steps_give_the_states_of_step_by_step_entries(log40, lag):
    """Between two entries the IMU steps are pure predictions: one composed entry smooths alike."""
    log, _ = log40
    log.settings = dataclasses.replace(ExtractSettings(), output_lag_s=lag, startup_s=0.0)
    items = [(k, a) for _, k, a in _items(log)]
    ref_est, est = _EveryImuStep(log.settings), LiveEstimator(log.settings)
    entries = {}
    for name, e in (('ref', ref_est), ('got', est)):

        def counted(*a, _record=e._record, _name=name):
            entries[_name] = entries.get(_name, 0) + 1
            return _record(*a)

        e._record = counted
    ref, got = _feed(ref_est, items), _feed(est, items)
    assert len(got) > 350 and [s.t_ns for s in got] == [s.t_ns for s in ref]
    cols = ('u', 'v', 'r', 'psi', 'x', 'y', 'delta', 'sigma_u', 'sigma_v')
    a = np.array([[getattr(s, c) for c in cols] for s in got])
    b = np.array([[getattr(s, c) for c in cols] for s in ref])
    assert np.allclose(a, b, rtol=0, atol=1e-9)
    assert entries['got'] < entries['ref'] / 3  # fixes and grid points (15 Hz) against 65 Hz


def test_lag_improves_on_the_forward_filter(log40):
    log, truth = log40
    errs = {}
    for lag in (0.0, 2.0):
        log.settings = dataclasses.replace(ExtractSettings(), output_lag_s=lag)
        tr = live_estimate(log).traj
        errs[lag] = errors_vs_truth(tr.slice(int(np.argmax(tr.t >= tr.t[0] + 15.0))), truth)
    assert errs[2.0]['v'] < errs[0.0]['v'] and errs[2.0]['r_deg_s'] < errs[0.0]['r_deg_s']
    assert errs[2.0]['u'] < 0.05 and errs[2.0]['v'] < 0.05


def test_startup_states_are_dropped_and_the_rest_unchanged(log40):
    """
    The first startup_s after the first fix are not published, counted; the filter is the same.

    So what is published later is exactly what startup_s 0 publishes, and the start-up's errors
    (velocity and accelerometer bias converging from their priors) are not in the output.
    """
    log, truth = log40
    log.settings = dataclasses.replace(ExtractSettings(), startup_s=0.0)
    full = live_estimate(log)
    log.settings = dataclasses.replace(ExtractSettings(), startup_s=20.0)
    held = live_estimate(log)
    t_start = int(held.gps_keep_ns[0]) + 20 * NS
    assert held.grid_ns[0] >= t_start and held.grid_ns[0] - t_start < NS // 10
    n_early = int(np.sum(full.grid_ns < t_start))
    assert n_early > 150 and held.dropped['start-up: the first 20 s of the filter'] == n_early
    assert np.array_equal(held.grid_ns, full.grid_ns[n_early:])
    for col in ('u', 'v', 'r', 'psi', 'x', 'y', 'delta'):
        assert np.allclose(getattr(held.traj, col), getattr(full.traj, col)[n_early:], atol=0)
    e_full = errors_vs_truth(full.traj.slice(int(np.argmax(full.traj.t >= truth.t[0] + 5))), truth)
    e_held = errors_vs_truth(held.traj, truth)
    assert e_held['v'] < e_full['v'] and e_held['u'] < e_full['u']


def test_gyro_bias_filter_converges_within_seconds():
    """
    Check the heading/gyro-bias filter on a low-cost gyro: 0.5 deg/s bias, noisy heading.

    Heading white noise 0.5 deg, gyro 0.03 deg/s/sqrt(Hz) at 50 Hz, a zigzag-like rate: the bias
    is known to 0.2 deg/s after 3 s and 0.05 deg/s after 10 s (RMS over 30 seeds 0.08 and 0.016;
    a least-squares line fit of heading - integrated rate gives 0.05 and 0.015), and the measured
    noises are the simulated ones.
    """
    from ship_ident.bagio.live import GyroBiasKF

    rng = np.random.default_rng(4)
    dt, bias = 0.02, np.radians(0.5)
    t = np.arange(0.0, 10.0 + 1e-9, dt)
    r_true = np.radians(3.0) * np.sin(2 * np.pi * t / 20.0)
    psi_true = np.cumsum(r_true) * dt
    sig_psi, sig_r = np.radians(0.5), np.radians(0.03) / np.sqrt(dt)
    psi = psi_true + rng.normal(0.0, sig_psi, t.size)
    r = r_true + bias + rng.normal(0.0, sig_r, t.size)
    kf = GyroBiasKF(0, psi[0], r[0], np.radians(0.2))
    for k in range(1, t.size):
        kf.step(int(round(t[k] * NS)), psi[k], r[k])
        if k == int(3.0 / dt):
            assert abs(np.degrees(kf.b - bias)) < 0.2
    assert abs(np.degrees(kf.b - bias)) < 0.05
    assert np.sqrt(0.5 * kf.sum_dpsi2 / kf.n) == pytest.approx(sig_psi, rel=0.1)
    assert np.sqrt(0.5 * kf.sum_dr2 / kf.n) == pytest.approx(sig_r, rel=0.1)


def test_live_yaw_rate_is_bias_free_from_the_start(tmp_path):
    """A 0.5 deg/s gyro bias: r within 0.1 deg/s RMSE after the first 5 s (it was 0.5 to 10 s)."""
    path, truth, _ = make_bag(
        'usv',
        'zigzag',
        15.0,
        None,
        20.0,
        5,
        str(tmp_path / 'b'),
        sensor_overrides={'gyro_turn_on_bias_dps': 0.5},
    )
    log = read_sensors(path, ExtractSettings(startup_s=0.0))  # r from the start
    tr = live_estimate(log).traj
    e = errors_vs_truth(tr.slice(int(np.argmax(tr.t >= tr.t[0] + 5.0))), truth)
    assert e['r_deg_s'] < 0.1
