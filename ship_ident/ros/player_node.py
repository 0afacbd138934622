"""
The ``player`` node: replays a bag of GPS, IMU and rudder messages.

It publishes what the ``simulator`` publishes, estimated from them.

``ros2 run ship_ident player --ros-args -p bag_path:=bags/usv_zigzag_15 -p rate:=5.0``

At start-up the node reads the bag (rosbag2 mcap/sqlite3 directory, bare ``.mcap`` file or ROS 1
``.bag``; :mod:`ship_ident.bagio.read`) and runs the extraction of ``ship-ident extract`` with the
same settings (:mod:`ship_ident.bagio.estimate`; every setting is a parameter of the same name),
which keeps only arrays of numbers. It then replays the bag's timeline, scaled by ``rate``, reading
the raw messages from the bag again as it goes (memory does not grow with the bag's length):

=====================  ========================  ================================================
topic                  type                      content
=====================  ========================  ================================================
``ship/state``         geometry_msgs/TwistStamped the estimated body twist (FLU): linear.x = u,
                                                 linear.y = -v, angular.z = -r; ``base_link``
``ship/rudder``        std_msgs/Float64          the rudder angle delta (rad, + to starboard)
``ship/odom``          nav_msgs/Odometry         pose in ``odom`` (ENU, yaw = pi/2 - psi), child
                                                 ``base_link``, twist as ``ship/state``
``/clock``             rosgraph_msgs/Clock       the replayed bag time (``publish_clock``)
the bag's sensor       as in the bag             the accepted raw messages (``republish_raw``)
topics (``/gps/fix``,
``/imu/data``, ...)
=====================  ========================  ================================================

The three ``ship/*`` topics are exactly the simulator's (types, frames, QoS reliable (keep-last
1000 here, so that ``rate: 0`` can run ahead of the acknowledgements; the simulator's 100), REP
103 conversions from :mod:`ship_ident.ros.conversions`, per sample the order ``/clock``,
``ship/rudder``, ``ship/state``, ``ship/odom``), so the identifier cannot tell the two apart. One
estimated sample is published per grid point (``rate_hz``), stamped with its grid time on the bag's
clock (``time_origin: bag``) or with the CSV's ``t`` (``time_origin: zero``, the simulator's
convention: t = 0 at the bag's first whole second).

What is published from bad data: nothing. Fixes with NO_FIX, NaN fields or impossible jumps, bad
IMU or rudder messages are not republished, and grid points inside a gap of good fixes (more than
``max_gps_gap_s``) are not published either; the counts are logged at start-up.

Estimate. By default the published samples are those of ``ship-ident extract`` for the same bag
(Kalman filter + RTS smoother: they use the whole bag, possible because it is a replay): the
player's ``ship/state`` equals the CSV. With ``causal: true`` they are the live estimate of
:mod:`ship_ident.bagio.live` (data stamped up to ``output_lag_s`` after each grid time): exactly
what the ``estimator`` node publishes when the same messages reach it (``ros2 bag play``).

Timing. Event k (a raw message at its log time, a sample at its grid time) is due at wall time
``start + (t_k - t_first) / rate``; a steady timer (at most every 2 ms) publishes what is due.
``rate: 0`` replays as fast as the consumer keeps up: it waits for a subscriber on ``ship/state``,
publishes at most ``max_samples_per_s`` samples per wall second, and keeps at most
``max_unacked_samples`` (400) unacknowledged by the reliable subscribers (checked every 20
samples; when that many are out it waits, at most 1 s, for the acknowledgements, which Fast DDS
sends on its writers' heartbeats, about once a second: about 300 samples a second with a 100 Hz IMU
republished, where a wait every 20 samples gave 20). ``start_offset_s`` skips the first seconds of
the bag; ``loop`` replays it again and again, each pass shifted in time by the
bag's length plus 1 s (rounded up to whole grid intervals), so that stamps and /clock keep
increasing and the samples stay on the grid (the 1 s is a gap no transition bridges). Without
``loop`` the node exits with status 0 after the last message (having waited at most 2 s for
acknowledgements). A bad bag or parameter is one error line and exit status 2. SIGINT or SIGTERM
stop it cleanly at any moment (status 0), also while it reads the bag.
"""

import importlib
import math
import sys
import time

import numpy as np
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from builtin_interfaces.msg import Time
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64

from ship_ident.bagio.estimate import NS, estimate
from ship_ident.bagio.read import (
    GPS_VELOCITY_TYPES,
    SensorDecoder,
    check_topics,
    open_bag,
    read_sensors,
)
from ship_ident.errors import ShipIdentError
import ship_ident.ros as ship_ident_ros
from ship_ident.ros import conversions as cv
from ship_ident.ros import params, runtime, sensor_params

NODE_NAME = 'player'

_MIN_TIMER_PERIOD_S = 0.002
_MAX_LAG_S = 1.0
_ACK_TIMEOUT_S = 2.0
_MAX_CALLBACK_S = 0.05  # one pacing callback publishes for at most about this long (wall)
# rate 0 flow control: at most max_unacked_samples published and not yet acknowledged by every
# reliable subscriber (checked without blocking every _ACK_CHECK_EVERY samples; blocking, at most
# 1 s, once the window is full). Fast DDS acknowledges on its writers' heartbeats, which come about
# once a second unless piggybacked, so a blocking wait every 20 samples (as before) paced rate 0 at
# about 20 samples per second. The histories are deep enough to hold a full window: the samples'
# _SAMPLE_DEPTH, the raw topics' _RAW_DEPTH (a 100 Hz IMU sends 10 messages per 10 Hz sample).
_ACK_CHECK_EVERY = 20
_SAMPLE_DEPTH = 1000
_RAW_DEPTH = 10000
_LOOP_GAP_NS = NS


PARAMETERS = (
    params.ParamSpec(
        'bag_path',
        '',
        'the bag to replay: rosbag2 directory (mcap or sqlite3), bare .mcap file '
        'or ROS 1 .bag (required)',
        read_only=True,
        constraints='required: the path of a rosbag2 directory (mcap or sqlite3 storage), '
        'a bare .mcap file or a ROS 1 .bag',
    ),
    params.ParamSpec(
        'rate',
        1.0,
        'replay speed: bag seconds per wall second (5 = five times real time); '
        '0 = as fast as the consumer keeps up',
        range=(0.0, 10000.0),
    ),
    params.ParamSpec(
        'loop', False, 'replay the bag again and again (stamps keep increasing)', read_only=True
    ),
    params.ParamSpec(
        'start_offset_s',
        0.0,
        'skip this many seconds at the start of the bag',
        range=(0.0, 1.0e7),
        read_only=True,
    ),
    params.ParamSpec(
        'publish_clock',
        True,
        'publish /clock = the replayed bag time, for use_sim_time',
        read_only=True,
    ),
    params.ParamSpec(
        'republish_raw',
        True,
        'republish the accepted raw sensor messages on their bag topics',
        read_only=True,
    ),
    params.ParamSpec(
        'causal',
        False,
        'publish the live estimate (what the estimator node publishes from '
        'the same messages: output_lag_s behind) instead of the smoother that ship-ident '
        'extract uses',
        read_only=True,
    ),
    params.ParamSpec(
        'time_origin',
        'bag',
        "stamps: 'bag' = the bag's clock; 'zero' = seconds from the bag's "
        "first whole second (the CSV's t, the simulator's convention)",
        choices=('bag', 'zero'),
        read_only=True,
    ),
    params.ParamSpec(
        'wait_for_subscribers_s',
        0.0,
        'before the first message, wait up to this many wall '
        'seconds for a subscriber on every ship/* topic (0 = start at once)',
        range=(0.0, 3600.0),
        read_only=True,
    ),
    params.ParamSpec(
        'max_samples_per_s',
        500.0,
        'rate 0 only: at most this many estimated samples per ' 'wall second',
        range=(1.0, 100000.0),
    ),
    params.ParamSpec(
        'max_unacked_samples',
        400,
        'rate 0 only: at most this many samples published and not yet acknowledged by every '
        'reliable subscriber; then wait (at most 1 s) for the acknowledgements (20 = a wait every '
        '20 samples, the flow control before 2026-12-17)',
        range=(20, 900),
    ),
    params.ParamSpec(
        'log_period_s', 10.0, 'bag seconds between log lines (0 = quiet)', range=(0.0, 1.0e7)
    ),
) + sensor_params.setting_specs()


def _msg_class(msgtype: str):
    pkg, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def to_ros(obj, cls):
    """Convert a rosbags message (ROS 1 or 2) to an rclpy message of ``cls``, field by field."""
    msg = cls()
    for name in cls.get_fields_and_field_types():
        if not hasattr(obj, name):
            continue  # e.g. ROS 1 Header.seq has no place here
        val = getattr(obj, name)
        cur = getattr(msg, name)
        if hasattr(cur, 'get_fields_and_field_types'):
            setattr(msg, name, to_ros(val, type(cur)))
        elif isinstance(val, np.ndarray):
            setattr(
                msg,
                name,
                np.asarray(val, dtype=cur.dtype) if isinstance(cur, np.ndarray) else val.tolist(),
            )
        elif isinstance(val, list) and val and hasattr(val[0], '__msgtype__'):
            sub = _msg_class(val[0].__msgtype__)
            setattr(msg, name, [to_ros(v, sub) for v in val])
        else:
            setattr(msg, name, val)
    return msg


def _time(ns: int) -> Time:
    return Time(sec=int(ns // NS), nanosec=int(ns % NS))


class PlayerNode(Node):
    """Replays a bag and publishes the estimated ship state as the simulator does."""

    def __init__(self):
        super().__init__(NODE_NAME)
        self.params = params.declare(self, PARAMETERS, on_change=self._on_parameters_changed)
        p = self.params.values()
        self.settings = sensor_params.settings_from(p)
        path = p['bag_path']
        if not path:
            raise ShipIdentError(
                "parameter 'bag_path' is required: the bag to replay " "(-p bag_path:=DIR_OR_FILE)"
            )
        t_load = time.monotonic()
        log = read_sensors(path, self.settings)
        self.result = estimate(log, causal=p['causal'])
        shift = -self.result.t_origin_ns if p['time_origin'] == 'zero' else 0
        self._stamp_shift = shift
        self._build_events(path, log, p)
        self.get_logger().info(
            f'{path}: {self.result.summary()}; replaying {self.n_samples} estimated samples'
            f'{f" and up to {self.n_raw} raw messages" if p["republish_raw"] else ""} at rate '
            f'{p["rate"]:g}'
            f'{" (as fast as the consumer keeps up)" if p["rate"] == 0 else ""}'
            f'{", looping" if p["loop"] else ""} (loaded in {time.monotonic() - t_load:.2f} s)'
        )

        qos, raw_qos = (
            QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=d, reliability=ReliabilityPolicy.RELIABLE
            )
            for d in (_SAMPLE_DEPTH, _RAW_DEPTH)
        )
        self.pub_state = self.create_publisher(TwistStamped, 'ship/state', qos)
        self.pub_rudder = self.create_publisher(Float64, 'ship/rudder', qos)
        self.pub_odom = self.create_publisher(Odometry, 'ship/odom', qos)
        self.pub_clock = (
            self.create_publisher(ClockMsg, '/clock', QoSProfile(depth=10))
            if p['publish_clock']
            else None
        )
        self.pub_raw = {}
        if p['republish_raw']:
            for topic, msgtype in self.raw_types.items():
                self.pub_raw[topic] = self.create_publisher(_msg_class(msgtype), topic, raw_qos)

        self.finished = Future()
        self.published_samples = 0
        self._pass = 0
        self._last_clock = -1
        self._next_log_ns = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = None
        self._lag_warned = False
        self._since_ack = 0
        self._wait_deadline = time.monotonic() + p['wait_for_subscribers_s']
        if p['wait_for_subscribers_s'] > 0 or p['rate'] == 0:
            if p['rate'] == 0 and p['wait_for_subscribers_s'] == 0:
                self._wait_deadline = float('inf')  # rate 0 needs a consumer to keep up with
            self._wait_timer = self.create_timer(
                0.01, self._wait_for_subscribers, clock=self._steady
            )
        else:
            self._start()

    # -- the timeline ---------------------------------------------------------------------------

    def _build_events(self, path, log, p):
        """
        Build the pass's timeline.

        Raw messages streamed from the bag (never all in memory) merged with the estimated
        samples (arrays); ``self._next`` is the next event (t_ns, kind, payload), kind 0 a raw
        message, 1 a sample.
        """
        s = self.settings
        res = self.result
        self._path = path
        self._keep_fix = set(int(t) for t in res.gps_keep_ns)
        with open_bag(path) as bag:
            types = check_topics(bag, s)
            vtype = (
                bag.require(s.gps_velocity_topic, GPS_VELOCITY_TYPES, 'GPS velocity')
                if s.gps_velocity_topic
                else None
            )
        self.raw_types = {
            s.gps_topic: types['gps'],
            s.imu_topic: types['imu'],
            s.rudder_topic: types['rudder'],
        }
        if vtype is not None:
            self.raw_types[s.gps_velocity_topic] = vtype
        self._classes = {t: _msg_class(m) for t, m in self.raw_types.items()}
        self._republish = bool(p['republish_raw'])
        self._start_ns = int(log.start_ns) + int(round(p['start_offset_s'] * NS))
        self._g0 = int(np.searchsorted(res.grid_ns, self._start_ns, side='left'))
        self.n_samples = len(res.grid_ns) - self._g0
        if self.n_samples <= 0:
            tr = res.traj
            raise ShipIdentError(
                f'{path}: nothing to replay after start_offset_s = {p["start_offset_s"]:g} s '
                f'(the estimate covers {tr.t[0]:.1f}-{tr.t[-1]:.1f} s of the bag)'
            )
        self.n_raw = sum(log.counts.get(k, 0) for k in ('gps', 'imu', 'rudder', 'gps_velocity'))
        # a pass is shifted by the bag's length + 1 s, rounded up to whole grid intervals
        dt_ns = int(round(NS / s.rate_hz))
        last = max(int(log.end_ns), int(res.grid_ns[-1]))
        span = last - self._start_ns + _LOOP_GAP_NS
        self.period_ns = -(-span // dt_ns) * dt_ns
        self._raw_gen = None
        self._rewind()

    def _raw_messages(self):
        """
        Yield the accepted raw messages at or after the start, in log-time order.

        They are decoded exactly as read_sensors did (a fresh decoder per pass; messages before
        the start are decoded too).
        """
        s = self.settings
        dec = SensorDecoder(s)
        rtype = self.raw_types[s.rudder_topic]
        vt = s.gps_velocity_topic
        topics = [s.gps_topic, s.imu_topic, s.rudder_topic] + ([vt] if vt else [])
        with open_bag(self._path) as bag:
            for m in bag.iter_messages(topics):
                if vt and m.topic == vt:
                    ok = dec.gps_velocity(self.raw_types[vt], m.msg, m.log_ns) is not None
                elif m.topic == s.gps_topic:
                    ok = dec.gps(m.msg, m.log_ns)
                    ok = ok is not None and int(ok[0]) in self._keep_fix
                elif m.topic == s.imu_topic:
                    ok = dec.imu(m.msg, m.log_ns) is not None
                else:
                    ok = dec.rudder(rtype, m.msg, m.log_ns) is not None
                if ok and m.log_ns >= self._start_ns:
                    yield int(m.log_ns), (m.topic, m.msg)

    def _rewind(self):
        if self._raw_gen is not None:
            self._raw_gen.close()
        self._raw_gen = self._raw_messages() if self._republish else None
        self._raw_next = next(self._raw_gen, None) if self._raw_gen is not None else None
        self._g = self._g0
        self._pick()

    def _pick(self):
        """
        Set ``self._next`` to the earlier of the next raw message and the next sample.

        The raw message comes first on ties.
        """
        res = self.result
        g = (int(res.grid_ns[self._g]), 1, self._g) if self._g < len(res.grid_ns) else None
        r = (self._raw_next[0], 0, self._raw_next[1]) if self._raw_next is not None else None
        if r is not None and (g is None or r[0] <= g[0]):
            self._next = r
        else:
            self._next = g

    def _pop(self):
        ev = self._next
        if ev[1] == 0:
            self._raw_next = next(self._raw_gen, None)
        else:
            self._g += 1
        self._pick()
        return ev

    def close(self):
        if getattr(self, '_raw_gen', None) is not None:
            self._raw_gen.close()
            self._raw_gen = None

    # -- start and pacing -----------------------------------------------------------------------

    def _sample_publishers(self):
        return [self.pub_state, self.pub_rudder, self.pub_odom]

    def _wait_for_subscribers(self):
        pubs = (
            [self.pub_state] if self._wait_deadline == float('inf') else self._sample_publishers()
        )
        ready = all(pub.get_subscription_count() > 0 for pub in pubs)
        if ready or time.monotonic() >= self._wait_deadline:
            if not ready:
                self.get_logger().warning(
                    'no subscriber on every ship/* topic yet; starting anyway'
                )
            self.destroy_timer(self._wait_timer)
            self._start()

    def _start(self):
        self._started_wall = time.monotonic()
        self._anchor(self._started_wall)
        self._make_timer()
        self._publish_due()

    def _anchor(self, now):
        """Anchor the timeline: the next event is due at wall time ``now``."""
        self._wall0 = now
        self._t0 = self._event_time()

    def _event_time(self):
        return self._next[0] + self._pass * self.period_ns

    def _make_timer(self):
        if self._timer is not None:
            self.destroy_timer(self._timer)
        rate = self.params['rate']
        period = (
            _MIN_TIMER_PERIOD_S if rate == 0 else max(_MIN_TIMER_PERIOD_S, min(0.02, 0.02 / rate))
        )
        self._timer = self.create_timer(period, self._publish_due, clock=self._steady)

    def _on_parameters_changed(self, changed):
        if 'rate' in changed and self._timer is not None:
            self._anchor(time.monotonic())
            self._make_timer()
            self.get_logger().info(f'rate = {changed["rate"]:g}')

    def _publish_due(self):
        if self.finished.done():
            return
        rate = self.params['rate']
        now = time.monotonic()
        if rate == 0:
            budget = max(1, int(self.params['max_samples_per_s'] * _MIN_TIMER_PERIOD_S + 0.999))
            horizon = None
        else:
            horizon = self._t0 + int((now - self._wall0) * rate * NS)
            if horizon - self._event_time() > _MAX_LAG_S * rate * NS:
                if not self._lag_warned:
                    self.get_logger().warning(
                        f'cannot keep rate {rate:g} on this machine; continuing from now'
                    )
                    self._lag_warned = True
                self._anchor(now)
                horizon = self._t0
            budget = None
        sent = 0
        events = 0
        while not self.finished.done():
            t = self._event_time()
            if horizon is not None and t > horizon:
                break
            # a bounded callback (the executor, signals and parameter changes are served at least
            # every _MAX_CALLBACK_S); what is left is due at the next wake-up
            events += 1
            if events % 32 == 0 and time.monotonic() - now > _MAX_CALLBACK_S:
                break
            kind = self._next[1]
            if budget is not None and kind == 1:
                if sent >= budget:
                    break
                if self._since_ack >= self.params['max_unacked_samples']:
                    self._wait_acks(1.0)
                    self._since_ack = 0
                elif self._since_ack and self._since_ack % _ACK_CHECK_EVERY == 0:
                    if self._wait_acks(0.0):
                        self._since_ack = 0
            self._publish_event(t, self._pop())
            if kind == 1:
                sent += 1
                self._since_ack += 1
            if self._next is None:
                self._end_of_pass()

    def _end_of_pass(self):
        if self.params['loop']:
            self._pass += 1
            self._rewind()
            self.get_logger().info(f'loop: pass {self._pass + 1}')
            return
        self._next = (0, 1, None)  # keeps _event_time() defined; nothing more is published
        self.destroy_timer(self._timer)
        self._timer = None
        self.get_logger().info(
            f'published {self.published_samples} estimated samples in '
            f'{time.monotonic() - self._started_wall:.2f} s wall; end of bag'
        )
        self.finished.set_result(True)

    # -- messages -------------------------------------------------------------------------------

    def _publish_event(self, t_ns, ev):
        stamp_ns = t_ns + self._stamp_shift
        if self.pub_clock is not None and stamp_ns > self._last_clock:
            self.pub_clock.publish(ClockMsg(clock=_time(stamp_ns)))
            self._last_clock = stamp_ns
        if ev[1] == 0:
            topic, raw = ev[2]
            pub = self.pub_raw.get(topic)
            if pub is None:
                return
            msg = to_ros(raw, self._classes[topic])
            if hasattr(msg, 'header'):
                shift = self._stamp_shift + self._pass * self.period_ns
                if shift:
                    orig = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
                    msg.header.stamp = _time(orig + shift)
            pub.publish(msg)
            return
        k = ev[2]
        tr = self.result.traj
        u, v, r, psi, x, y, delta = (
            float(tr.u[k]),
            float(tr.v[k]),
            float(tr.r[k]),
            float(tr.psi[k]),
            float(tr.x[k]),
            float(tr.y[k]),
            float(tr.delta[k]),
        )
        stamp = _time(stamp_ns)
        vx, vy, wz = cv.body_frd_to_flu(u, v, r)
        state = TwistStamped()
        state.header.stamp = stamp
        state.header.frame_id = 'base_link'
        state.twist.linear.x, state.twist.linear.y, state.twist.angular.z = vx, vy, wz
        self.pub_rudder.publish(
            Float64(data=cv.rudder_to_ros(delta))
        )  # before the state, as the simulator
        self.pub_state.publish(state)
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'odom'
        odom.child_frame_id = 'base_link'
        odom.pose.pose.position.x, odom.pose.pose.position.y = cv.ned_to_enu(x, y)
        q = odom.pose.pose.orientation
        q.x, q.y, q.z, q.w = cv.yaw_to_quaternion(cv.heading_to_yaw(psi))
        odom.twist.twist = state.twist
        self.pub_odom.publish(odom)
        self.published_samples += 1
        period = self.params['log_period_s']
        if period > 0 and (self._next_log_ns is None or t_ns >= self._next_log_ns):
            self._next_log_ns = t_ns + int(period * NS)
            self.get_logger().info(
                f'bag t {(t_ns - self.result.t_origin_ns) / NS:8.1f} s  u {u:6.3f} m/s  v '
                f'{v:6.3f} m/s  '
                f'r {math.degrees(r):7.3f} deg/s  psi {math.degrees(psi):8.2f} deg  delta '
                f'{math.degrees(delta):6.2f} deg'
            )

    def _wait_acks(self, timeout_s):
        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in self._sample_publishers() + list(self.pub_raw.values()):
            left = max(0.0, deadline - time.monotonic())
            if pub.get_subscription_count() > 0:
                ok = pub.wait_for_all_acked(Duration(seconds=left)) and ok
        return ok


class _Stop(ship_ident_ros.StopSignal):
    """
    Signal a SIGINT or SIGTERM received while the node is being built.

    That is while it reads the bag, which may take a while.
    """


def main(args=None):
    """
    Run the node; returns the exit status (0 done or stopped by SIGINT/SIGTERM, 2 bad input).

    Signals are handled here rather than by rclpy's handlers (as in the simulator): from the start
    of ``main()`` SIGINT and SIGTERM set a flag that the spin loop (``spin_once``, 0.1 s timeout)
    checks, so the node is always destroyed and rclpy shut down in order; while the node is being
    built (the bag is read and estimated) the signal ends that at once. Before ``main()`` (the
    imports), ship_ident.ros's start-up handlers make a signal a clean exit 0.
    """
    building = [False]

    def end_building(signum):
        if building[0]:
            building[0] = False
            raise _Stop

    # before rclpy.init, which (asked to install no handlers of its own) leaves these alone
    stop, previous = runtime.install_stop_handlers(also=end_building)
    if not runtime.init_or_report(NODE_NAME, args, previous):
        return 2
    rc = 0
    node = None
    try:
        if not stop:
            building[0] = True
            try:
                node = runtime.construct(PlayerNode)
            finally:
                building[0] = False
        if node is not None and not stop:
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            while not stop and not node.finished.done():
                executor.spin_once(timeout_sec=0.1)
            if node.finished.done() and not stop:
                node._wait_acks(_ACK_TIMEOUT_S)
            executor.shutdown()
    except _Stop:
        pass
    except ExternalShutdownException:
        pass
    except ShipIdentError as exc:
        print(f'{NODE_NAME}: error: {exc}', file=sys.stderr)
        rc = 2
    finally:
        building[0] = False
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
        runtime.restore_handlers(previous)
    return rc


if __name__ == '__main__':
    sys.exit(main())
