"""
Fault driver: publishes adversarial streams to a node under test and records what it does.

    python driver.py PLAN.json OUT.json [--timeout S]

Runs in a process of its own (the pytest process never starts DDS); start it with
``ros_testing.ros_env()``. It publishes on /ship/state (geometry_msgs/TwistStamped, FLU),
/ship/rudder (std_msgs/Float64) and /ship/odom (nav_msgs/Odometry) — as the simulator does — and
listens on /ship/prediction (three subscriptions: reliable, best effort, and an incompatible
reliable + transient-local one) and /diagnostics.

The good data come from the Mariner (or USV) core simulator
(:class:`ship_ident.maneuvers.ManeuverRun`), published in the simulator's order (rudder, state,
odom) with stamps ``k * dt`` (+ a shift) at ``rate_hz`` wall samples per second. The bad values are
drawn with hypothesis (``st.floats(..., allow_subnormal=False)``, a fixed seed per phase) so that
every field sees NaN, +-Inf, huge and just-beyond-the-limit values.

PLAN.json::

    {"ship": "mariner", "dt": 0.1, "seed": 0, "wait_s": 60, "odom": true,
     "phases": [{"name": "warmup", "kind": "good", "n": 400, "rate_hz": 100}, ...]}

Phase kinds (every phase takes ``name``, ``rate_hz`` (wall samples/s, default 100) and
``qos`` (``reliable`` | ``best_effort``, default reliable)):

==================  ===============================================================================
``good``            ``n`` good samples: state, rudder, odom (``state``/``rudder``/``odom``: false =
                    that topic stays silent: a rudder that stops while states continue, or the
                    reverse); ``shift_s``: move all later stamps by this (negative = a sustained
                    jump back)
``bad_values``      ``n`` good samples, each followed by a copy of its state with one of ``fields``
                    (``u`` ``v`` ``r``) replaced by a bad value (NaN, +-Inf, or beyond the physical
                    limit), stamped between samples; expected rejections
                    ``nonfinite``/``out_of_range``
``bad_unused``      ``n`` good samples whose unused fields (linear.z, angular.x, angular.y) are
                    bad; these must not disturb anything (no rejection needed, no NaN out)
``bad_rudder``      ``n`` good samples with a bad rudder value between the good rudder and the
                    state: a state paired with it would be corrupt; expected
                    ``rudder_nonfinite``/``_out_of_range``
``bad_odom``        ``n`` good samples (state, rudder), each with an odom full of bad values
``bad_stamps``      ``n`` good samples, each followed by a state with a bad stamp (``variants``:
                    zero, negative, future (+1e6 s .. 2^31-1 s), nanosec (>= 1e9, an invalid Time))
``duplicates``      ``n`` good samples, each state sent twice (same stamp and values)
``late``            ``n`` good samples; every ``every`` samples one old state (``lag`` samples
                    back) is sent again: a single late message
``burst``           ``n`` good samples (state + rudder) as fast as the driver can publish
``silence``         nothing for ``seconds`` wall seconds; the stream's clock advances by
                    ``advance_s``
``inject``          for ``seconds``: bad messages only (``mix`` of bad_values, bad_rudder,
                    bad_stamps, echo = a duplicate and a late copy of the states seen on
                    /ship/state), used beside a simulator (the soak)
==================  ===============================================================================

After each phase the driver waits for the first /diagnostics message published at least 0.3 s
later (at most ``diag_wait_s``) and records it: the counters on /diagnostics before and after each
phase are what the tests compare with what was sent.

OUT.json: ``sent`` (messages by kind), ``phases`` (per phase: sent, expected rejections, the
diagnostics after it, the predictions it got and their one-step RMSE against the truth beside
persistence's, lag from state publication to prediction publication), ``predictions`` (by
subscription), ``diagnostics`` (count), ``rejections`` (the last counters by reason),
``node_alive`` (diagnostics or predictions still arriving at the end) and ``errors``.
Exit 0 when the plan ran, 1 when the node under test never showed up.
"""

import argparse
import json
import math
import os
import random
import sys
import threading
import time
from collections import defaultdict

import numpy as np

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry, Path
from std_msgs.msg import Float64

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # test/
from proctools import SpinThread  # noqa: E402

NS = 1_000_000_000
INT32_MAX = 2**31 - 1

# =============================================================================================
# bad values (hypothesis)
# =============================================================================================


def draw(strategy, n, seed):
    """
    Return ``n`` examples of a hypothesis strategy, reproducibly for ``seed``.

    ``n`` examples of a hypothesis strategy, generated by hypothesis itself (its bias towards
    edge cases included), reproducibly for ``seed``; cycled when the space is smaller than ``n``.
    """
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed

    out = []

    @hseed(seed)
    @settings(
        max_examples=max(n, 1),
        database=None,
        phases=[Phase.generate],
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(strategy)
    def collect(x):
        out.append(x)

    collect()
    if not out:
        raise RuntimeError('hypothesis produced no example')
    return [out[i % len(out)] for i in range(n)]


def bad_float(limit):
    """NaN, +-Inf, or a finite value beyond ``limit`` in magnitude (never subnormal)."""
    from hypothesis import strategies as st

    big = st.floats(
        min_value=limit * 1.0001,
        max_value=1e308,
        allow_nan=False,
        allow_infinity=False,
        allow_subnormal=False,
    )
    return st.one_of(
        st.just(math.nan), st.just(math.inf), st.just(-math.inf), big, big.map(lambda x: -x)
    )


def any_bad_float():
    from hypothesis import strategies as st

    return st.one_of(
        st.just(math.nan),
        st.just(math.inf),
        st.just(-math.inf),
        st.floats(min_value=1e6, max_value=1e308, allow_subnormal=False),
        st.floats(min_value=-1e308, max_value=-1e6, allow_subnormal=False),
    )


# physical limits of the identifier (ship_ident/online.py): |u|,|v| <= 100 m/s, |r| <= 10 rad/s,
# |delta| <= pi/2; the bad values are beyond twice those
LIMITS = {'u': 200.0, 'v': 200.0, 'r': 20.0, 'rudder': math.pi}
STATE_KINDS = ('good_state', 'state_bad_unused_fields', 'duplicate_state', 'late_state')


def state_messages(counts):
    """Return how many of the messages counted by kind in ``counts`` went to /ship/state."""
    prefixes = ('bad_state', 'bad_stamp')
    return sum(v for k, v in counts.items() if k in STATE_KINDS or k.startswith(prefixes))


def expected_value_reason(x):
    return 'nonfinite' if not math.isfinite(x) else 'out_of_range'


# =============================================================================================
# the node
# =============================================================================================
def _qos(kind, depth=1000, durability=DurabilityPolicy.VOLATILE):
    rel = ReliabilityPolicy.RELIABLE if kind == 'reliable' else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel, durability=durability
    )


def _key(ns):
    """Stamps are compared to the microsecond (the node goes through float seconds)."""
    return int(round(ns / 1000.0))


class Driver(Node):
    def __init__(self, plan):
        super().__init__('fault_driver')
        self.plan = plan
        self.lock = threading.Lock()
        self.pubs = {}
        for q in ('reliable', 'best_effort'):
            self.pubs[('state', q)] = self.create_publisher(TwistStamped, '/ship/state', _qos(q))
            self.pubs[('rudder', q)] = self.create_publisher(Float64, '/ship/rudder', _qos(q))
            self.pubs[('odom', q)] = self.create_publisher(Odometry, '/ship/odom', _qos(q))
        self.pred = defaultdict(list)  # subscription -> [(stamp key, x, y, wz, src ns, recv mono)]
        self.incompatible = 0
        self.create_subscription(
            TwistStamped,
            '/ship/prediction',
            lambda m, i: self._pred('reliable', m, i),
            _qos('reliable', 10000),
        )
        self.create_subscription(
            TwistStamped,
            '/ship/prediction',
            lambda m, i: self._pred('best_effort', m, i),
            _qos('best_effort', 10000),
        )
        # a controller asking for transient-local: incompatible with a volatile publisher; must not
        # disturb the node (it gets nothing, and an incompatible-QoS event)
        self.create_subscription(
            TwistStamped,
            '/ship/prediction',
            lambda m, i: self._pred('transient_local', m, i),
            _qos('reliable', 10, DurabilityPolicy.TRANSIENT_LOCAL),
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._incompatible),
        )
        self.phase_idx = -1  # the phase being sent when a prediction arrives
        self.diags = []  # (recv mono, dict)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._diag, 100)
        self.paths = defaultdict(lambda: [0, 0, 0])  # phase -> [paths, poses, non-finite poses]
        self.create_subscription(Path, '/ship/predicted_path', self._path, _qos('reliable', 100))
        self.echo = []  # states seen on /ship/state from others (inject: echo)
        if any(p.get('kind') == 'inject' for p in plan['phases']):
            self.create_subscription(
                TwistStamped, '/ship/state', self._seen, _qos('best_effort', 100)
            )

    def _pred(self, which, m, info):
        t = m.twist
        ns = int(m.header.stamp.sec) * NS + int(m.header.stamp.nanosec)
        with self.lock:
            self.pred[which].append(
                (
                    _key(ns),
                    t.linear.x,
                    t.linear.y,
                    t.angular.z,
                    int(info['source_timestamp']),
                    time.monotonic(),
                    self.phase_idx,
                )
            )

    def _path(self, m):
        bad = sum(
            1
            for ps in m.poses
            if not all(
                math.isfinite(v)
                for v in (
                    ps.pose.position.x,
                    ps.pose.position.y,
                    ps.pose.orientation.z,
                    ps.pose.orientation.w,
                )
            )
        )
        with self.lock:
            c = self.paths[self.phase_idx]
            c[0] += 1
            c[1] += len(m.poses)
            c[2] += bad

    def _incompatible(self, event):
        self.incompatible += 1

    def _diag(self, m):
        for st in m.status:
            d = {kv.key: kv.value for kv in st.values}
            lvl = st.level
            d['_level'] = int.from_bytes(lvl, 'little') if isinstance(lvl, bytes) else int(lvl)
            d['_message'] = st.message
            d['_name'] = st.name
            with self.lock:
                self.diags.append((time.monotonic(), d))

    def _seen(self, m, info):
        if m.header.frame_id == 'fault_driver':  # our own injections
            return
        self.echo.append(m)
        if len(self.echo) > 200:
            del self.echo[:100]


# =============================================================================================
# the plan
# =============================================================================================
def _spread(values) -> dict:
    """
    Return p50, p99, max and count of ``values`` and the p50 of their first and last third.

    p50, p99, max and count of ``values`` (in their order of arrival), and the p50 of their first
    and of their last third (a backlog building up shows as a last third above the first).
    """
    a = np.asarray(values, dtype=float)
    third = max(1, a.size // 3)
    return {
        'p50': float(np.percentile(a, 50)),
        'p99': float(np.percentile(a, 99)),
        'max': float(a.max()),
        'n': int(a.size),
        'p50_first_third': float(np.percentile(a[:third], 50)),
        'p50_last_third': float(np.percentile(a[-third:], 50)),
    }


def _stamped(m, stamp_ns, frame_id):
    """``m`` with its header stamped ``stamp_ns`` (integer ns) in ``frame_id``."""
    m.header.stamp.sec = int(stamp_ns // NS)
    m.header.stamp.nanosec = int(stamp_ns % NS)
    m.header.frame_id = frame_id
    return m


class Runner:
    def __init__(self, node: Driver, plan: dict):
        from ship_ident.maneuvers import ManeuverRun

        self.node = node
        self.plan = plan
        self.dt = float(plan.get('dt', 0.1))
        self.dt_ns = int(round(self.dt * NS))
        self.run = ManeuverRun(
            ship=plan.get('ship', 'mariner'),
            maneuver=plan.get('maneuver', 'zigzag'),
            angle_deg=plan.get('angle_deg', 20.0),
            rate_hz=1.0 / self.dt,
            seed=plan.get('seed', 0),
        )
        self.k = 0  # samples drawn from the simulator
        self.shift_ns = int(
            round(float(plan.get('t0_s', 1.0)) * NS)
        )  # stamps start at t0 (not 0: a zero stamp is bad)
        self.odom = bool(plan.get('odom', True))
        self.sent = defaultdict(int)
        self.truth = defaultdict(dict)  # phase -> {stamp key: (x, y, wz) FLU of the good states}
        self.pub_ns = defaultdict(dict)  # phase -> {stamp key: wall ns of publication}
        self.history = []  # good states sent (for late copies)
        self.errors = []
        self.phase_idx = -1
        self.rng = random.Random(plan.get('seed', 0))
        # a fixed model (the predictor's): what it must predict for each good state, given the
        # rudder held when the state was published (the rudder is published before the state: its
        # own sample's)
        self.reference = None
        if plan.get('reference_model'):
            from ship_ident.model_io import load_model

            self.reference = load_model(plan['reference_model'])[0]
        self.expected = defaultdict(dict)  # phase -> {stamp key of the prediction: (x, y, wz) FLU}
        self.held_rudder = None

    # -- messages ------------------------------------------------------------------------------
    def next_sample(self):
        s = self.run.step()
        self.k += 1
        stamp_ns = int(round(s.t * NS)) + self.shift_ns
        return s, stamp_ns

    @staticmethod
    def state_msg(s, stamp_ns):
        m = _stamped(TwistStamped(), stamp_ns, 'base_link')
        m.twist.linear.x, m.twist.linear.y, m.twist.angular.z = (
            float(s.u),
            -float(s.v),
            -float(s.r),
        )
        return m

    @staticmethod
    def odom_msg(s, stamp_ns):
        m = _stamped(Odometry(), stamp_ns, 'odom')
        m.child_frame_id = 'base_link'
        m.pose.pose.position.x, m.pose.pose.position.y = float(s.y), float(s.x)
        yaw = math.pi / 2 - float(s.psi)
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.angular.z = (
            float(s.u),
            -float(s.v),
            -float(s.r),
        )
        return m

    def _expect(self, key, s):
        if self.reference is None or self.held_rudder is None:
            return
        p = np.asarray(
            self.reference.predict(np.array([s.u, s.v, s.r, self.held_rudder])), dtype=float
        ).reshape(3)
        self.expected[self.phase_idx][key + _key(self.dt_ns)] = (p[0], -p[1], -p[2])

    def pub(self, topic, msg, qos, kind):
        self.node.pubs[(topic, qos)].publish(msg)
        self.sent[kind] += 1

    def send_good(
        self, qos='reliable', state=True, rudder=True, odom=None, sample=None, before_state=None
    ):
        """
        Send one good sample as the simulator publishes it.

        One good sample as the simulator publishes it: rudder, state, odom (b4c8ba8: the rudder in
        force at t_k goes out before the state sampled at t_k). ``before_state()`` runs between the
        rudder and the state (a bad rudder there is what the state would be paired with).
        """
        s, stamp_ns = self.next_sample() if sample is None else sample
        odom = self.odom if odom is None else odom
        if rudder:
            self.pub('rudder', Float64(data=float(s.delta)), qos, 'good_rudder')
            self.held_rudder = float(s.delta)
        if before_state is not None:
            before_state()
        if state:
            m = self.state_msg(s, stamp_ns)
            key = _key(stamp_ns)
            self.truth[self.phase_idx][key] = (
                m.twist.linear.x,
                m.twist.linear.y,
                m.twist.angular.z,
            )
            self.pub_ns[self.phase_idx][key] = time.time_ns()
            self.pub('state', m, qos, 'good_state')
            self._expect(key, s)
            self.history.append(m)
            if len(self.history) > 100:
                del self.history[:50]
        if odom:
            self.pub('odom', self.odom_msg(s, stamp_ns), qos, 'good_odom')
        return s, stamp_ns

    # -- pacing -------------------------------------------------------------------------------
    def paced(self, n, rate_hz):
        """
        Yield 0..n-1, each at its due wall time.

        ``rate_hz`` samples per wall second; 0 = at once.
        """
        t0 = time.monotonic()
        for i in range(n):
            if rate_hz > 0:
                due = t0 + i / rate_hz
                while True:
                    left = due - time.monotonic()
                    if left <= 0:
                        break
                    time.sleep(min(left, 0.005))
            yield i

    # -- diagnostics --------------------------------------------------------------------------
    def diag_after(self, t_mono, timeout, settle=False):
        """
        Return the first /diagnostics received after ``t_mono``.

        With ``settle``: the first that has
        counted every state sent so far (``states``), or else the first of two in a row with the
        same ``states`` and ``rudders`` (the node has worked off its queue; some messages were
        dropped).
        """
        deadline = time.monotonic() + timeout
        sent_states = state_messages(self.sent)
        prev = None
        seen = 0
        while time.monotonic() < deadline:
            with self.node.lock:
                new = [d for t, d in self.node.diags if t >= t_mono]
            for d in new[seen:]:
                seen += 1
                if not settle or 'states' not in d:
                    return d
                try:
                    if int(d['states']) >= sent_states:
                        return d
                    if prev is not None and (d['states'], d.get('rudders')) == (
                        prev['states'],
                        prev.get('rudders'),
                    ):
                        return d
                except (KeyError, ValueError):
                    return d
                prev = d
            time.sleep(0.02)
        with self.node.lock:
            new = [d for t, d in self.node.diags if t >= t_mono]
        return new[-1] if new else None

    def last_diag(self):
        with self.node.lock:
            return self.node.diags[-1][1] if self.node.diags else None

    # -- phases -------------------------------------------------------------------------------
    def phase(self, i, p):
        self.phase_idx = i
        self.node.phase_idx = i
        kind = p['kind']
        n = int(p.get('n', 0))
        rate = float(p.get('rate_hz', 100.0))
        qos = p.get('qos', 'reliable')
        seed = int(p.get('seed', 1000 + i))
        expect = defaultdict(int)  # reason -> messages sent that must be rejected for it
        notes = {}
        sent0 = dict(self.sent)
        t_start = time.monotonic()
        if 'shift_s' in p:
            self.shift_ns += int(round(float(p['shift_s']) * NS))
        if kind == 'good':
            for _ in self.paced(n, rate):
                self.send_good(qos, p.get('state', True), p.get('rudder', True), p.get('odom'))
        elif kind == 'bad_values':
            fields = p.get('fields', ['u', 'v', 'r'])
            per = -(-n // len(fields))
            plan = [
                (f, x)
                for j, f in enumerate(fields)
                for x in draw(bad_float(LIMITS[f]), per, seed + j)
            ]
            self.rng.shuffle(plan)
            for j in self.paced(n, rate):
                s, stamp_ns = self.send_good(qos)
                f, x = plan[j]
                m = self.state_msg(s, stamp_ns + int(0.3 * self.dt_ns))
                if f == 'u':
                    m.twist.linear.x = x
                elif f == 'v':
                    m.twist.linear.y = x
                else:
                    m.twist.angular.z = x
                self.pub('state', m, qos, f'bad_state_{f}')
                expect[expected_value_reason(x)] += 1
        elif kind == 'bad_unused':
            vals = draw(any_bad_float(), 3 * n, seed)
            for j in self.paced(n, rate):
                s, stamp_ns = self.next_sample()
                m = self.state_msg(s, stamp_ns)
                m.twist.linear.z, m.twist.angular.x, m.twist.angular.y = vals[3 * j: 3 * j + 3]
                key = _key(stamp_ns)
                self.pub('rudder', Float64(data=float(s.delta)), qos, 'good_rudder')
                self.held_rudder = float(s.delta)
                self.truth[i][key] = (m.twist.linear.x, m.twist.linear.y, m.twist.angular.z)
                self.pub_ns[i][key] = time.time_ns()
                self.pub('state', m, qos, 'state_bad_unused_fields')
                self._expect(key, s)
                if self.odom:
                    self.pub('odom', self.odom_msg(s, stamp_ns), qos, 'good_odom')
        elif kind == 'bad_rudder':
            vals = draw(bad_float(LIMITS['rudder']), n, seed)
            for j in self.paced(n, rate):
                # good rudder k, then the bad one, then state k: paired with the bad one if it were
                # taken
                self.send_good(
                    qos,
                    before_state=lambda x=vals[j]: self.pub(
                        'rudder', Float64(data=x), qos, 'bad_rudder'
                    ),
                )
                expect['rudder_' + expected_value_reason(vals[j])] += 1
        elif kind == 'bad_odom':
            vals = draw(any_bad_float(), 8 * n, seed)
            for j in self.paced(n, rate):
                s, stamp_ns = self.send_good(qos, odom=False)
                m = self.odom_msg(s, stamp_ns)
                v = vals[8 * j: 8 * j + 8]
                pp = m.pose.pose
                pp.position.x, pp.position.y, pp.position.z = v[0], v[1], v[2]
                pp.orientation.x, pp.orientation.y, pp.orientation.z, pp.orientation.w = (
                    v[3],
                    v[4],
                    v[5],
                    v[6],
                )
                m.twist.twist.linear.x = v[7]
                m.pose.covariance = [v[0]] * 36
                self.pub('odom', m, qos, 'bad_odom')
        elif kind == 'bad_stamps':
            variants = p.get('variants', ['zero', 'negative', 'future', 'nanosec'])
            from hypothesis import strategies as st

            neg = draw(st.integers(min_value=-(2**31), max_value=-1), n, seed)
            fut = draw(st.integers(min_value=1_000_000, max_value=INT32_MAX), n, seed + 1)
            nsec = draw(st.integers(min_value=NS, max_value=2**32 - 1), n, seed + 2)
            for j in self.paced(n, rate):
                s, stamp_ns = self.send_good(qos)
                v = variants[j % len(variants)]
                m = self.state_msg(s, stamp_ns)
                if v == 'zero':
                    m.header.stamp.sec, m.header.stamp.nanosec = 0, 0
                    expect['zero_stamp'] += 1
                elif v == 'negative':
                    m.header.stamp.sec = neg[j]
                    expect['zero_stamp'] += 1
                elif v == 'future':
                    m.header.stamp.sec = int(min(INT32_MAX, stamp_ns // NS + fut[j]))
                    expect['_future'] += 1
                else:
                    m.header.stamp.nanosec = nsec[j]
                    expect['_bad_nanosec'] += 1
                self.pub('state', m, qos, f'bad_stamp_{v}')
        elif kind == 'duplicates':
            for _ in self.paced(n, rate):
                s, stamp_ns = self.send_good(qos)
                self.pub('state', self.state_msg(s, stamp_ns), qos, 'duplicate_state')
                expect['duplicate'] += 1
        elif kind == 'late':
            every, lag = int(p.get('every', 10)), int(p.get('lag', 3))
            for j in self.paced(n, rate):
                self.send_good(qos)
                if j % every == every // 2 and len(self.history) > lag:
                    self.pub('state', self.history[-1 - lag], qos, 'late_state')
                    expect['out_of_order'] += 1
        elif kind == 'burst':
            samples = [self.next_sample() for _ in range(n)]  # the simulation is not timed
            t0 = time.monotonic()
            for smp in samples:
                self.send_good(qos, odom=False, sample=smp)
            notes['burst_wall_s'] = time.monotonic() - t0
            notes['burst_rate_per_s'] = n / max(notes['burst_wall_s'], 1e-9)
        elif kind == 'silence':
            secs = float(p.get('seconds', 3.0))
            n_diag0 = len(self.node.diags)
            time.sleep(secs)
            notes['diagnostics_during'] = len(self.node.diags) - n_diag0
            adv = float(p.get('advance_s', secs))
            for _ in range(int(round(adv / self.dt))):
                self.run.step()
                self.k += 1
        elif kind == 'inject':
            self.inject(p, expect, seed)
        else:
            raise ValueError(f'unknown phase kind {kind!r}')
        t_end = time.monotonic()
        sent = {k: v - sent0.get(k, 0) for k, v in self.sent.items() if v - sent0.get(k, 0)}
        d = self.diag_after(
            t_end + 0.3,
            float(p.get('diag_wait_s', self.plan.get('diag_wait_s', 6.0))),
            settle=True,
        )
        return {
            'name': p.get('name', f'{i}:{kind}'),
            'kind': kind,
            'sent': sent,
            'state_msgs': state_messages(sent),
            'expect': dict(expect),
            'wall_s': t_end - t_start,
            'notes': notes,
            'diag': d,
        }

    def inject(self, p, expect, seed):
        """Bad messages only, beside another publisher of good data (the soak)."""
        secs = float(p.get('seconds', 10.0))
        rate = float(p.get('rate_hz', 20.0))
        mix = p.get('mix', ['bad_values', 'bad_rudder', 'bad_stamps', 'echo'])
        pool = max(50, int(min(secs * rate, 2000)))
        vals = {
            f: draw(bad_float(LIMITS[f]), pool, seed + j)
            for j, f in enumerate(('u', 'v', 'r', 'rudder'))
        }
        deadline = time.monotonic() + secs
        j = 0
        next_t = time.monotonic()
        qos = p.get('qos', 'best_effort')
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now < next_t:
                time.sleep(min(next_t - now, 0.01))
                continue
            next_t += 1.0 / rate
            what = mix[j % len(mix)]
            base = self.node.echo[-1] if self.node.echo else None
            if what == 'bad_values' and base is not None:
                f = 'uvr'[j % 3]
                x = vals[f][j % pool]
                m = TwistStamped()
                m.header = base.header
                m.header.frame_id = 'fault_driver'
                m.twist = base.twist
                (
                    setattr(m.twist.linear, 'x', x)
                    if f == 'u'
                    else (
                        setattr(m.twist.linear, 'y', x)
                        if f == 'v'
                        else setattr(m.twist.angular, 'z', x)
                    )
                )
                self.pub('state', m, qos, f'bad_state_{f}')
                expect[expected_value_reason(x)] += 1
            elif what == 'bad_rudder':
                x = vals['rudder'][j % pool]
                self.pub('rudder', Float64(data=x), qos, 'bad_rudder')
                expect['rudder_' + expected_value_reason(x)] += 1
            elif what == 'bad_stamps' and base is not None:
                m = TwistStamped()
                m.header.frame_id = 'fault_driver'
                m.twist = base.twist
                m.header.stamp.sec = 0 if j % 2 else -5
                self.pub('state', m, qos, 'bad_stamp_zero')
                expect['zero_stamp'] += 1
            elif what == 'echo' and len(self.node.echo) > 5:
                for src, label in (
                    (self.node.echo[-1], 'duplicate_state'),
                    (self.node.echo[-5], 'late_state'),
                ):
                    m = TwistStamped()
                    m.header.stamp = src.header.stamp
                    m.header.frame_id = 'fault_driver'
                    m.twist = src.twist
                    self.pub(
                        'state', m, qos, label
                    )  # a duplicate (or it raced) and a single late message
            j += 1

    # -- evaluation ---------------------------------------------------------------------------
    def evaluate(self, preds):
        """
        Return, per phase, the predictions, their one-step errors and their lag.

        Per phase: the predictions it got, their one-step errors against the truth and
        persistence's, and the lag from the state's publication to the prediction's. A prediction
        belongs to the phase that sent its state: the phase being sent when it arrived, or the one
        before (stamps may repeat across phases after a jump back, never within one).
        """
        by_phase = defaultdict(
            lambda: {
                'n': 0,
                'nonfinite': 0,
                'err': [],
                'pers': [],
                'lag_ms': [],
                'ref': [],
                'behind': [],
            }
        )
        dtk = _key(self.dt_ns)
        sent_times = {
            ph: np.sort(np.fromiter(d.values(), dtype=np.int64)) for ph, d in self.pub_ns.items()
        }
        for key, x, y, wz, src, _, arrived in preds:
            state_key = key - dtk
            ph = next(
                (c for c in (arrived, arrived - 1) if state_key in self.truth.get(c, ())), None
            )
            b = by_phase[ph if ph is not None else -1]
            b['n'] += 1
            if not all(math.isfinite(v) for v in (x, y, wz)):
                b['nonfinite'] += 1
                continue
            if ph is None:
                continue
            b['lag_ms'].append((src - self.pub_ns[ph][state_key]) * 1e-6)
            # the same lag counted in messages: states of the phase sent after this one and before
            # its prediction was (a backlog shows as a growing count, whatever the machine's speed)
            ts = sent_times[ph]
            b['behind'].append(
                int(
                    np.searchsorted(ts, src, side='right')
                    - np.searchsorted(ts, self.pub_ns[ph][state_key], side='right')
                )
            )
            ref = self.expected.get(ph, {}).get(key)
            if ref is not None:
                b['ref'].append(float(np.max(np.abs(np.array([x, y, wz]) - ref))))
            nxt = self.truth[ph].get(key)
            if nxt is None:
                continue
            prv = self.truth[ph][state_key]
            b['err'].append(np.array([x, y, wz]) - nxt)
            b['pers'].append(np.array(prv) - nxt)
        out = {}
        for ph, b in by_phase.items():
            r = {'predictions': b['n'], 'nonfinite': b['nonfinite'], 'matched': len(b['err'])}
            if b['ref']:
                a = np.asarray(b['ref'])
                r['reference'] = {
                    'n': int(a.size),
                    'max_abs_dev': float(a.max()),
                    'fraction_equal': float(np.mean(a <= 1e-9)),
                }
            if len(b['err']) >= 5:
                e = np.sqrt(np.mean(np.square(b['err']), axis=0))
                pe = np.sqrt(np.mean(np.square(b['pers']), axis=0))
                r['rmse'] = e.tolist()
                r['persistence_rmse'] = pe.tolist()
                r['skill'] = float(1.0 - np.mean(e / np.where(pe > 0, pe, np.nan)))
            if b['err']:
                ratio = np.abs(np.asarray(b['err'])) / np.maximum(
                    np.sqrt(np.mean(np.square(b['pers']), axis=0)), 1e-12
                )
                worst = int(np.argmax(ratio.max(axis=1)))
                r['worst'] = {
                    'index': worst,
                    'err': list(map(float, b['err'][worst])),
                    'err_over_persistence_rmse': float(ratio.max()),
                }
            if len(b['err']) >= 10:  # without the first 5 (the transient after a fault)
                e = np.sqrt(np.mean(np.square(b['err'][5:]), axis=0))
                pe = np.sqrt(np.mean(np.square(b['pers'][5:]), axis=0))
                r['skill_settled'] = float(1.0 - np.mean(e / np.where(pe > 0, pe, np.nan)))
                r['rmse_settled'] = e.tolist()
                r['persistence_rmse_settled'] = pe.tolist()
            for key in ('lag_ms', 'behind'):
                if b[key]:
                    r[key] = _spread(b[key])
            out[ph] = r
        return out


def _wait_discovery(node, runner, timeout):
    """
    Wait until the node under test is connected to all our topics.

    Wait (on the graph, never a blind sleep) until the node under test subscribes to every input
    topic and its /ship/prediction publisher is matched with our reliable subscription.
    """
    need_odom = runner.odom
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ok = all(
            node.pubs[(t, q)].get_subscription_count() > 0
            for t in ('state', 'rudder') + (('odom',) if need_odom else ())
            for q in ('reliable', 'best_effort')
        )
        ok = ok and node.count_publishers('/ship/prediction') > 0
        if ok and (not runner.plan.get('wait_diag', True) or node.diags):
            return True
        time.sleep(0.05)
    return False


def _pid_alive(pid):
    import os

    try:
        os.kill(pid, 0)
        return True
    except OSError:
        return False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('plan')
    ap.add_argument('out')
    ap.add_argument('--timeout', type=float, default=300.0)
    args = ap.parse_args()
    with open(args.plan) as f:
        plan = json.load(f)
    rclpy.init()
    node = Driver(plan)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spin = SpinThread(ex)
    runner = Runner(node, plan)
    result = {'plan': plan, 'phases': [], 'errors': []}
    rc = 0
    t_begin = time.monotonic()
    try:
        if not _wait_discovery(node, runner, float(plan.get('wait_s', 60.0))):
            result['errors'].append(
                'the node under test did not show up (subscriptions, /ship/prediction, '
                '/diagnostics)'
            )
            rc = 1
        else:
            result['discovery_s'] = time.monotonic() - t_begin
            result['diag_before'] = runner.last_diag()
            for i, p in enumerate(plan['phases']):
                if time.monotonic() - t_begin > args.timeout:
                    result['errors'].append(f'timeout before phase {i}')
                    break
                result['phases'].append(runner.phase(i, p))
        # the end: still alive? (a diagnostics message or a prediction in the last seconds)
        end = time.monotonic()
        tail = float(plan.get('tail_s', 2.5))
        last = runner.diag_after(end, tail)
        with node.lock:
            preds = {k: list(v) for k, v in node.pred.items()}
        recent_pred = any(v and v[-1][5] > end - tail for v in preds.values())
        result['truth_states'] = {str(k): len(v) for k, v in runner.truth.items()}
        result['node_alive'] = bool(last is not None or recent_pred)
        result['diag_last'] = last or runner.last_diag()
        result['sent'] = dict(runner.sent)
        result['samples_drawn'] = runner.k
        result['predictions'] = {k: len(v) for k, v in preds.items()}
        result['incompatible_qos_events'] = node.incompatible
        result['paths'] = {str(k): v for k, v in node.paths.items()}
        result['diagnostics'] = len(node.diags)
        d = result['diag_last'] or {}
        result['rejections'] = {
            k[len('rejected.'):]: int(float(v)) for k, v in d.items() if k.startswith('rejected.')
        }
        result['by_phase'] = {
            str(k): v for k, v in runner.evaluate(preds.get('reliable', [])).items()
        }
        result['elapsed_s'] = time.monotonic() - t_begin
    except Exception as exc:  # record, never lose the summary
        import traceback

        result['errors'].append(f'{type(exc).__name__}: {exc}\n{traceback.format_exc()}')
        rc = 1
    finally:
        with open(args.out, 'w') as f:
            json.dump(result, f, default=float)
        spin.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return rc


if __name__ == '__main__':
    sys.exit(main())
