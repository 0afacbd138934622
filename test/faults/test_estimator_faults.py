"""
Fault suite of the live estimate (:mod:`ship_ident.bagio.live`) and the installed ``estimator``.

Core (no ROS, a clean 60 s USV log with faults put in): a GPS outage (dead reckoning bounded by
``max_gps_gap_s``, publication resumes by itself), a silent IMU, impossible GPS jumps (short:
rejected; lasting: re-acquired), repeated and out-of-order stamps, a GPS fix later than
``max_wait_s``, a long stretch without an IMU (the samples waiting are bounded), a jump of the
AHRS heading (the gyro bias unharmed), bad GPS velocities (NaN/Inf, absurd speed, bad stamps,
runs of outliers, a silent velocity stream): each counted by reason, nothing non-finite out, the
grid kept.

Node: an adversarial bag (NaN/Inf/absurd GPS, IMU and rudder values, NO_FIX, duplicated and late
messages, zero and far-future stamps, a rudder and a GPS that stop) fed as ``ros2 bag play
--clock`` would: only finite states on the grid, the rejections by reason on /diagnostics; a rudder
topic of another type: said once, counted, nothing published without a rudder; bad GPS velocity
messages counted by reason on /diagnostics.
"""

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from ship_ident.bagio.estimate import NS, errors_vs_truth
from ship_ident.bagio.live import MAX_PENDING, LiveEstimator
from ship_ident.bagio.read import ExtractSettings, read_sensors
from ship_ident.commands.make_bag import make_bag

sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope='module')
def clean(tmp_path_factory):
    d = tmp_path_factory.mktemp('clean')
    path, truth, _ = make_bag('usv', 'zigzag', 15.0, None, 60.0, 9, str(d / 'zz60'))
    # published from the first fix on (no start-up hold): these tests are about what follows
    return read_sensors(path, ExtractSettings(startup_s=0.0)), truth


def _events(log):
    ev = (
        [(int(t), 0, i) for i, t in enumerate(log.imu_t)]
        + [(int(t), 1, i) for i, t in enumerate(log.gps_t)]
        + [(int(t), 2, i) for i, t in enumerate(log.rudder_t)]
    )
    return sorted(ev)


def run(log, settings=None, skip=lambda kind, t: False, alter=None):
    """
    Feed ``log`` to a LiveEstimator in stamp order; return (estimator, samples).

    It leaves out what ``skip(kind, t_s)`` says and passes each sample through
    ``alter(kind, t_s, args) -> [args, ...]``.
    """
    est = LiveEstimator(settings or log.settings)
    out = []
    t0 = int(log.imu_t[0])
    for t, kind, i in _events(log):
        ts = (t - t0) / NS
        if skip(kind, ts):
            continue
        if kind == 0:
            args = (t, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])
        elif kind == 1:
            args = (t, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i], log.gps_var[i])
        else:
            args = (t, log.rudder[i])
        for a in (alter(kind, ts, args) if alter else [args]):
            out += (est.imu, est.gps, est.rudder)[kind](*a)
    return est, out


def _check_finite_on_grid(est, out):
    a = np.array([[s.t_ns, s.u, s.v, s.r, s.psi, s.x, s.y, s.delta] for s in out], dtype=float)
    assert np.all(np.isfinite(a))
    t = np.array([s.t_ns for s in out], dtype=np.int64)
    assert np.all(np.diff(t) > 0) and np.all(t % est.dt_ns == 0)
    return t


def test_gps_outage_bounded_dead_reckoning_and_recovery(clean):
    log, truth = clean
    est, out = run(log, skip=lambda kind, t: kind == 1 and 25.0 <= t < 35.0)
    t = _check_finite_on_grid(est, out)
    ts = (t - int(log.imu_t[0])) / NS
    gap = est.s.max_gps_gap_s
    # no state more than max_gps_gap_s from a fix: nothing inside the outage beyond that
    assert not np.any((ts > 25.0 + gap) & (ts < 35.0 - 0.2))
    n = est.dropped[f'gap of more than {gap:g} s between good GPS fixes']
    assert n >= 90  # ~10 s at 10 Hz
    after = [s for s, x in zip(out, ts) if x > 40.0]
    assert len(after) > 100  # it came back by itself
    from ship_ident.data import Trajectory

    tr = Trajectory(
        t=(np.array([s.t_ns for s in after]) - (int(log.start_ns) // NS) * NS) / NS,
        u=np.array([s.u for s in after]),
        v=np.array([s.v for s in after]),
        r=np.array([s.r for s in after]),
        psi=np.array([s.psi for s in after]),
        x=np.array([s.x for s in after]),
        y=np.array([s.y for s in after]),
        delta=np.array([s.delta for s in after]),
    )
    e = errors_vs_truth(tr, truth)
    assert e['u'] < 0.08 and e['v'] < 0.08, e


def test_heading_jump_does_not_corrupt_the_gyro_bias(clean):
    """
    Check that a 20 deg jump of the AHRS heading (a reset) leaves r at its noise level.

    The gyro-bias filter takes the new heading as is (counted) instead of reading the jump as a
    rate: without that, r was 0.4-0.5 deg/s off after such a jump (benchmarked on 90 s bags).
    """
    log, truth = clean
    jump = math.radians(20.0)

    def alter(kind, ts, args):
        if kind == 0 and ts >= 30.0:
            t, yaw, wz, fn, fe = args
            return [(t, math.remainder(yaw + jump, 2.0 * math.pi), wz, fn, fe)]
        return [args]

    est, out = run(log, alter=alter)
    _check_finite_on_grid(est, out)
    reason = [k for k in est.rejected if k.startswith('imu: heading jump')]
    assert len(reason) == 1 and est.rejected[reason[0]] == 1, dict(est.rejected)
    t0 = (int(log.start_ns) // NS) * NS
    ts = np.array([(s.t_ns - t0) / NS for s in out])
    r = np.array([s.r for s in out])
    m = ts > 31.0
    err = np.degrees(r[m] - np.interp(ts[m], truth.t, truth.r))
    assert np.sqrt(np.mean(err**2)) < 0.06  # the MEMS gyro's floor is 0.032 deg/s
    clean_est, _ = run(log)
    assert not any(k.startswith('imu: heading jump') for k in clean_est.rejected)


def test_silent_imu_publishes_nothing_then_resumes(clean):
    log, _ = clean
    est, out = run(log, skip=lambda kind, t: kind == 0 and 30.0 <= t < 32.0)
    t = _check_finite_on_grid(est, out)
    ts = (t - int(log.imu_t[0])) / NS
    assert not np.any((ts > 30.1) & (ts < 31.9))
    assert est.dropped[f'gap of more than {est.s.max_imu_gap_s:g} s between IMU samples'] >= 15
    assert np.sum(ts > 33.0) > 200


def test_gps_jumps_rejected_and_a_lasting_one_reacquired(clean):
    log, truth = clean
    ref_est, ref = run(log)

    def jump(kind, t, args):
        if kind == 1 and 20.0 <= t < 21.0:  # 5 fixes 0.01 deg (~1 km) north
            a = list(args)
            a[1] += 0.01
            return [tuple(a)]
        return [args]

    est, out = run(log, alter=jump)
    _check_finite_on_grid(est, out)
    assert est.rejected['gps: impossible jump'] == 5
    ref_u = {s.t_ns: s.u for s in ref}
    # 5 fixes out make a 1.2 s gap between good ones: those grid points are dropped, counted
    assert (
        len(ref) - len(out)
        == est.dropped[f'gap of more than {est.s.max_gps_gap_s:g} s between good ' f'GPS fixes']
        > 0
    )
    assert max(abs(s.u - ref_u[s.t_ns]) for s in out) < 0.05

    def shift(kind, t, args):  # from 40 s on, the track is 1 km north
        if kind == 1 and t >= 40.0:
            a = list(args)
            a[1] += 0.01
            return [tuple(a)]
        return [args]

    est, out = run(log, alter=shift)
    _check_finite_on_grid(est, out)
    assert est.rejected['gps: re-acquired after a jump'] == 1
    assert est.rejected['gps: impossible jump'] == 10
    late = [s for s in out if (s.t_ns - int(log.imu_t[0])) / NS > 50.0]
    assert (
        late and max(abs(s.u - 2.3) for s in late) < 0.5
    )  # velocities sane after the re-acquisition


def test_repeated_out_of_order_and_late_samples_counted(clean):
    log, _ = clean
    state = {'n': 0}

    def dup(kind, t, args):
        if 10.0 <= t < 50.0:
            state['n'] += 1
            if state['n'] % 50 == 0:
                return [args, args]  # the same stamp twice
            if state['n'] % 77 == 0:
                return [args, (args[0] - 30_000_000,) + tuple(args[1:])]  # an older one after it
        return [args]

    est, out = run(log, alter=dup)
    _check_finite_on_grid(est, out)
    assert sum(v for k, v in est.rejected.items() if 'stamp not increasing' in k) >= 50
    _, ref = run(log)
    assert len(out) == len(ref)
    assert np.allclose(
        [s.u for s in out], [s.u for s in ref], atol=1e-12
    )  # ignored, nothing else changed


def test_gps_later_than_max_wait_is_rejected_as_late(clean):
    log, _ = clean
    s = dataclasses.replace(log.settings, max_wait_s=0.3)
    est = LiveEstimator(s)
    t_imu0 = int(log.imu_t[0])
    delayed = []
    n_late = 0
    for t, kind, i in _events(log):
        ts = (t - t_imu0) / NS
        if kind == 1 and 20.0 <= ts < 21.0:
            delayed.append((t + 0, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i]))  # held back
            continue
        if kind == 0:
            est.imu(t, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])
            if delayed and t > delayed[0][0] + 0.6 * NS and ts < 21.5:
                est.gps(*delayed.pop(0))
                n_late += 1
        elif kind == 1:
            est.gps(t, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i])
        else:
            est.rudder(t, log.rudder[i])
    assert n_late >= 1
    key = 'gps: arrived after the estimate had passed its stamp (more than max_wait_s late)'
    assert est.rejected[key] >= 1


def test_no_imu_bounds_what_waits(clean):
    log, _ = clean
    est = LiveEstimator(log.settings)
    t0 = int(log.gps_t[0])
    for k in range(MAX_PENDING + 500):
        assert est.gps(t0 + k * 200_000_000, 37.5, 122.1, 0.0) == []
    assert len(est._pending) <= MAX_PENDING
    assert est.rejected['dropped while waiting for the IMU (too many samples pending)'] >= 500


def test_non_finite_and_absurd_inputs_never_reach_the_output(clean):
    """
    Check that non-finite and absurd inputs never reach the output.

    The node's decoder rejects NaN/Inf; the core checks again (NaN heading, Inf rate, a 1e200
    m/s^2 acceleration, NaN position or rudder): counted, ignored, the rest unchanged.
    """
    log, _ = clean

    def poison(kind, t, args):
        if 30.0 <= t < 30.5:
            a = list(args)
            if kind == 0:
                a[1 + int(t * 100) % 4] = [math.nan, math.inf, 1e200, -1e200][int(t * 100) % 4]
            elif kind == 1:
                a[1] = math.nan
            else:
                a[1] = math.inf
            return [tuple(a)]
        return [args]

    est, out = run(log, alter=poison)
    _check_finite_on_grid(est, out)
    assert all(abs(s.u) < 5 and abs(s.v) < 2 for s in out)
    assert est.rejected['imu: non-finite or absurd heading or rate'] > 0
    assert est.rejected['imu: acceleration beyond 16 g (the sample used without it)'] > 0
    assert est.rejected['gps: non-finite or out-of-range position'] > 0
    assert est.rejected['rudder: non-finite value'] > 0


def test_bad_gps_velocity_messages_counted_by_reason(tmp_path_factory):
    """
    Check the receiver's velocity (gps_velocity_topic) against bad input.

    Decoder: NaN/Inf, a speed of max_speed_mps or more, zero, repeated and skewed stamps are
    rejected by reason. Core: velocities before the first fix, runs of gross outliers (gated;
    fused after 10 in a row), a 5 s silence of the velocity (the estimate goes on, waiting at
    most max_wait_s): nothing non-finite out, the grid kept, u and v still near the truth.
    """
    from types import SimpleNamespace as Ns

    from ship_ident.bagio.read import TWIST_COV_STAMPED, TWIST_STAMPED, SensorDecoder

    d = tmp_path_factory.mktemp('vel_faults')
    path, truth, _ = make_bag(
        'usv', 'zigzag', 15.0, None, 40.0, 10, str(d / 'v'),
        sensor_overrides={'gps_velocity_sigma': 0.1},
    )
    vt = '/gps/fix_velocity'
    log = read_sensors(path, ExtractSettings(gps_velocity_topic=vt))

    def msg(ns, x, y, cov=True):
        h = Ns(stamp=Ns(sec=ns // NS, nanosec=ns % NS), frame_id='gps')
        lin = Ns(x=x, y=y, z=0.0)
        if cov:
            tw = Ns(twist=Ns(linear=lin), covariance=[0.01] * 36)
            return TWIST_COV_STAMPED, Ns(header=h, twist=tw)
        return TWIST_STAMPED, Ns(header=h, twist=Ns(linear=lin))

    dec = SensorDecoder(log.settings)
    t = 5 * NS
    cases = [
        (msg(t, math.nan, 0.0), 'gps_velocity: NaN/Inf velocity'),
        (msg(t, 0.0, math.inf, cov=False), 'gps_velocity: NaN/Inf velocity'),
        (msg(t, 25.0, 1.0), 'gps_velocity: speed of max_speed_mps or more'),
        (msg(0, 1.0, 0.0), 'gps_velocity: zero stamp'),
        (msg(t + 100 * NS, 1.0, 0.0), 'gps_velocity: stamp more than 5 s from the log time'),
    ]
    for (typ, m), _ in cases:
        assert dec.gps_velocity(typ, m, t) is None
    assert dec.gps_velocity(*msg(t, 1.0, 0.0), t) is not None
    cases.append(((msg(t, 1.0, 0.0)), 'gps_velocity: stamp not increasing'))
    assert dec.gps_velocity(*msg(t, 1.0, 0.0), t) is None
    for key in {k for _, k in cases}:
        assert dec.rejected[key] == sum(1 for _, k in cases if k == key), key

    est = LiveEstimator(log.settings)
    out = []
    ev = _events(log) + [(int(tv), 3, i) for i, tv in enumerate(log.vel_t)]
    t0 = int(log.imu_t[0])
    est.gps_velocity(t0 - NS, 1.0, 0.0, 0.01, 0.01)  # before anything: waits, then too early
    n_out = 0
    for tt, kind, i in sorted(ev):
        ts = (tt - t0) / NS
        if kind == 0:
            out += est.imu(tt, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])
        elif kind == 1:
            out += est.gps(tt, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i], log.gps_var[i])
        elif kind == 2:
            out += est.rudder(tt, log.rudder[i])
        elif 20.0 <= ts < 25.0:
            continue  # the velocity silent for 5 s
        else:
            vn, ve = log.vel_n[i], log.vel_e[i]
            if 10.0 <= ts < 13.0:  # 3 s (15 samples) of a velocity 4 m/s off
                vn, ve, n_out = vn + 4.0, ve - 1.0, n_out + 1
            out += est.gps_velocity(tt, vn, ve, log.vel_var_n[i], log.vel_var_e[i])
    _check_finite_on_grid(est, out)
    rej = est.rejected
    assert rej['gps_velocity: before the first fix'] == 1
    gate = 'gps_velocity: innovation beyond the chi-square gate (13.8, 2 dof)'
    assert rej[gate] >= 10
    assert rej['gps_velocity: fused after 10 consecutive outliers'] >= 1
    assert est.diagnostics()['velocity_fused'] > 100
    tr = np.array([s.t_ns for s in out])
    assert np.all(np.diff(tr) == est.dt_ns)  # the silence costs no grid point
    from ship_ident.data import Trajectory

    g = (tr - (int(log.start_ns) // NS) * NS) / NS
    traj = Trajectory(
        t=g, u=np.array([s.u for s in out]), v=np.array([s.v for s in out]),
        r=np.array([s.r for s in out]), psi=np.array([s.psi for s in out]),
        x=np.array([s.x for s in out]), y=np.array([s.y for s in out]),
        delta=np.array([s.delta for s in out]),
    )
    late = traj.slice(int(np.argmax(traj.t >= 16.0)))  # after the outliers
    e = errors_vs_truth(late, truth)
    assert e['u'] < 0.1 and e['v'] < 0.1, e


def test_a_diverged_filter_is_not_published_and_restarts(clean):
    """
    Check that a diverged filter is not published and restarts, with a start-up of its own.

    Should the filter's state ever become non-finite (simulated by corrupting it at 30 s), that
    grid point is not published (counted) and the filter starts again at the next fix; the
    restarted filter's first startup_s (here 5 s) are not published either (counted).
    """
    log, _ = clean
    est = LiveEstimator(dataclasses.replace(log.settings, startup_s=5.0))
    out = []
    t0 = int(log.imu_t[0])
    done = False
    restart_fix = None
    for t, kind, i in _events(log):
        if not done and (t - t0) / NS > 30.0:
            est._kf.x[2] = math.nan
            done = True
        if kind == 0:
            out += est.imu(t, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])
        elif kind == 1:
            restarting = done and est._kf is None
            out += est.gps(t, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i])
            if restarting and est._kf is not None and restart_fix is None:
                restart_fix = t
        else:
            out += est.rudder(t, log.rudder[i])
    _check_finite_on_grid(est, out)
    assert sum(v for k, v in est.dropped.items() if 'non-finite' in k) >= 1
    assert restart_fix is not None
    stamps = np.array([s.t_ns for s in out])
    assert not np.any((stamps > restart_fix - 2 * NS) & (stamps < restart_fix + 5 * NS))
    assert est.dropped['start-up: the first 5 s of the filter'] >= 2 * 50 - 2  # at start, restart
    assert sum(1 for s in out if (s.t_ns - t0) / NS > 40) > 150


# =============================================================================================
# the installed node
# =============================================================================================
@pytest.fixture(scope='module')
def bad_content(tmp_path_factory):
    from test_player_faults import _bad_content_bag

    tmp = tmp_path_factory.mktemp('est_bad_content')
    bag, info = _bad_content_bag(tmp)
    return tmp, bag, info


def test_estimator_publishes_nothing_bad_from_bad_content(
    ros_executable, colcon_install, bad_content, tmp_path
):
    from ros_testing import feed_estimator

    _, bag, info = bad_content
    no_fix = [
        [
            '/gps/fix',
            'sensor_msgs/msg/NavSatFix',
            {'status.status': -1, 'latitude': 37.5, 'longitude': 122.1},
        ]
    ] * 3
    log, rec = feed_estimator(
        ros_executable,
        colcon_install,
        tmp_path,
        bag,
        {'use_sim_time': 'true', 'startup_s': '0.0'},
        clock=True,
        timeout=120.0,
        extra=no_fix,
    )
    st = rec['state']
    assert len(st) > 150, (len(st), log[-2000:])
    stamps = np.array([m[0] * NS + m[1] for m in st])
    assert np.all(np.diff(stamps) > 0) and np.all(stamps % (NS // 10) == 0)
    vals = np.array([m[3:6] for m in st], dtype=float)
    assert np.all(np.isfinite(vals)) and np.all(np.abs(vals) < 20)
    assert np.all(np.isfinite(rec['rudder'])) and np.all(np.abs(rec['rudder']) <= math.pi / 2)
    od = np.array([m[4:11] for m in rec['odom']], dtype=float)
    assert np.all(np.isfinite(od))
    diag = rec['diag']['values']
    rejected = {
        k[len('rejected: '):]: int(v) for k, v in diag.items() if k.startswith('rejected: ')
    }
    dropped = {k[len('dropped: '):]: int(v) for k, v in diag.items() if k.startswith('dropped: ')}
    joined = ' '.join(rejected)
    for what in ('gps:', 'imu:', 'rudder:', 'stamp not increasing', 'zero stamp'):
        assert what in joined, (what, rejected, info)
    assert rejected['gps: NO_FIX'] == 3
    assert any('GPS fixes' in k for k in dropped) and any(
        'rudder reading' in k for k in dropped
    ), dropped
    # the outages end: states after the GPS's 4 s gap (30-34 s) and the rudder's (20-26 s)
    t_rel = (stamps - stamps[0]) / NS
    assert np.sum(t_rel > t_rel[-1] - 4.0) > 20


def test_rudder_topic_of_another_type_said_once_and_counted(
    ros_executable, colcon_install, bad_content, tmp_path
):
    from ros_testing import feed_estimator

    _, bag, _ = bad_content
    log, rec = feed_estimator(
        ros_executable,
        colcon_install,
        tmp_path,
        bag,
        {'use_sim_time': 'true', 'rudder_topic': '/rudder_text'},
        clock=True,
        extra=[['/rudder_text', 'std_msgs/msg/String', {'data': 'hard a-port'}]],
        timeout=120.0,
    )
    key = (
        'rejected: /rudder_text: published as std_msgs/msg/String, '
        'expected std_msgs/msg/Float64 or sensor_msgs/msg/JointState'
    )
    diag = rec['diag']
    assert int(diag['values'][key]) == 1, diag
    assert diag['level'] == 2 and 'another type' in diag['message']
    assert log.count('published as std_msgs/msg/String') == 1, log[-2000:]
    assert rec['state'] == []  # no rudder, no state


def test_estimator_counts_bad_gps_velocity_messages(
    ros_executable, colcon_install, tmp_path, tmp_path_factory
):
    """The installed node: bad GPS velocity messages on /diagnostics by reason, states finite."""
    from ros_testing import feed_estimator

    d = tmp_path_factory.mktemp('vel_node')
    bag, _, _ = make_bag(
        'usv', 'zigzag', 15.0, None, 15.0, 11, str(d / 'v'), rudder_type='jointstate',
        sensor_overrides={'gps_velocity_sigma': 0.1},
    )
    vt, typ = '/gps/fix_velocity', 'geometry_msgs/msg/TwistWithCovarianceStamped'
    stamp = {'header.stamp.sec': 1_700_000_020}
    extra = [
        [vt, typ, dict(stamp, **{'twist.twist.linear.x': math.nan})],
        [vt, typ, dict(stamp, **{'twist.twist.linear.y': math.inf})],
        [vt, typ, dict(stamp, **{'twist.twist.linear.x': 40.0})],
        [vt, typ, {'twist.twist.linear.x': 1.0}],  # stamp 0
    ]
    log, rec = feed_estimator(
        ros_executable,
        colcon_install,
        tmp_path,
        bag,
        {'max_stamp_skew_s': '1000000000.0', 'gps_velocity_topic': vt, 'startup_s': '0.0'},
        extra=extra,
    )
    v = rec['diag']['values']
    assert int(v['rejected: gps_velocity: NaN/Inf velocity']) == 2, v
    assert int(v['rejected: gps_velocity: speed of max_speed_mps or more']) == 1, v
    assert int(v['rejected: gps_velocity: zero stamp']) == 1, v
    assert int(v['gps_velocity_fused']) > 50
    st = np.array([m[3:6] for m in rec['state']], dtype=float)
    assert len(st) > 100 and np.all(np.isfinite(st))


@pytest.fixture(scope='module')
def estimator_params(ros_executable, colcon_install, tmp_path_factory):
    from faultkit import Proc, installed_env, run_probe

    tmp = tmp_path_factory.mktemp('estimator_params')
    node = Proc(
        [ros_executable('estimator'), '--ros-args', '-p', 'log_period_s:=0.0'],
        tmp,
        installed_env(colcon_install),
        tmp / 'est.log',
    )
    try:
        res = run_probe(
            '/estimator', tmp, 'estimator', ['--writable-ok', 'log_period_s=5.0'], timeout=400.0
        )
        res['_alive'] = node.alive()
    finally:
        node.stop(2, 20)
    return res


def test_estimator_parameters_have_ranges_and_refuse_invalid_values(estimator_params):
    from faultkit import check_descriptors, check_runtime_refusals

    assert estimator_params['_alive']
    check_descriptors(estimator_params)
    check_runtime_refusals(estimator_params)
