"""
Pieces shared by the observer and probe processes of the tests and benchmarks.

Import as ``from obskit import ...``: the scripts in test/ros/ find it beside them, those in
test/faults/ put test/ros/ on ``sys.path`` first. These processes start DDS; nothing here sets the
environment (the process that starts them passes the loopback-only settings and the domain:
``ros_testing.ros_env``, or a benchmark's own).
"""

import faulthandler
import json
import os
import sys
import threading
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64


def reliable_qos(depth):
    """Reliable, keep-last ``depth``."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE
    )


def ns(stamp):
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class ShipRecorder(Node):
    """
    A node that records every message on /ship/state, /ship/rudder, /ship/odom and /clock.

    ``self.rec`` holds a list per topic (``state``, ``rudder``, ``odom``, ``clock``, then one empty
    list per name in ``extra``, for the subclass to fill); the subscriptions are reliable,
    keep-last 10000 (``self.qos``).
    """

    def __init__(self, name, extra=()):
        super().__init__(name)
        self.qos = qos = reliable_qos(10000)
        self.rec = {'state': [], 'rudder': [], 'odom': [], 'clock': []}
        self.rec.update({k: [] for k in extra})
        self.create_subscription(TwistStamped, '/ship/state', self.on_state, qos)
        self.create_subscription(
            Float64, '/ship/rudder', lambda m: self.rec['rudder'].append(m.data), qos
        )
        self.create_subscription(Odometry, '/ship/odom', self.on_odom, qos)
        self.create_subscription(
            Clock,
            '/clock',
            lambda m: self.rec['clock'].append([m.clock.sec, m.clock.nanosec]),
            qos,
        )

    def on_state(self, m):
        t = m.twist
        self.rec['state'].append(
            [
                m.header.stamp.sec,
                m.header.stamp.nanosec,
                m.header.frame_id,
                t.linear.x,
                t.linear.y,
                t.linear.z,
                t.angular.x,
                t.angular.y,
                t.angular.z,
            ]
        )

    def on_odom(self, m):
        p, q, t = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist
        self.rec['odom'].append(
            [
                m.header.stamp.sec,
                m.header.stamp.nanosec,
                m.header.frame_id,
                m.child_frame_id,
                p.x,
                p.y,
                p.z,
                q.x,
                q.y,
                q.z,
                q.w,
                t.linear.x,
                t.linear.y,
                t.angular.z,
            ]
        )


def spin_until(node, done, timeout_s, period_s=0.05):
    """
    Spin ``node`` until ``done()`` holds after a spin (True) or ``timeout_s`` passes (False).

    ``timeout_s`` is in wall seconds; each spin waits at most ``period_s``.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=period_s)
        if done():
            return True
    return False


def finish(node, out_path, data, status=3, teardown_timeout_s=15.0):
    """
    Write ``data`` as JSON to ``out_path``, then destroy ``node`` and shut rclpy down.

    What was observed is on disk before the DDS teardown. Should the teardown hang (once in a
    loaded CI run an observer was still alive 50 s after it should have ended), a watchdog prints
    every thread's stack and ends the process after ``teardown_timeout_s`` with ``status``, the
    exit status the caller is about to return (3 if not given): the observer is a test's tool,
    its own teardown is not what a test checks.
    """
    with open(out_path, 'w') as f:
        json.dump(data, f)

    def hung():
        print(
            f'observer: DDS teardown still running after {teardown_timeout_s:g} s; '
            'exiting without it. Stacks:',
            file=sys.stderr,
            flush=True,
        )
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        os._exit(status)

    watchdog = threading.Timer(teardown_timeout_s, hung)
    watchdog.daemon = True
    watchdog.start()
    node.destroy_node()
    rclpy.try_shutdown()
    watchdog.cancel()


def service_caller(node, timeout_s):
    """
    Return a function ``call(future)`` that waits for a service call's result.

    It spins ``node`` until the future is done (returns its result) or ``timeout_s`` seconds have
    passed (RuntimeError).
    """

    def call(future):
        rclpy.spin_until_future_complete(node, future, timeout_sec=timeout_s)
        if not future.done():
            raise RuntimeError('service call timed out')
        return future.result()

    return call


def describe_parameters(client, call):
    """
    Every parameter of the node behind ``client`` (an AsyncParameterClient).

    Returns (names, {name: descriptor as a JSON-able dict: type, description, read_only,
    additional_constraints, floating_point_range, integer_range}).
    """
    names = list(call(client.list_parameters()).result.names)
    out = {}
    for d in call(client.describe_parameters(names)).descriptors:
        out[d.name] = {
            'type': d.type,
            'description': d.description,
            'read_only': d.read_only,
            'additional_constraints': d.additional_constraints,
            'floating_point_range': [[r.from_value, r.to_value] for r in d.floating_point_range],
            'integer_range': [[r.from_value, r.to_value] for r in d.integer_range],
        }
    return names, out
