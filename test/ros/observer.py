"""Observer process for the simulator node's tests: records what arrives on the ship topics.

    python observer.py OUT.json --count N [--clock] [--timeout S]

Subscribes (reliable, keep-last 10000) to /ship/state, /ship/rudder, /ship/odom and /clock and
records every message until ``N`` samples have arrived on each of the three ship topics (and, with
``--clock``, the /clock message of the last of them), or ``--timeout`` wall seconds have passed; then writes OUT.json and exits
0 (1 on timeout, with what did arrive). It runs in a process of its own so that the test process
never starts DDS. The simulator under test is started with ``wait_for_subscribers_s`` so that it
starts publishing once these subscriptions are matched.
"""
import argparse
import json
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64


class Observer(Node):
    def __init__(self):
        super().__init__('observer')
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000, reliability=ReliabilityPolicy.RELIABLE)
        self.rec = {'state': [], 'rudder': [], 'odom': [], 'clock': []}
        self.create_subscription(TwistStamped, '/ship/state', self.on_state, qos)
        self.create_subscription(Float64, '/ship/rudder', lambda m: self.rec['rudder'].append(m.data), qos)
        self.create_subscription(Odometry, '/ship/odom', self.on_odom, qos)
        self.create_subscription(Clock, '/clock', lambda m: self.rec['clock'].append(
            [m.clock.sec, m.clock.nanosec]), qos)

    def on_state(self, m):
        t = m.twist
        self.rec['state'].append([m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id,
                                  t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z])

    def on_odom(self, m):
        p, q, t = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist
        self.rec['odom'].append([m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id,
                                 m.child_frame_id, p.x, p.y, p.z, q.x, q.y, q.z, q.w,
                                 t.linear.x, t.linear.y, t.angular.z])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('out')
    ap.add_argument('--count', type=int, required=True)
    ap.add_argument('--clock', action='store_true',
                    help='also wait for the /clock message of the last state (keep-last: some may be dropped)')
    ap.add_argument('--timeout', type=float, default=20.0)
    args = ap.parse_args()
    rclpy.init()
    node = Observer()
    topics = ['state', 'rudder', 'odom']

    def clock_done():
        if not args.clock:
            return True
        st, ck = node.rec['state'], node.rec['clock']
        return bool(st and ck) and ck[-1] == st[-1][:2]
    deadline = time.monotonic() + args.timeout
    complete = False
    try:
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            if all(len(node.rec[k]) >= args.count for k in topics) and clock_done():
                complete = True
                break
        # anything already queued (a /clock not waited for, or messages beyond COUNT)
        for _ in range(100):
            rclpy.spin_once(node, timeout_sec=0.0)
    finally:
        with open(args.out, 'w') as f:
            json.dump(node.rec, f)
        node.destroy_node()
        rclpy.shutdown()
    if not complete:
        print('observer: timed out: ' + ', '.join(f'{k} {len(node.rec[k])}' for k in node.rec), file=sys.stderr)
    return 0 if complete else 1


if __name__ == '__main__':
    sys.exit(main())
