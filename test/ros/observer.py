"""
Observer process for the simulator node's tests: records what arrives on the ship topics.

    python observer.py OUT.json --count N [--clock] [--timeout S]

Subscribes (reliable, keep-last 10000) to /ship/state, /ship/rudder, /ship/odom and /clock and
records every message until ``N`` samples have arrived on each of the three ship topics (and, with
``--clock``, the /clock message of the last of them), or ``--timeout`` wall seconds have passed;
then writes OUT.json and exits 0 (1 on timeout, with what did arrive). It runs in a process of its
own so that the test process never starts DDS. The simulator under test is started with
``wait_for_subscribers_s`` so that it starts publishing once these subscriptions are matched.
"""

import argparse
import sys

import rclpy

from obskit import ShipRecorder, finish, spin_until


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('out')
    ap.add_argument('--count', type=int, required=True)
    ap.add_argument(
        '--clock',
        action='store_true',
        help='also wait for the /clock message of the last state (keep-last: some may be dropped)',
    )
    ap.add_argument('--timeout', type=float, default=20.0)
    args = ap.parse_args()
    rclpy.init()
    node = ShipRecorder('observer')
    topics = ['state', 'rudder', 'odom']

    def clock_done():
        if not args.clock:
            return True
        st, ck = node.rec['state'], node.rec['clock']
        return bool(st and ck) and ck[-1] == st[-1][:2]

    complete = False
    try:
        complete = spin_until(
            node,
            lambda: all(len(node.rec[k]) >= args.count for k in topics) and clock_done(),
            args.timeout,
        )
        # anything already queued (a /clock not waited for, or messages beyond COUNT)
        for _ in range(100):
            rclpy.spin_once(node, timeout_sec=0.0)
    finally:
        finish(node, args.out, node.rec, status=0 if complete else 1)
    if not complete:
        print(
            'observer: timed out: ' + ', '.join(f'{k} {len(node.rec[k])}' for k in node.rec),
            file=sys.stderr,
        )
    return 0 if complete else 1


if __name__ == '__main__':
    sys.exit(main())
