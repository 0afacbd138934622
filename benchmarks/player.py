#!/usr/bin/env python3
"""
Benchmark: how fast the ``player`` replays at ``rate: 0`` ("as fast as the consumer keeps up").

    .venv/bin/python benchmarks/player.py [--seconds 120] [--repeat 3]

A noisy USV zigzag bag is made (``make-bag``: 10 Hz samples, 100 Hz IMU, 10 Hz rudder, 5 Hz GPS
and its Doppler velocity), then the player (a process of its own, private ROS domain, loopback
only) replays it at ``rate: 0`` with ``republish_raw`` and the live (causal) estimate, while this
process subscribes (reliable, keep-last 10000) to ``/ship/state`` and every raw topic, as a
consumer would. For each ``max_unacked_samples`` (20: a blocking wait for the acknowledgements
every 20 samples, the flow control before 2026-12-17; 400: the default) it prints the player's
own replay time (its "published N estimated samples in X s" line), samples per wall second, and
what this process received of what was sent (a lost message shows here). Alternating runs,
``--repeat`` of each, medians and the ratio against the 20 of the same run. Printed, never
asserted.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

WINDOWS = (20, 400)


def ros_env():
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(150 + os.getpid() % 60))
    env['PYTHONUNBUFFERED'] = '1'
    return env


def replay_once(bag, window, counts_sent, velocity_topic):
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from geometry_msgs.msg import TwistStamped, TwistWithCovarianceStamped
    from sensor_msgs.msg import Imu, NavSatFix
    from std_msgs.msg import Float64

    node = Node('player_bench')
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=10000, reliability=ReliabilityPolicy.RELIABLE
    )
    got = {'state': 0, 'gps': 0, 'imu': 0, 'rudder': 0, 'gps_velocity': 0}

    def counter(key):
        def cb(_msg):
            got[key] += 1

        return cb

    node.create_subscription(TwistStamped, '/ship/state', counter('state'), qos)
    node.create_subscription(NavSatFix, '/gps/fix', counter('gps'), qos)
    node.create_subscription(Imu, '/imu/data', counter('imu'), qos)
    node.create_subscription(Float64, '/rudder', counter('rudder'), qos)
    node.create_subscription(
        TwistWithCovarianceStamped, velocity_topic, counter('gps_velocity'), qos
    )
    params = {
        'bag_path': bag,
        'rate': 0.0,
        'causal': 'true',
        'republish_raw': 'true',
        'gps_velocity_topic': velocity_topic,
        'wait_for_subscribers_s': 30.0,
        'log_period_s': 0.0,
        'max_unacked_samples': window,
    }
    cmd = [
        sys.executable,
        '-c',
        'import sys; from ship_ident.ros.player_node import main; sys.exit(main())',
        '--ros-args',
    ] + [a for k, v in params.items() for a in ('-p', f'{k}:={v}')]
    with tempfile.TemporaryFile('w+') as log:
        proc = subprocess.Popen(cmd, env=ros_env(), cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        try:
            while proc.poll() is None:
                rclpy.spin_once(node, timeout_sec=0.05)
            quiet_until = time.monotonic() + 1.0
            last = sum(got.values())
            while time.monotonic() < quiet_until:
                rclpy.spin_once(node, timeout_sec=0.05)
                if sum(got.values()) != last:
                    last, quiet_until = sum(got.values()), time.monotonic() + 1.0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            node.destroy_node()
        log.seek(0)
        text = log.read()
    m = re.search(r'published (\d+) estimated samples in ([0-9.]+) s wall', text)
    if proc.returncode != 0 or m is None:
        raise RuntimeError(f'player exit {proc.returncode}:\n{text[-2000:]}')
    n, wall = int(m.group(1)), float(m.group(2))
    sent = dict(counts_sent, state=n)
    lost = {k: sent[k] - got[k] for k in sent if sent[k] != got[k]}
    return n, wall, lost


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seconds', type=float, default=120.0, help='bag length (default 120 s)')
    ap.add_argument('--repeat', type=int, default=3, help='runs of each setting (default 3)')
    args = ap.parse_args()

    import rclpy

    from ship_ident.bagio.estimate import extract
    from ship_ident.bagio.read import ExtractSettings
    from ship_ident.commands.make_bag import make_bag

    velocity_topic = '/gps/fix_velocity'
    with tempfile.TemporaryDirectory() as tmp:
        bag, _, _ = make_bag(
            'usv',
            'zigzag',
            15.0,
            None,
            args.seconds,
            6,
            os.path.join(tmp, 'bag'),
            sensor_overrides={'gps_velocity_sigma': 0.1},
        )
        res = extract(bag, ExtractSettings(gps_velocity_topic=velocity_topic), causal=True)
        counts = {k: int(v) for k, v in res.counts.items()}
        print(
            f'bag: {args.seconds:g} s USV zigzag, {len(res.traj)} samples, raw messages '
            f'{counts}; rate 0, causal, republish_raw; {args.repeat} runs each, alternating'
        )
        rclpy.init(args=None)
        walls = {w: [] for w in WINDOWS}
        try:
            for k in range(args.repeat):
                for w in WINDOWS:
                    n, wall, lost = replay_once(bag, w, counts, velocity_topic)
                    walls[w].append(wall)
                    print(
                        f'  run {k + 1}, max_unacked_samples {w:3d}: {n} samples in {wall:6.2f} s '
                        f'({n / wall:6.1f} /s); lost here: {lost or "none"}',
                        flush=True,
                    )
        finally:
            rclpy.try_shutdown()
    base = statistics.median(walls[WINDOWS[0]])
    print('\n| max_unacked_samples | replay s (median) | samples / s | speed-up vs 20 |')
    print('|---|---|---|---|')
    for w in WINDOWS:
        med = statistics.median(walls[w])
        print(f'| {w} | {med:.2f} | {len(res.traj) / med:.1f} | {base / med:.1f} x |')


if __name__ == '__main__':
    main()
