r"""
The ``estimator`` node: live GPS, IMU and rudder topics in, the simulator's ship/* topics out.

``ros2 run ship_ident estimator`` (on the boat, beside the sensor drivers) or behind
``ros2 bag play my_usv.mcap``::

    ros2 run ship_ident estimator --ros-args -p gps_topic:=/fix -p imu_topic:=/imu/data \
        -p rudder_topic:=/rudder_angle -p rudder_unit:=deg -p gps_antenna_x_m:=1.2

=====================  ==========================  =============================================
topic                  type                        content
=====================  ==========================  =============================================
``gps_topic`` (in)     sensor_msgs/NavSatFix       fixes (status, position, covariance)
``imu_topic`` (in)     sensor_msgs/Imu             orientation (REP 145), rates, accelerations
``rudder_topic`` (in)  std_msgs/Float64 or         the rudder angle (``rudder_unit``,
                       sensor_msgs/JointState      ``rudder_sign``; joint ``rudder_joint``)
``gps_velocity_topic`` geometry_msgs/TwistWith-    the receiver's velocity (Doppler), ENU
(in, when set)         CovarianceStamped or        (ublox_gps ``fix_velocity``,
                       TwistStamped                nmea_navsat_driver ``vel``); the type is
                                                   that of its first publisher
``ship/state``         geometry_msgs/TwistStamped  body twist FLU: linear.x = u, linear.y = -v,
                                                   angular.z = -r; ``base_link``
``ship/rudder``        std_msgs/Float64            rudder angle delta (rad, + to starboard)
``ship/odom``          nav_msgs/Odometry           pose in ``odom`` (ENU, yaw = pi/2 - psi),
                                                   child ``base_link``, twist as ship/state, with
                                                   the filter's variances of u, v, r, x, y
``/diagnostics``       diagnostic_msgs/            fix status, sensor rates and ages, rejections
                       DiagnosticArray             by reason, the filter's innovation statistics
=====================  ==========================  =============================================

The ship/* topics are the simulator's (types, frames, reliable keep-last 100, per sample the order
``ship/rudder``, ``ship/state``, ``ship/odom``, REP 103 conversions of
:mod:`ship_ident.ros.conversions`), one sample per grid time (``rate_hz``), stamped with that
sensor time. The estimate is :class:`ship_ident.bagio.live.LiveEstimator` (the player's
``causal: true``): a sample leaves ``output_lag_s`` after its time once the GPS has reported that
far (at most ``max_wait_s`` more); nothing is published for the first ``startup_s`` (30 s) after
the first fix, while the filter converges (counted). Every extraction setting of ``ship-ident
extract`` is a parameter of the same name and default (:mod:`ship_ident.ros.sensor_params`).

Message time: the header stamp (``stamp_source: header``), which must lie within
``max_stamp_skew_s`` of the node's clock at reception; a std_msgs/Float64 rudder has no header and
takes the node's clock at reception. Behind ``ros2 bag play``, play with ``--clock`` and run the
node with ``use_sim_time:=true`` (launch/bag_replay.launch.py does).

Bad input is counted by reason on /diagnostics and never published: what
:class:`ship_ident.bagio.read.SensorDecoder` rejects (NO_FIX, NaN/Inf or out-of-range fields, a
non-unit quaternion, absurd rates, zero, repeated or out-of-order stamps, a missing rudder joint),
impossible GPS jumps, samples later than ``max_wait_s``, GPS velocities that are non-finite, of
``max_speed_mps`` or more or beyond the filter's chi-square gate, grid points in a GPS outage
longer than ``max_gps_gap_s`` (dead reckoning is bounded by it; publication resumes by itself
with the fixes), and a sensor topic published with another type (said once per type).
"""

import math
import sys
import time
from collections import Counter, deque

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Imu, JointState, NavSatFix
from std_msgs.msg import Float64

from ship_ident.bagio.estimate import NS
from ship_ident.bagio.live import LiveEstimator
from ship_ident.bagio.read import (
    FLOAT64,
    GPS_VELOCITY_TYPES,
    IMU,
    JOINTSTATE,
    NAVSATFIX,
    TWIST_COV_STAMPED,
    TWIST_STAMPED,
    SensorDecoder,
)
from ship_ident.ros import conversions as cv
from ship_ident.ros import params, runtime, sensor_params

NODE_NAME = 'estimator'
_RUDDER_TYPES = {'float64': (FLOAT64, Float64), 'jointstate': (JOINTSTATE, JointState)}
_VELOCITY_CLASSES = {TWIST_COV_STAMPED: TwistWithCovarianceStamped, TWIST_STAMPED: TwistStamped}
_LATENCY_KEEP = 2000

PARAMETERS = (
    params.ParamSpec(
        'rudder_type',
        'auto',
        "type of the rudder topic: 'float64' "
        "(std_msgs/Float64), 'jointstate' (sensor_msgs/JointState, joint "
        "rudder_joint) or 'auto' (that of its first publisher)",
        choices=('auto', 'float64', 'jointstate'),
        read_only=True,
    ),
    params.ParamSpec(
        'sensor_qos',
        'best_effort',
        "reliability of the sensor subscriptions: "
        "'best_effort' (matches every driver) or 'reliable'",
        choices=('best_effort', 'reliable'),
        read_only=True,
    ),
    params.ParamSpec(
        'qos_depth',
        100,
        'keep-last depth of the sensor subscriptions',
        range=(1, 10000),
        read_only=True,
    ),
    params.ParamSpec(
        'diagnostics_period_s',
        1.0,
        'wall seconds between /diagnostics messages',
        range=(0.05, 3600.0),
        read_only=True,
    ),
    params.ParamSpec(
        'executor',
        'events',
        "'events': rclpy's EventsExecutor (in C++, a fraction of the CPU per message; the "
        "SingleThreadedExecutor where this rclpy has none) or 'single': the "
        'SingleThreadedExecutor',
        choices=('events', 'single'),
        read_only=True,
    ),
    params.ParamSpec(
        'log_period_s', 10.0, 'sensor seconds between log lines (0 = quiet)', range=(0.0, 1.0e7)
    ),
) + sensor_params.setting_specs(prefix='as ship-ident extract and the player: ')


class EstimatorNode(Node):
    """GPS + IMU + rudder -> ship/state, ship/rudder, ship/odom (live estimate), /diagnostics."""

    def __init__(self):
        super().__init__(NODE_NAME)
        self.params = params.declare(self, PARAMETERS)
        p = self.params.values()
        self.settings = s = sensor_params.settings_from(p)
        self.events_executor = p['executor'] == 'events'  # read by runtime.run
        self.decoder = SensorDecoder(s)
        self.core = LiveEstimator(s)
        qos_out = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
        )
        rel = (
            ReliabilityPolicy.RELIABLE
            if p['sensor_qos'] == 'reliable'
            else ReliabilityPolicy.BEST_EFFORT
        )
        self._qos_in = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=p['qos_depth'], reliability=rel
        )
        self.pub_state = self.create_publisher(TwistStamped, 'ship/state', qos_out)
        self.pub_rudder = self.create_publisher(Float64, 'ship/rudder', qos_out)
        self.pub_odom = self.create_publisher(Odometry, 'ship/odom', qos_out)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(NavSatFix, s.gps_topic, self._on_gps, self._qos_in)
        self.create_subscription(Imu, s.imu_topic, self._on_imu, self._qos_in)
        self.rudder_type = None
        self.sub_rudder = None
        if p['rudder_type'] != 'auto':
            self._subscribe_rudder(p['rudder_type'])
        self.velocity_type = None  # subscribed with the type of its first publisher
        self.sub_velocity = None
        self.wrong_types = Counter()  # '<topic>: <type>' -> publishers of another type
        self._said = set()
        self.n_callback_errors = 0
        self.fix_status = None
        streams = ('gps', 'imu', 'rudder') + (('gps_velocity',) if s.gps_velocity_topic else ())
        self._arrivals = {k: deque(maxlen=200) for k in streams}  # wall times
        self._last_stamp = {}
        self._latency = deque(maxlen=_LATENCY_KEEP)  # s, message callback -> state published
        self._next_log = None
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(p['diagnostics_period_s'], self._publish_diagnostics, clock=self._steady)
        self.create_timer(0.5, self._check_graph, clock=self._steady)
        self.get_logger().info(
            f'estimating from {s.gps_topic} + {s.imu_topic} + {s.rudder_topic} '
            f'({p["rudder_type"]}) at {s.rate_hz:g} Hz, published {s.output_lag_s:g} s behind '
            f'from {s.startup_s:g} s after the first fix '
            f'(GPS antenna at {s.gps_antenna_x_m:g}, {s.gps_antenna_y_m:g} m FLU)'
            + (f', GPS velocity from {s.gps_velocity_topic}' if s.gps_velocity_topic else '')
        )

    # -- inputs ---------------------------------------------------------------------------------

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)

    def _subscribe_rudder(self, kind):
        name, cls = _RUDDER_TYPES[kind]
        self.rudder_type = name
        self.sub_rudder = self.create_subscription(
            cls, self.settings.rudder_topic, self._on_rudder, self._qos_in
        )

    def _on_gps(self, msg):
        t0 = time.perf_counter()
        self._arrivals['gps'].append(time.monotonic())
        self.fix_status = int(msg.status.status)
        out = self.decoder.gps(msg, self._now_ns())
        if out is not None:
            self._publish(self.core.gps(*out, self.decoder.gps_variance(msg)), t0)

    def _on_imu(self, msg):
        t0 = time.perf_counter()
        self._arrivals['imu'].append(time.monotonic())
        out = self.decoder.imu(msg, self._now_ns())
        if out is not None:
            self._publish(self.core.imu(*out), t0)

    def _on_rudder(self, msg):
        t0 = time.perf_counter()
        self._arrivals['rudder'].append(time.monotonic())
        out = self.decoder.rudder(self.rudder_type, msg, self._now_ns())
        if out is not None:
            self._publish(self.core.rudder(*out), t0)

    def _on_velocity(self, msg):
        t0 = time.perf_counter()
        self._arrivals['gps_velocity'].append(time.monotonic())
        out = self.decoder.gps_velocity(self.velocity_type, msg, self._now_ns())
        if out is not None:
            self._publish(self.core.gps_velocity(*out), t0)

    def _check_graph(self):
        """
        Subscribe an 'auto' rudder to its publisher's type.

        Say (once) and count a sensor topic published with another type (its messages can never
        arrive here).
        """
        s = self.settings
        rudder_types = (self.rudder_type,) if self.rudder_type else (FLOAT64, JOINTSTATE)
        checks = [
            (s.gps_topic, (NAVSATFIX,)),
            (s.imu_topic, (IMU,)),
            (s.rudder_topic, rudder_types),
        ]
        if s.gps_velocity_topic:
            vt = (self.velocity_type,) if self.velocity_type else GPS_VELOCITY_TYPES
            checks.append((s.gps_velocity_topic, vt))
        for topic, want in checks:
            try:
                infos = self.get_publishers_info_by_topic(topic)
            except Exception:     # noqa: BLE001 - the graph is only advisory
                continue
            for info in infos:
                typ = info.topic_type
                if typ in want:
                    if topic == s.rudder_topic and self.sub_rudder is None:
                        self._subscribe_rudder('float64' if typ == FLOAT64 else 'jointstate')
                        self.get_logger().info(f'{topic}: subscribed as {typ}')
                    elif topic == s.gps_velocity_topic and self.sub_velocity is None:
                        self.velocity_type = typ
                        self.sub_velocity = self.create_subscription(
                            _VELOCITY_CLASSES[typ], topic, self._on_velocity, self._qos_in
                        )
                        self.get_logger().info(f'{topic}: subscribed as {typ}')
                    continue
                key = f'{topic}: published as {typ}, expected {" or ".join(want)}'
                if key not in self._said:
                    self._said.add(key)
                    self.wrong_types[key] += 1
                    self.get_logger().error(f'{key}: its messages are ignored')

    # -- outputs --------------------------------------------------------------------------------

    def _publish(self, samples, t0):
        # every state (each after its rudder, which the identifier takes as the state arrives)
        # before any odometry: a fix that releases two states publishes both at once
        states = []
        for smp in samples:
            sec, nsec = smp.t_ns // NS, smp.t_ns % NS
            vx, vy, wz = cv.body_frd_to_flu(smp.u, smp.v, smp.r)
            state = TwistStamped()
            state.header.stamp.sec, state.header.stamp.nanosec = int(sec), int(nsec)
            state.header.frame_id = 'base_link'
            state.twist.linear.x, state.twist.linear.y, state.twist.angular.z = vx, vy, wz
            self.pub_rudder.publish(Float64(data=cv.rudder_to_ros(smp.delta)))
            self.pub_state.publish(state)
            self._latency.append(time.perf_counter() - t0)
            states.append(state)
        for smp, state in zip(samples, states):
            odom = Odometry()
            odom.header.stamp = state.header.stamp
            odom.header.frame_id = 'odom'
            odom.child_frame_id = 'base_link'
            odom.pose.pose.position.x, odom.pose.pose.position.y = cv.ned_to_enu(smp.x, smp.y)
            q = odom.pose.pose.orientation
            q.x, q.y, q.z, q.w = cv.yaw_to_quaternion(cv.heading_to_yaw(smp.psi))
            odom.twist.twist = state.twist
            cov = [0.0] * 36
            cov[0], cov[7], cov[35] = smp.sigma_u**2, smp.sigma_v**2, smp.sigma_r**2
            odom.twist.covariance = cov
            self.pub_odom.publish(odom)
            period = self.params['log_period_s']
            if period > 0 and (self._next_log is None or smp.t_ns >= self._next_log):
                self._next_log = smp.t_ns + int(period * NS)
                self.get_logger().info(
                    f'u {smp.u:6.3f} m/s  v {smp.v:6.3f} m/s  r {math.degrees(smp.r):7.3f} deg/s  '
                    f'psi {math.degrees(smp.psi):8.2f} deg  '
                    f'delta {math.degrees(smp.delta):6.2f} deg'
                )

    def rejections(self) -> Counter:
        out = Counter(self.decoder.rejected)
        out.update(self.core.rejected)
        out.update(self.wrong_types)
        return out

    def _publish_diagnostics(self):
        s = self.settings
        d = self.core.diagnostics()
        now = time.monotonic()
        kv = []

        def add(k, v):
            kv.append(KeyValue(key=k, value=str(v)))

        add('published', d['published'])
        add('output_lag_s', f'{s.output_lag_s:g}')
        add('fix_status', 'none yet' if self.fix_status is None else self.fix_status)
        level, msg = DiagnosticStatus.OK, 'estimating'
        for k, arr in self._arrivals.items():
            recent = [a for a in arr if a > now - 5.0]
            span = recent[-1] - recent[0] if len(recent) > 1 else 0.0
            rate = (len(recent) - 1) / span if span > 0 else 0.0
            age = now - arr[-1] if arr else float('inf')
            add(f'{k}_rate_hz', f'{rate:.2f}')
            add(f'{k}_age_s', f'{age:.3f}' if arr else 'never')
            if age > max(1.0, s.max_gps_gap_s if k.startswith('gps') else s.max_imu_gap_s):
                level = max(level, DiagnosticStatus.WARN)
                msg = f'{k} silent' if arr else f'no {k} message yet'
        rej = self.rejections()
        add('rejected', sum(rej.values()))
        for k, v in sorted(rej.items()):
            add(f'rejected: {k}', v)
        add('dropped', sum(d['dropped'].values()))
        for k, v in sorted(d['dropped'].items()):
            add(f'dropped: {k}', v)
        add('innovation_nis_mean', f'{d["nis_mean"]:.3f}')
        add('innovation_nis_above_13.8', d['nis_above_13.8'])
        add('innovation_n', d['nis_n'])
        if s.gps_velocity_topic:
            add('gps_velocity_type', self.velocity_type or 'no publisher yet')
            add('gps_velocity_fused', d['velocity_fused'])
            add('gps_velocity_nis_mean', f'{d["velocity_nis_mean"]:.3f}')
        add('gyro_bias_deg_s', f'{d["gyro_bias_deg_s"]:.4f}')
        add('accelerometer_aided', d['aided'])
        add('pending', d['pending'])
        add('callback_errors', self.n_callback_errors)
        if self._latency:
            lat = sorted(self._latency)
            add('latency_ms_p50', f'{lat[len(lat) // 2] * 1e3:.3f}')
            add('latency_ms_p99', f'{lat[min(len(lat) - 1, int(0.99 * len(lat)))] * 1e3:.3f}')
        if self.wrong_types:
            level, msg = DiagnosticStatus.ERROR, 'a sensor topic has another type'
        runtime.publish_status(
            self, self.pub_diag, level, 'ship_ident: estimator', msg, kv, hardware_id=s.gps_topic
        )


def main(args=None):
    """Run the node; 0 after SIGINT/SIGTERM, 2 on a bad parameter."""
    return runtime.run(NODE_NAME, EstimatorNode, args)


if __name__ == '__main__':
    sys.exit(main())
