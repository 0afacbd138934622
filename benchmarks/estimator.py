#!/usr/bin/env python3
"""
Benchmark: the live estimate (the ``estimator`` node, the player's ``causal:=true``).

1. **Accuracy** after the first 15 s and after the first 5 s of the bag (``--after-s``: the states
   stamped that long after the truth's first time; the live estimate publishes nothing of its
   first ``startup_s``, 30 s by default) against the simulator's truth, on the sample bags of bags/
   and on freshly made noisy bags (``make-bag``: the default MEMS-class sensors, and a low-cost
   set: GPS 2.5 m, heading 0.5 deg + 0.5 deg Gauss-Markov, gyro 0.03 deg/s/sqrt(Hz) with a 0.2
   deg/s turn-on bias, accelerometer 0.05 m/s^2, tilt 0.3 deg; the estimator at its defaults,
   the GPS noise read from the fixes' covariance): RMSE of u, v (m/s) and r (deg/s) for
   * the previous causal filter (the forward filter over the whole log with the previous defaults:
     accelerometer 0.02 m/s^2/sqrt(Hz), bias walk 0.002, bias sigma 0.05, gyro bias after 30 s),
     the baseline;
   * the live estimate at ``output_lag_s`` 0 (forward filter), 1, 2 s (the default) and 5 s, and
     at the default lag with ``startup_s`` 0 (everything from the first fix on, as before);
   * the offline smoother (``ship-ident extract``), for reference.
   The low-cost set is also run with the receiver's own velocity (``make-bag
   --gps-velocity-sigma 0.1``, read with ``gps_velocity_topic /gps/fix_velocity``: the live
   estimate fuses it; the previous causal filter and the smoother do not use it).
   Targets: u, v <= 0.04 m/s, r <= 0.15 deg/s. Also the lag of each (the shift of the truth that
   minimises the RMSE of v), the mean normalised innovation squared of the fixes (2 when the
   filter is consistent) and the core's cost (wall s per bag s).
2. **Latency and CPU** of the node: the estimator (a process of its own) fed the test bag's
   messages at their log times (real time: 50 Hz IMU, 5 Hz GPS, 10 Hz rudder; 10 Hz out) by this
   process; latency = arrival of each state here - publication of the last sensor message before it
   (both wall clocks of this machine; DDS over loopback both ways included), and the node's own
   callback-to-publication figure from /diagnostics; CPU = the node's user + system time over the
   feeding (/proc), in % of one core. ``--repeat`` runs, medians.

    .venv/bin/python benchmarks/estimator.py --skip-latency  # accuracy, 3 seeds: ~2 min
    .venv/bin/python benchmarks/estimator.py                 # ~5 min on 2 shared cores
    .venv/bin/python benchmarks/estimator.py --quick         # sample bags, one latency run of 20 s
"""

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, 'test'))

from ship_ident.bagio import live  # noqa: E402
from ship_ident.bagio.estimate import NS, batch_estimate, errors_vs_truth  # noqa: E402
from ship_ident.bagio.read import ExtractSettings, read_sensors  # noqa: E402
from ship_ident.data import read_csv  # noqa: E402
from proctools import SpinThread  # noqa: E402

BAGS = os.path.join(REPO, 'bags')
TARGET = {'u': 0.04, 'v': 0.04, 'r_deg_s': 0.15}
LOW_COST = {
    'gps_sigma_m': 2.5,
    'gps_sigma_alt_m': 5.0,
    'yaw_sigma_deg': 0.5,
    'yaw_gm_sigma_deg': 0.5,
    'gyro_density_dps': 0.03,
    'gyro_turn_on_bias_dps': 0.2,
    'accel_sigma': 0.05,
    'tilt_sigma_deg': 0.3,
}
# the low-cost set with the receiver's own (Doppler) velocity: 0.1 m/s per axis, 1 sigma (the
# u-blox NEO-M8 data sheet: velocity accuracy 0.05 m/s, 50 %; ublox_gps publishes fix_velocity)
DOPPLER = {'gps_velocity_sigma': 0.1}
VELOCITY_TOPIC = '/gps/fix_velocity'
PREVIOUS = {'accel_noise': 0.02, 'accel_bias_walk': 0.002, 'accel_bias_sigma': 0.05}
LAGS = (0.0, 1.0, 2.0, 5.0)


def ros_env():
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 60))
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _after(traj, s, t0):
    """Return the states stamped ``s`` or more after ``t0`` (the bag's start: the truth's)."""
    return traj.slice(int(np.argmax(traj.t >= t0 + s)))


def _lag_s(est, truth):
    lags = np.arange(-0.5, 3.001, 0.05)
    rmse = [
        np.sqrt(np.mean((est.v - np.interp(est.t - lag, truth.t, truth.v)) ** 2)) for lag in lags
    ]
    return float(lags[int(np.argmin(rmse))])


def _nis_mean(log):
    """Mean NIS of every fix and of every fused GPS velocity, live estimate, log's settings."""
    nis, vnis = [], []
    est = live.LiveEstimator(log.settings)
    est.nis = nis  # keep them all
    est.vel_nis = vnis
    vel = log.vel_t if log.settings.gps_velocity_topic and log.vel_t is not None else []
    ev = sorted(
        [(int(t), 0, i) for i, t in enumerate(log.imu_t)]
        + [(int(t), 1, i) for i, t in enumerate(log.gps_t)]
        + [(int(t), 2, i) for i, t in enumerate(log.rudder_t)]
        + [(int(t), 3, i) for i, t in enumerate(vel)]
    )
    for t, kind, i in ev:
        if kind == 0:
            est.imu(t, log.imu_yaw[i], log.imu_wz[i], log.imu_fn[i], log.imu_fe[i])
        elif kind == 2:
            est.rudder(t, log.rudder[i])
        elif kind == 3:
            est.gps_velocity(t, log.vel_n[i], log.vel_e[i], log.vel_var_n[i], log.vel_var_e[i])
        else:
            gv = None if log.gps_var is None else log.gps_var[i]
            est.gps(t, log.gps_lat[i], log.gps_lon[i], log.gps_alt[i], gv)
    return (
        float(np.mean(nis)) if nis else float('nan'),
        float(np.mean(vnis)) if vnis else float('nan'),
    )


def accuracy(seeds, quick, after_s):
    from ship_ident.commands.make_bag import make_bag

    cases = [
        (n, os.path.join(BAGS, n), os.path.join(BAGS, n + '.truth.csv'), {})
        for n in ('usv_zigzag15_train', 'usv_zigzag10_test')
    ]
    tmp = tempfile.mkdtemp(prefix='estimator_bench_')
    if not quick:
        for label, over, read in (
            ('MEMS', {}, {}),
            ('low-cost', LOW_COST, {}),
            (
                'low-cost + Doppler',
                dict(LOW_COST, **DOPPLER),
                {'gps_velocity_topic': VELOCITY_TOPIC},
            ),
        ):
            for seed in seeds:
                p = os.path.join(tmp, f"{label.replace(' + ', '_').replace(' ', '_')}_{seed}")
                make_bag(
                    'usv',
                    'zigzag',
                    15.0,
                    None,
                    90.0,
                    seed,
                    p,
                    truth_path=p + '.truth.csv',
                    sensor_overrides=over,
                )
                cases.append(
                    (f'make-bag 15/15 90 s, {label}, seed {seed}', p, p + '.truth.csv', read)
                )
    results = []  # (bag, label, traj, truth)
    cost, nis = [], []
    for name, bag, truth_path, read in cases:
        truth = read_csv(truth_path)
        log = read_sensors(bag, ExtractSettings(**read))
        base = log.settings
        log.settings = dataclasses.replace(base, **PREVIOUS)
        prev = batch_estimate(log, causal=True).traj
        results.append((name, 'previous causal filter', prev, truth))
        log.settings = dataclasses.replace(base, startup_s=0.0)
        results.append(
            (name, f'live, startup_s 0 (lag {base.output_lag_s:g})', live.live_estimate(log).traj,
             truth)
        )
        for lag in LAGS:
            log.settings = dataclasses.replace(base, output_lag_s=lag)
            t0 = time.perf_counter()
            tr = live.live_estimate(log).traj
            label = f'live, output_lag_s {lag:g}'
            if lag == base.output_lag_s:
                cost.append((time.perf_counter() - t0) / (tr.t[-1] - tr.t[0]))
                label += ' (default)'
            results.append((name, label, tr, truth))
        log.settings = base
        nis.append((name, _nis_mean(log)))
        results.append((name, 'smoother (extract)', batch_estimate(log).traj, truth))
    for a in after_s:
        print(
            f'== Live estimate vs the truth, after the first {a:g} s (targets u, v <= 0.04 m/s, '
            f'r <= 0.15 deg/s)\n'
        )
        print('| bag | estimate | u m/s | v m/s | r °/s | lag of v s | in target |')
        print('|---|---|---|---|---|---|---|')
        worst = {}
        for name, label, tr, truth in results:
            tr = _after(tr, a, truth.t[0])
            e = errors_vs_truth(tr, truth)
            ok = all(e[k] <= v for k, v in TARGET.items())
            print(
                f'| {name} | {label} | {e["u"]:.4f} | {e["v"]:.4f} | {e["r_deg_s"]:.4f} | '
                f'{_lag_s(tr, truth):.2f} | {"yes" if ok else "no"} |'
            )
            group = 'sample bags' if name.startswith('usv_') else name.split(',')[1].strip()
            w = worst.setdefault((label, group), {k: 0.0 for k in TARGET})
            for k in TARGET:
                w[k] = max(w[k], e[k])
        cells = {}
        for name, label, tr, truth in results:
            e = errors_vs_truth(_after(tr, a, truth.t[0]), truth)
            cells[(name, label)] = f'{e["u"]:.3f} / {e["v"]:.3f} / {e["r_deg_s"]:.3f}'
        labels = list(dict.fromkeys(label for _, label, _, _ in results))
        print(f'\n  compact (u m/s / v m/s / r °/s after the first {a:g} s):\n')
        print('| bag | ' + ' | '.join(labels) + ' |')
        print('|---' * (len(labels) + 1) + '|')
        for name in dict.fromkeys(name for name, _, _, _ in results):
            print(f'| {name} | ' + ' | '.join(cells[(name, lb)] for lb in labels) + ' |')
        print(f'\n  worst after {a:g} s, by set:')
        for (label, group), w in worst.items():
            print(
                f'    {label:<36} {group:<12} u {w["u"]:.4f}  v {w["v"]:.4f}  '
                f'r {w["r_deg_s"]:.4f} deg/s'
            )
        print()
    print(
        '  mean NIS of the fixes (and of the GPS velocities where fused), live estimate at the '
        'defaults (2 when consistent):'
    )
    for name, (m, mv) in nis:
        print(f'    {name:<50} {m:.3f}' + (f'  velocity {mv:.3f}' if np.isfinite(mv) else ''))
    print(
        f'  core cost of the live estimate (default lag): {1e2 * statistics.median(cost):.2f} % '
        'of the '
        f'bag\'s duration (median of {len(cost)} bags, one core)\n'
    )


BARE_NODE = """
import sys, rclpy, rclpy.executors
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Imu, NavSatFix
from std_msgs.msg import Float64
rclpy.init(args=sys.argv)
n = Node('bare_estimator')
qi = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                reliability=ReliabilityPolicy.BEST_EFFORT)
qo = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
ps, pr, k = (n.create_publisher(TwistStamped, 'ship/state', qo),
             n.create_publisher(Float64, 'ship/rudder', qo), [0])
def imu(m):
    k[0] += 1
    if k[0] % 5 == 0:
        pr.publish(Float64(data=0.0))
        ps.publish(TwistStamped(header=m.header))
n.create_subscription(Imu, '/imu/data', imu, qi)
n.create_subscription(NavSatFix, '/gps/fix', lambda m: None, qi)
n.create_subscription(Float64, '/rudder', lambda m: None, qi)
ex = rclpy.executors.SingleThreadedExecutor()
if 'events' in sys.argv:
    from rclpy.experimental import EventsExecutor
    ex = EventsExecutor()
ex.add_node(n)
try:
    while rclpy.ok():
        ex.spin_once(timeout_sec=0.1)
except BaseException:
    pass
"""


def _feed_once(bag, seconds, bare=False, executor='events', live=True):
    """
    One node run fed at real time; (latencies ms, in-node (p50, p99) ms of /diagnostics, CPU %).

    ``bare``: instead of the estimator, a node that subscribes to the same topics and publishes a
    state and a rudder every 5th IMU message, doing nothing else (the cost of rclpy alone).
    ``executor``: the node's (and the bare node's) executor, 'events' or 'single'. ``live``: the
    messages are stamped with this machine's clock as they are sent, as live drivers stamp them,
    and the node runs on its own clock; else (a bag replay) they keep the log's stamps, /clock is
    published before each and the node runs with ``use_sim_time``.
    """
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import TwistStamped
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock as ClockMsg
    from ship_ident.bagio.read import open_bag
    from ship_ident.ros.player_node import _msg_class, to_ros

    with open_bag(bag) as b:
        types = dict(b.topics())
        msgs = [(m.topic, m.msg, m.log_ns) for m in b.iter_messages(list(types))]
    t_first = msgs[0][2]
    msgs = [m for m in msgs if m[2] - t_first <= seconds * NS]
    node_cmd = [
        sys.executable,
        '-c',
        'import sys; from ship_ident.ros.estimator_node import main; ' 'sys.exit(main())',
        '--ros-args',
        '-p',
        f'use_sim_time:={"false" if live else "true"}',
        '-p',
        'log_period_s:=0.0',
        '-p',
        'diagnostics_period_s:=0.5',
        '-p',
        f'executor:={executor}',
        '-p',
        'startup_s:=0.0',  # every state of the run measured, the start-up's too
    ]
    if bare:
        node_cmd = [sys.executable, '-c', BARE_NODE, executor]
    proc = subprocess.Popen(
        node_cmd,
        env=ros_env(),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    node = Node('estimator_bench')
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE
    )
    pubs = {t: node.create_publisher(_msg_class(m), t, qos) for t, m in types.items()}
    clock = node.create_publisher(ClockMsg, '/clock', 10)
    arrivals = []
    diag = {}

    def on_diag(m):
        for st in m.status:
            if st.name == 'ship_ident: estimator':
                diag.update({kv.key: kv.value for kv in st.values})

    node.create_subscription(
        TwistStamped, '/ship/state', lambda m: arrivals.append(time.perf_counter()), qos
    )
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 10)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (
        all(p.get_subscription_count() for p in pubs.values() if bare is False or p is not clock)
        and node.count_publishers('/ship/state')
    ):
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(1.0)
    classes = {t: _msg_class(m) for t, m in types.items()}
    converted = [(t, to_ros(raw, classes[t]), ns) for t, raw, ns in msgs]

    def cpu():
        with open(f'/proc/{proc.pid}/stat') as f:
            parts = f.read().rsplit(')', 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf('SC_CLK_TCK')

    # the states are taken by an executor in a thread of its own while this thread sleeps to each
    # message's due time: the feeder costs the machine little (a busy feeder loop on 2 cores
    # delays the node under test, as C++ sensor drivers would not)
    from rclpy.experimental import EventsExecutor

    ex = EventsExecutor(context=node.context)
    ex.add_node(node)
    taker = SpinThread(ex)
    sent = []
    c0, w0 = cpu(), time.perf_counter()
    for topic, msg, ns in converted:
        due = w0 + (ns - t_first) / NS
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        if live:
            if hasattr(msg, 'header'):
                wall = time.time_ns()
                msg.header.stamp.sec, msg.header.stamp.nanosec = wall // NS, wall % NS
        else:
            clock.publish(ClockMsg(clock=Time(sec=ns // NS, nanosec=ns % NS)))
        pubs[topic].publish(msg)
        sent.append(time.perf_counter())
    c1, w1 = cpu(), time.perf_counter()
    time.sleep(2.0)
    taker.close()
    proc.send_signal(2)
    try:
        err = proc.communicate(timeout=20)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        err = proc.communicate()[1]
    node.destroy_node()
    if not arrivals:
        print(err[-3000:], diag)
        return np.array([np.nan]), (float('nan'),) * 2, float('nan'), 0
    sent = np.array(sent)
    lat = []
    for a in arrivals:
        i = int(np.searchsorted(sent, a)) - 1
        if i >= 0:
            lat.append((a - sent[i]) * 1e3)
    node_lat = (float(diag.get('latency_ms_p50', 'nan')), float(diag.get('latency_ms_p99', 'nan')))
    return np.array(lat), node_lat, 100.0 * (c1 - c0) / (w1 - w0), len(arrivals)


def latency_cpu(repeat, seconds, executors, live):
    os.environ.update(ros_env())  # this process and the node on the same private domain
    import rclpy

    rclpy.init()
    bag = os.path.join(BAGS, 'usv_zigzag10_test')
    how = (
        'stamped with the wall clock as sent (live drivers)'
        if live
        else 'with their log stamps and /clock (a bag replay, use_sim_time)'
    )
    print(
        f'== Estimator node fed {os.path.basename(bag)} at real time ({seconds:g} s of it: 50 Hz '
        f'IMU, 5 Hz GPS, 10 Hz rudder in, 10 Hz out), {how}; {repeat} run(s) per executor, '
        'alternating\n'
    )
    res = {
        e: {'p50': [], 'p99': [], 'node': [], 'node50': [], 'cpu': [], 'bare': []}
        for e in executors
    }
    for k in range(repeat):
        for ex in executors:
            r = res[ex]
            blat, _, bcpu, bn = _feed_once(bag, seconds, bare=True, executor=ex, live=live)
            r['bare'].append((float(np.percentile(blat, 99)), bcpu))
            print(
                f'  run {k + 1}, {ex}: bare rclpy node (the same topics, no work): {bn} states, '
                f'p99 {r["bare"][-1][0]:.2f} ms, CPU {bcpu:.1f} % of a core'
            )
            lat, node_lat, cpu, n = _feed_once(bag, seconds, executor=ex, live=live)
            r['p50'].append(float(np.percentile(lat, 50)))
            r['p99'].append(float(np.percentile(lat, 99)))
            r['node50'].append(node_lat[0])
            r['node'].append(node_lat[1])
            r['cpu'].append(cpu)
            print(
                f'  run {k + 1}, {ex}: estimator {n} states; last sensor message -> state here '
                'p50 '
                f'{r["p50"][-1]:.2f} ms, p99 {r["p99"][-1]:.2f} ms, max {lat.max():.2f} ms; in '
                f'the node (callback -> publish) p50 {node_lat[0]:.2f}, p99 {node_lat[1]:.2f} ms; '
                f'CPU {cpu:.1f} % of a core'
            )
    print()
    for ex in executors:
        r, med = res[ex], statistics.median
        print(
            f'  {ex:6s} median of {repeat}: p50 {med(r["p50"]):.2f} ms, p99 '
            f'{med(r["p99"]):.2f} ms '
            f'(target <= 5), in-node p50 {med(r["node50"]):.2f}, p99 {med(r["node"]):.2f} ms, '
            f'CPU {med(r["cpu"]):.1f} % '
            f'(target < 10 %); the bare node: p99 {med(b[0] for b in r["bare"]):.2f} ms, CPU '
            f'{med(b[1] for b in r["bare"]):.1f} %'
        )
    print()
    rclpy.try_shutdown()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--quick', action='store_true')
    ap.add_argument('--seeds', type=int, nargs='*', default=[21, 22, 23])
    ap.add_argument(
        '--after-s',
        type=float,
        nargs='+',
        default=[15.0, 5.0],
        help='RMSE of the states stamped AFTER_S s or more into the bag (one table each)',
    )
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--seconds', type=float, default=38.0, help='bag seconds fed per latency run')
    ap.add_argument(
        '--executor',
        nargs='+',
        default=['events', 'single'],
        choices=['events', 'single'],
        help="the node's executor(s), run alternately (default: both)",
    )
    ap.add_argument(
        '--replay',
        action='store_true',
        help='feed as a bag replay (log stamps, /clock, use_sim_time) instead of live stamps',
    )
    ap.add_argument('--skip-accuracy', action='store_true')
    ap.add_argument('--skip-latency', action='store_true')
    args = ap.parse_args()
    if not args.skip_accuracy:
        accuracy(args.seeds, args.quick, args.after_s)
    if not args.skip_latency:
        latency_cpu(
            1 if args.quick else args.repeat,
            20.0 if args.quick else args.seconds,
            args.executor,
            not args.replay,
        )


if __name__ == '__main__':
    main()
