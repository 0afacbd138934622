"""
The ``simulator`` node: a Mariner or USV maneuver published at its sample rate.

``ros2 run ship_ident simulator [--ros-args -p ship:=usv -p maneuver:=random ...]``

It steps :class:`ship_ident.maneuvers.ManeuverRun` (the pure-Python core, Fossen NED/FRD) once per
sample interval ``1/rate_hz`` and publishes each sample, converted to REP 103 by
:mod:`ship_ident.ros.conversions` (the only place where frames change):

=================  ========================  ====================================================
topic              type                      content
=================  ========================  ====================================================
``ship/state``     geometry_msgs/TwistStamped body twist (FLU): linear.x = u, linear.y = -v,
                                             angular.z = -r; frame_id ``base_link``
``ship/rudder``    std_msgs/Float64          rudder angle delta (rad, + turns to starboard)
``ship/odom``      nav_msgs/Odometry         pose in ``odom`` (ENU: x East, y North, yaw = pi/2 -
                                             psi), child ``base_link``, twist as ``ship/state``
``/clock``         rosgraph_msgs/Clock       the simulation time, when ``publish_clock`` is true
``ship/rudder_command`` std_msgs/Float64     (in, ``maneuver:=external`` only) rudder command
                                             (rad, + turns to starboard)
``/diagnostics``   diagnostic_msgs/          (``maneuver:=external`` only) 1 Hz: commands
                   DiagnosticArray           accepted, rejected by reason, timeouts
=================  ========================  ====================================================

External rudder (``maneuver:=external``): the rudder command comes from ``ship/rudder_command``
(a controller, e.g. the ``autopilot`` node) and goes through the ship's rudder servo (angle and
rate limits of the ship model; ``ship/rudder`` carries the actual rudder as for every maneuver).
The last accepted command is held; after ``command_timeout_s`` of simulation time without one the
rudder returns to zero (counted ``timeouts``, logged); a non-finite command or one beyond the
ship's rudder limit is rejected (counted by reason, logged, throttled) and the held command stays.
The core (:meth:`ship_ident.maneuvers.ManeuverRun.set_command`) holds these rules.

The topic names are relative, so in the root namespace they are ``/ship/state`` etc.; remap or
push a namespace as usual. Publishers are reliable, keep-last 100 (a subscriber that falls more
than 100 samples behind loses the oldest). For each sample the order is ``/clock``,
``ship/rudder``, ``ship/state``, ``ship/odom``: a consumer that pairs each state with the latest
rudder received before it (the identifier) pairs state t with delta(t), the pairing of a CSV row.

Time. The simulation time ``t`` of a sample is that of the CSV of ``ship-ident simulate`` (0, dt,
2 dt, ...); its header stamps are ``t`` moved to where a consumer expects them, never 0 (the unset
stamp every consumer rejects):

* ``publish_clock:=true`` (the default): sample k is stamped ``(k + 1) dt`` and ``/clock`` carries
  that stamp just before each sample, so that nodes run with ``use_sim_time:=true`` see their clock
  agree with the stamps (simulated time starts at dt, the first tick of the simulated clock);
* ``publish_clock:=false``: sample k is stamped ``T0 + k dt`` with ``T0`` this node's clock at the
  first sample (the system clock, or ``/clock`` under ``use_sim_time``), so the stamps read as the
  time of day at ``real_time_factor`` 1 and advance at ``real_time_factor`` times wall time
  otherwise.

Consumers that only difference stamps (the identifier) work either way. The node's own pacing
always uses the steady wall clock.

Pacing. Sample k is due at wall time ``start + k / (rate_hz * real_time_factor)``. A steady timer
wakes at that period (at most every 2 ms) and publishes every sample that is due, so the mean rate
holds even at a few hundred Hz of wall rate where single timer periods jitter. If the node falls
more than one wall second behind (an overloaded machine), it says so once and continues from
"now" instead of bursting. ``real_time_factor`` may be changed while running.

Start and end. With ``wait_for_subscribers_s`` > 0 the node first waits (up to that many wall
seconds, watching the subscriber counts, not sleeping blindly) until each of the three ship topics
has a subscriber (/clock is not waited for), so that a consumer started beside it sees the first
sample; past the limit it starts anyway with a warning. With ``duration_s`` > 0 it
publishes the samples t = 0, dt, ... up to duration_s (``floor(duration_s * rate_hz) + 1`` of them,
the rows ``simulate`` gives for that duration), waits until the matched reliable subscribers have
acknowledged them (at most 2 s; nothing is waited for when there is none), and exits with status 0.
With ``duration_s`` = 0 it runs until stopped. SIGINT or SIGTERM stop it cleanly (status 0). A bad
parameter value is one error line on stderr and exit status 2.
"""

import math
import sys
import time

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future

from builtin_interfaces.msg import Time
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64

from ship_ident.errors import ShipIdentError
from ship_ident.maneuvers import ManeuverRun  # the core (no rclpy); ManeuverError on bad input
from ship_ident.ros import conversions as cv
from ship_ident.ros import params, runtime

NODE_NAME = 'simulator'

PARAMETERS = (
    params.ParamSpec(
        'ship',
        'mariner',
        'ship model: the Mariner class cargo ship (Fossen 2011) or the USV',
        choices=('mariner', 'usv'),
        read_only=True,
    ),
    params.ParamSpec(
        'maneuver',
        'zigzag',
        'rudder program: zigzag angle/heading, turning circle at angle, or '
        'random multi-step excitation (keeps exciting the ship for any duration)',
        choices=('zigzag', 'turning', 'random', 'external'),
        read_only=True,
    ),
    params.ParamSpec(
        'angle_deg',
        20.0,
        'rudder angle of the maneuver (deg; zigzag and turning: the commanded '
        'angle, positive = starboard first; random: the largest step); at most the ship\'s rudder '
        'limit',
        range=(-90.0, 90.0),
        read_only=True,
    ),
    params.ParamSpec(
        'heading_deg',
        0.0,
        'zigzag heading change that reverses the rudder (deg); '
        '0 = the same as angle_deg (a 20/20 zigzag); ignored by the other maneuvers',
        range=(0.0, 180.0),
        read_only=True,
    ),
    params.ParamSpec(
        'rate_hz',
        10.0,
        'output sample rate (Hz, simulation time): one sample every 1/rate_hz s',
        range=(0.01, 1000.0),
        read_only=True,
    ),
    params.ParamSpec(
        'duration_s',
        0.0,
        'simulated seconds to publish, then exit with status 0 '
        '(samples t = 0 .. duration_s); 0 = run until stopped',
        range=(0.0, 1.0e7),
        read_only=True,
    ),
    params.ParamSpec(
        'noise',
        'none',
        'measurement noise level of Zhu et al. (2023) Eq. 20 (nlv1/2/3: k0 = ' '1/5/10 %)',
        choices=('none', 'nlv1', 'nlv2', 'nlv3'),
        read_only=True,
    ),
    params.ParamSpec(
        'seed',
        0,
        'seed of the measurement noise and the random maneuver',
        range=(0, 2**31 - 1),
        read_only=True,
    ),
    params.ParamSpec(
        'real_time_factor',
        1.0,
        'simulated seconds per wall second (10 = ten times faster than '
        'the wall clock); may be changed while running',
        range=(0.01, 10000.0),
    ),
    params.ParamSpec(
        'publish_clock',
        True,
        'publish /clock (rosgraph_msgs/Clock) = the simulation time, for '
        'use_sim_time in other nodes',
        read_only=True,
    ),
    params.ParamSpec(
        'wait_for_subscribers_s',
        0.0,
        'before the first sample, wait up to this many wall '
        'seconds until ship/state, ship/rudder and ship/odom each have a subscriber (0 = start at '
        'once)',
        range=(0.0, 3600.0),
        read_only=True,
    ),
    params.ParamSpec(
        'command_timeout_s',
        5.0,
        'external maneuver: with no rudder command for '
        'this long (simulated s) the rudder returns to zero; 0 = hold the last '
        'command forever',
        range=(0.0, 1.0e6),
        read_only=True,
    ),
    params.ParamSpec(
        'log_period_s',
        10.0,
        'simulated seconds between log lines of what is published ' '(0 = quiet)',
        range=(0.0, 1.0e7),
    ),
)

_MIN_TIMER_PERIOD_S = 0.002  # the pacing timer never wakes more often than this
_MAX_LAG_S = 1.0  # behind by more than this (wall): continue from now, do not burst
_ACK_TIMEOUT_S = 2.0  # at the end, wait at most this long for subscribers' acknowledgements
_MAX_CALLBACK_S = 0.05  # one pacing callback publishes for at most about this long (wall)


class SimulatorNode(Node):
    """Steps a :class:`~ship_ident.maneuvers.ManeuverRun` and publishes each sample (REP 103)."""

    def __init__(self):
        super().__init__(NODE_NAME)
        # raises ParamsError (a ShipIdentError) on a bad value; main() turns it into exit status 2
        self.params = params.declare(self, PARAMETERS, on_change=self._on_parameters_changed)
        p = self.params.values()

        self.run = ManeuverRun(
            ship=p['ship'],
            maneuver=p['maneuver'],
            angle_deg=p['angle_deg'],
            heading_deg=p['heading_deg'] or None,
            rate_hz=p['rate_hz'],
            noise=p['noise'],
            seed=p['seed'],
            command_timeout_s=p['command_timeout_s'],
        )
        self.rate_hz = p['rate_hz']
        # samples t = 0, dt, ..., <= duration_s: as many as simulate(duration_s=...) returns
        self.n_total = (
            (int(math.floor(p['duration_s'] * self.rate_hz + 1e-9)) + 1)
            if p['duration_s'] > 0
            else None
        )

        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
        )
        self.pub_state = self.create_publisher(TwistStamped, 'ship/state', qos)
        self.pub_rudder = self.create_publisher(Float64, 'ship/rudder', qos)
        self.pub_odom = self.create_publisher(Odometry, 'ship/odom', qos)
        self.pub_clock = (
            self.create_publisher(ClockMsg, '/clock', qos) if p['publish_clock'] else None
        )

        self.n_callback_errors = 0
        self._timeouts_logged = 0
        if self.run.maneuver == 'external':
            self.create_subscription(Float64, 'ship/rudder_command', self._on_command, 10)
            self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
            self.create_timer(
                1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME)
            )

        self.published = 0  # samples published so far
        self._last_t = 0.0  # t of the last sample published
        self._stamp_offset_ns = 0  # header stamp - simulation time, ns (set at the first sample)
        self.finished = Future()  # done when the last sample of duration_s is out
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._wall0 = None  # monotonic time at which sample `self._k0` was due
        self._k0 = 0
        self._next_log_t = 0.0
        self._lag_warned = False
        self._started_wall = None
        self._timer = None
        self._wait_deadline = time.monotonic() + p['wait_for_subscribers_s']
        if p['wait_for_subscribers_s'] > 0:
            self.get_logger().info(
                f'waiting up to {p["wait_for_subscribers_s"]:g} s for subscribers'
            )
            self._wait_timer = self.create_timer(
                0.01, self._wait_for_subscribers, clock=self._steady
            )
        else:
            self._start()

    # -- start and pacing -----------------------------------------------------------------------

    def _sample_publishers(self):
        return [
            pub for pub in (self.pub_state, self.pub_rudder, self.pub_odom, self.pub_clock) if pub
        ]

    def _wait_for_subscribers(self):
        # the three ship topics; /clock is optional (only use_sim_time consumers subscribe to it)
        ready = all(
            pub.get_subscription_count() > 0
            for pub in (self.pub_state, self.pub_rudder, self.pub_odom)
        )
        if ready or time.monotonic() >= self._wait_deadline:
            if not ready:
                self.get_logger().warning('no subscriber on every topic yet; starting anyway')
            self.destroy_timer(self._wait_timer)
            self._start()

    def _start(self):
        p = self.params.values()
        heading = p['heading_deg'] or p['angle_deg']
        maneuver = {
            'zigzag': f'{p["angle_deg"]:g}/{heading:g} zigzag',
            'turning': f'{p["angle_deg"]:g} deg turning circle',
            'random': f'random rudder steps up to {p["angle_deg"]:g} deg',
            'external': 'rudder from ship/rudder_command (timeout '
            f'{p["command_timeout_s"]:g} s)',
        }[p['maneuver']]
        until = f'{p["duration_s"]:g} s' if self.n_total else 'until stopped'
        self.get_logger().info(
            f'{p["ship"]}: {maneuver}, {self.rate_hz:g} Hz, noise {p["noise"]}, seed {p["seed"]}, '
            f'{until}, {p["real_time_factor"]:g}x real time'
        )
        self._started_wall = time.monotonic()
        if self.pub_clock is not None:
            self._stamp_offset_ns = int(round(1e9 / self.rate_hz))
        else:
            self._stamp_offset_ns = self.get_clock().now().nanoseconds
        self._anchor(self._started_wall)
        self._publish_due()
        self._make_timer()

    def _anchor(self, now: float) -> None:
        """Sample `self.published` is due at wall time `now`."""
        self._wall0, self._k0 = now, self.published

    def _wall_rate(self) -> float:
        return self.rate_hz * self.params['real_time_factor']

    def _make_timer(self):
        if self._timer is not None:
            self.destroy_timer(self._timer)
        period = max(1.0 / self._wall_rate(), _MIN_TIMER_PERIOD_S)
        self._timer = self.create_timer(period, self._publish_due, clock=self._steady)

    def _on_parameters_changed(self, changed):
        if 'real_time_factor' in changed and self._timer is not None:
            self._anchor(time.monotonic())  # keep the samples so far, continue at the new pace
            self._make_timer()
            self.get_logger().info(f'real_time_factor = {changed["real_time_factor"]:g}')

    def _publish_due(self):
        if self.finished.done():
            return
        now = time.monotonic()
        due = self._k0 + int(math.floor((now - self._wall0) * self._wall_rate())) + 1
        if self.n_total is not None:
            due = min(due, self.n_total)
        lag_s = (due - self.published) / self._wall_rate()
        if lag_s > _MAX_LAG_S:
            if not self._lag_warned:
                self.get_logger().warning(
                    f'cannot keep {self._wall_rate():g} samples per wall second; continuing from '
                    'now '
                    f'(real_time_factor is too high for this machine)'
                )
                self._lag_warned = True
            self._anchor(now)
            due = self.published + 1
        first = self.published
        while self.published < due:
            self._publish(self.run.step())
            self.published += 1
            if self.run.maneuver == 'external':
                self._check_timeouts()
            # a bounded callback: the executor (and with it a SIGINT/SIGTERM or a parameter change)
            # is served at least every _MAX_CALLBACK_S; what is left is due at the next wake-up
            if (self.published - first) % 32 == 0 and time.monotonic() - now > _MAX_CALLBACK_S:
                break
        if self.n_total is not None and self.published >= self.n_total:
            self.destroy_timer(self._timer)
            self._timer = None
            wall = time.monotonic() - self._started_wall
            self.get_logger().info(
                f'published {self.published} samples (t = 0 .. {self._last_t:g} s) in '
                f'{wall:.2f} s wall'
            )
            self.finished.set_result(True)

    # -- external rudder --------------------------------------------------------------------------

    def _on_command(self, msg: Float64):
        reason = self.run.set_command(cv.rudder_from_ros(msg.data))
        if reason != 'accepted':
            self.get_logger().warning(
                f'rudder command {msg.data!r} rejected ({reason}; the limit is '
                f'±{math.degrees(self.run.model.max_rudder):g} deg = '
                f'{self.run.model.max_rudder:.4f} rad); holding {self.run.held_command:.4f} rad',
                throttle_duration_sec=5.0,
            )

    def _check_timeouts(self):
        n = self.run.command_counts['timeouts']
        if n > self._timeouts_logged:
            self._timeouts_logged = n
            self.get_logger().warning(
                f'no rudder command for {self.run.command_timeout_s:g} s: rudder to zero '
                f'(timeouts so far: {n})'
            )

    def _publish_diagnostics(self):
        counts = self.run.command_counts
        kv = [
            KeyValue(key='commands_accepted', value=str(counts['accepted'])),
            KeyValue(key='rejected.nonfinite', value=str(counts['nonfinite'])),
            KeyValue(key='rejected.out_of_range', value=str(counts['out_of_range'])),
            KeyValue(key='timeouts', value=str(counts['timeouts'])),
            KeyValue(key='held_command', value=f'{self.run.held_command:.6g}'),
            KeyValue(key='callback_errors', value=str(self.n_callback_errors)),
        ]
        bad = counts['nonfinite'] + counts['out_of_range'] + counts['timeouts']
        runtime.publish_status(
            self,
            self.pub_diag,
            DiagnosticStatus.WARN if bad else DiagnosticStatus.OK,
            f'{self.get_name()}: rudder command',
            'rudder from ship/rudder_command',
            kv,
        )

    # -- messages -------------------------------------------------------------------------------

    def _publish(self, s):
        """Publish one core sample ``s`` (t u v r psi x y delta, NED/FRD) as REP 103 messages."""
        ns = self._stamp_offset_ns + int(round(s.t * 1e9))  # integer ns: exact at the time of day
        stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        self._last_t = s.t
        if self.pub_clock is not None:
            self.pub_clock.publish(ClockMsg(clock=stamp))
        # the rudder before the state: a consumer pairing each state with the latest rudder
        # received before it (the identifier) then pairs state t with delta(t), as the CSV rows do
        self.pub_rudder.publish(Float64(data=cv.rudder_to_ros(s.delta)))

        vx, vy, wz = cv.body_frd_to_flu(s.u, s.v, s.r)
        state = TwistStamped()
        state.header.stamp = stamp
        state.header.frame_id = 'base_link'
        state.twist.linear.x, state.twist.linear.y, state.twist.angular.z = vx, vy, wz
        self.pub_state.publish(state)

        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'odom'
        odom.child_frame_id = 'base_link'
        odom.pose.pose.position.x, odom.pose.pose.position.y = cv.ned_to_enu(s.x, s.y)
        q = odom.pose.pose.orientation
        q.x, q.y, q.z, q.w = cv.yaw_to_quaternion(cv.heading_to_yaw(s.psi))
        odom.twist.twist = state.twist
        self.pub_odom.publish(odom)

        period = self.params['log_period_s']
        if period > 0 and s.t >= self._next_log_t - 1e-9:
            self._next_log_t = s.t + period
            self.get_logger().info(
                f't {s.t:8.1f} s  u {s.u:7.3f} m/s  v {s.v:7.3f} m/s  r {math.degrees(s.r):7.3f} '
                'deg/s  '
                f'psi {math.degrees(s.psi):8.2f} deg  delta {math.degrees(s.delta):6.2f} deg  '
                f'N {s.x:9.1f} m  E {s.y:9.1f} m'
            )

    def wait_for_acknowledgements(self, timeout_s: float = _ACK_TIMEOUT_S) -> bool:
        """
        Return True when every matched reliable subscriber has acknowledged every sample.

        The wait is bounded.
        """
        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in self._sample_publishers():
            left = max(0.0, deadline - time.monotonic())
            if pub.get_subscription_count() > 0:
                ok = pub.wait_for_all_acked(Duration(seconds=left)) and ok
        return ok


def main(args=None):
    """
    Run the node; returns the exit status (0 done or stopped by SIGINT/SIGTERM, 2 bad input).

    Signals are handled here rather than by rclpy's handlers: SIGINT or SIGTERM sets a flag that
    the spin loop (``spin_once`` with a 0.1 s timeout) checks, so the node is always destroyed and
    rclpy shut down in order, whatever the executor was doing when the signal came.
    """
    rc = 0
    node = None
    # before rclpy.init (asked to install no handlers of its own, it leaves these alone): a signal
    # during the init is honoured right after it. Until here, ship_ident.ros's start-up handlers
    # made a signal during the imports a clean exit 0.
    stop, previous = runtime.install_stop_handlers()
    if not runtime.init_or_report(NODE_NAME, args, previous):
        return 2
    try:
        if stop:
            return 0
        node = runtime.construct(SimulatorNode)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop and not node.finished.done():
            executor.spin_once(timeout_sec=0.1)
        if node.finished.done():
            node.wait_for_acknowledgements()
        executor.shutdown()
    except ShipIdentError as exc:
        print(f'{NODE_NAME}: error: {exc}', file=sys.stderr)
        rc = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        runtime.restore_handlers(previous)
    return rc


if __name__ == '__main__':
    sys.exit(main())
