"""
Observer process for the player node's tests: records the ship topics and the raw sensor topics.

    python observer_player.py OUT.json --count N [--timeout S]

Subscribes (reliable, keep-last 10000) to /ship/state, /ship/rudder, /ship/odom, /clock and the
raw topics /gps/fix, /imu/data, /rudder; records every message until N samples have arrived on
each ship topic or --timeout wall seconds have passed, then drains what is queued, writes OUT.json
and exits 0 (1 on timeout). A process of its own, so that the pytest process never starts DDS.
"""

import argparse
import faulthandler
import sys
import time

import rclpy

from sensor_msgs.msg import Imu, NavSatFix
from std_msgs.msg import Float64

from obskit import ShipRecorder, finish, spin_until


class Observer(ShipRecorder):
    def __init__(self):
        super().__init__('observer_player', extra=('fix', 'imu', 'raw_rudder'))
        qos = self.qos
        self.create_subscription(
            NavSatFix,
            '/gps/fix',
            lambda m: self.rec['fix'].append(
                [
                    m.header.stamp.sec,
                    m.header.stamp.nanosec,
                    m.status.status,
                    m.latitude,
                    m.longitude,
                ]
            ),
            qos,
        )
        self.create_subscription(
            Imu,
            '/imu/data',
            lambda m: self.rec['imu'].append(
                [
                    m.header.stamp.sec,
                    m.header.stamp.nanosec,
                    m.angular_velocity.z,
                    m.orientation.z,
                    m.orientation.w,
                ]
            ),
            qos,
        )
        self.create_subscription(
            Float64, '/rudder', lambda m: self.rec['raw_rudder'].append(m.data), qos
        )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('out')
    ap.add_argument('--count', type=int, required=True)
    ap.add_argument('--timeout', type=float, default=30.0)
    args = ap.parse_args()
    # should the spin hang past its timeout and the drain: every thread's stack, then exit 1
    faulthandler.dump_traceback_later(args.timeout + 25.0, exit=True)
    rclpy.init()
    node = Observer()
    complete = False
    try:
        ship_topics = ('state', 'rudder', 'odom')
        complete = spin_until(
            node, lambda: all(len(node.rec[k]) >= args.count for k in ship_topics), args.timeout
        )
        # drain the raw messages still queued behind the last sample: until none has arrived for
        # 0.5 s (a loaded machine delivers late), at most 10 s
        cap = time.monotonic() + 10.0
        quiet_until = time.monotonic() + 0.5
        last = sum(len(v) for v in node.rec.values())
        while time.monotonic() < min(quiet_until, cap):
            rclpy.spin_once(node, timeout_sec=0.02)
            n = sum(len(v) for v in node.rec.values())
            if n != last:
                last, quiet_until = n, time.monotonic() + 0.5
    finally:
        faulthandler.cancel_dump_traceback_later()
        finish(node, args.out, node.rec, status=0 if complete else 1)
    if not complete:
        counts = {k: len(v) for k, v in node.rec.items()}
        print(f'timed out after {args.timeout:g} s waiting for {args.count} of each: {counts}')
    return 0 if complete else 1


if __name__ == '__main__':
    sys.exit(main())
