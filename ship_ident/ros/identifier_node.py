"""
The ``identifier`` node: learns the ship's 3-DOF dynamics online from the live stream.

``ros2 run ship_ident identifier [--ros-args -p method:=rls -p model_path:=/path/to/model ...]``

Started with no arguments it learns from the simulator's topics. What it does between its topics is
:class:`ship_ident.online.OnlineIdentifier` (pure Python, unit-tested without ROS): pairing rules,
rejections by reason, window metrics, the ``best`` selector and the training worker are documented
there. This file only translates messages (REP 103, :mod:`ship_ident.ros.conversions`) and
parameters.

=====================  ==============================  ============================================
topic                  type                            content
=====================  ==============================  ============================================
``ship/state`` (in)    geometry_msgs/TwistStamped      body twist FLU (linear.x = u, linear.y = -v,
                                                       angular.z = -r), header.stamp = sample time
``ship/rudder`` (in)   std_msgs/Float64                rudder angle (rad, + turns to starboard),
                                                       held
``ship/odom`` (in)     nav_msgs/Odometry               optional; only counted (the predictor uses
                                                       it); with ``state_source: odometry`` its
                                                       body twist (REP 105) is the state instead of
                                                       ship/state
``ship/prediction``    geometry_msgs/TwistStamped      predicted next [u, v, r] in FLU, stamped
                                                       with the state's stamp + dt, frame_id of the
                                                       state
``ship/prediction_      geometry_msgs/                 the same prediction with its covariance
with_covariance``      TwistWithCovarianceStamped      (same stamp and frame, FLU; layout in
                                                       ros/conversions.py), once the published
                                                       predictor has one (RLS: analytic; the agent:
                                                       its recent one-step errors)
``/diagnostics``       diagnostic_msgs/DiagnosticArray every ``diagnostics_period_s`` (1 s, steady
                                                       clock): window RMSE per DOF of the agent,
                                                       rls and persistence, skill, R², updates/s,
                                                       buffer fill, mean reward, rejections by
                                                       reason, latency p50/p99 (arrival ->
                                                       publication), saves, window 95 % coverage
                                                       and mean predicted std per DOF
=====================  ==============================  ============================================

Topic names are relative (``/ship/...`` in the root namespace) and remappable as usual
(``--ros-args -r ship/state:=/other/state``). Subscriptions are best effort, keep-last
``qos_depth``: they match reliable and best-effort publishers alike, and a burst beyond the depth
is dropped rather than queued (the node keeps up instead of lagging). Services (std_srvs/Trigger):
``~/save`` (save the models now) and ``~/reset`` (forget everything learned and start over).

Training runs in a worker (``trainer``: a spawned process by default, see benchmarks/latency.py for
the measurement behind that choice); transitions are handed to it through a bounded queue and its
weights come back every ``sync_period_s``; the predict-side copy is rebuilt right after a
publication. With ``trainer_between_states`` (default) the worker times its updates to fall between
states (:class:`ship_ident.online.StateGate`), so that it is not computing when a state arrives.

Saving: with ``model_path`` set, the agent's model directory is written there (the format of
:mod:`ship_ident.model_io`, atomically) and the RLS model beside it in ``<model_path>-rls``, every
``save_period_s`` and on shutdown (SIGINT/SIGTERM). When ``model_path`` already holds a model the
node resumes from it (and from ``<model_path>-rls`` when present): it predicts from the first
state, with dt taken from the model when the ``dt`` parameter is 0. A model that cannot be loaded
is one error line and exit status 2 (it is never overwritten). A save that fails (disk full,
read-only) is reported on /diagnostics and in the log, and the node keeps predicting.

Works on wall time or ``use_sim_time`` alike: only differences of header stamps are used; the
diagnostics and save periods run on the steady clock.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections import deque

import numpy as np

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from ship_ident.errors import ShipIdentError
from ship_ident.online import TRAINER_PRIORITIES, OnlineConfig, OnlineIdentifier
from ship_ident.ros import conversions as cv
from ship_ident.ros import params, runtime

NODE_NAME = 'identifier'
AGENTS = ('per-ddpg', 'per-ddpg-faithful', 'ddpg', 'none')


class IdentifierError(ShipIdentError):
    """The identifier cannot start (bad parameter combination, a model it cannot resume from)."""


def _json_object(text):
    try:
        v = json.loads(text)
    except ValueError as exc:
        return f'not valid JSON: {exc}'
    if not isinstance(v, dict):
        return 'must be a JSON object, e.g. {"buffer_size": 100000}'
    return None


PARAMETERS = (
    params.ParamSpec(
        'dt',
        0.0,
        'sample interval of the transitions (s); 0 = the median interval of the '
        'stream (or the resumed model\'s dt)',
        range=(0.0, 60.0),
        read_only=True,
    ),
    params.ParamSpec(
        'warmup_samples',
        500,
        'transitions before the agent fixes its MaxAbs scaler and '
        'sigma_delta and before anything is published (500 = 50 s at 10 Hz, about a first '
        'zigzag swing)',
        range=(10, 1_000_000),
        read_only=True,
    ),
    params.ParamSpec(
        'updates_per_sample',
        0.0,
        'agent learning steps per transition; 0 = as many as the '
        'training worker can do while data keep coming',
        range=(0.0, 1000.0),
        read_only=True,
    ),
    params.ParamSpec(
        'method',
        'best',
        'what ship/prediction publishes: best = the candidate (the agent, rls, their stack, '
        'persistence) of the lower window RMSE, switched with hysteresis; or the learning '
        'agent (per-ddpg) or recursive least squares (rls) alone; may be changed while running',
        choices=('per-ddpg', 'rls', 'best'),
    ),
    params.ParamSpec(
        'shrink_to_persistence',
        True,
        'publish s + lambda (f(s) - s) with lambda per DOF in '
        '[0, 1] the factor that minimised the window error of the method\'s own predictions, so '
        'that the publication is never worse than persistence over the window (on a real stream '
        'the one-step change is mostly noise)',
        read_only=True,
    ),
    params.ParamSpec(
        'diagnostics_horizon_s',
        5.0,
        'horizon (s) of the rolling rollout skill on /diagnostics '
        '(each model rolled that far over the window of recent states, fed the measured rudder, '
        'against persistence); 0 = off',
        range=(0.0, 600.0),
        read_only=True,
    ),
    params.ParamSpec(
        'agent',
        'per-ddpg',
        'the learning agent trained online (per-ddpg = our configuration, '
        'per-ddpg-faithful = the paper\'s, ddpg = no PER; none = rls only)',
        choices=AGENTS,
        read_only=True,
    ),
    params.ParamSpec(
        'hyperparameters',
        '{}',
        'agent hyperparameter overrides as a JSON object, e.g. '
        '{"buffer_size": 100000} (names: ship_ident/learning/per_ddpg.py)',
        read_only=True,
        check=_json_object,
        constraints='a JSON object of agent hyperparameter names to values',
    ),
    params.ParamSpec(
        'rls_forgetting',
        0.9995,
        'RLS forgetting factor lambda (memory about 1/(1-lambda) ' 'samples)',
        range=(0.9, 1.0),
        read_only=True,
    ),
    params.ParamSpec(
        'model_path',
        '',
        'model directory to save to (every save_period_s and on shutdown) '
        'and to resume from when it exists; RLS goes to <model_path>-rls; empty = do not save',
        read_only=True,
        check=runtime.model_dir_check,
        constraints='a directory path (created when saving; empty = do not save)',
    ),
    params.ParamSpec(
        'save_period_s',
        60.0,
        'wall seconds between saves (with model_path)',
        range=(1.0, 86400.0),
        read_only=True,
    ),
    params.ParamSpec(
        'diagnostics_window',
        600,
        'transitions in the sliding window of the /diagnostics ' 'metrics (600 = 60 s at 10 Hz)',
        range=(10, 100_000),
        read_only=True,
    ),
    params.ParamSpec(
        'rudder_timeout',
        0.0,
        'a rudder older than this (s, on the state stamps\' clock) is '
        'stale and its states are not paired; 0 = 2.5 dt',
        range=(0.0, 3600.0),
        read_only=True,
    ),
    *params.STREAM_PARAMETERS,
    params.ParamSpec(
        'lr_final_fraction',
        0.1,
        'floor of the agent\'s cosine learning-rate schedule (final lr / '
        'initial lr): > 0 keeps a node that runs for weeks adapting after the schedule has run '
        'out',
        range=(0.0, 1.0),
        read_only=True,
    ),
    params.ParamSpec('seed', 0, 'seed of the agent', range=(0, 2**31 - 1), read_only=True),
    params.ParamSpec(
        'trainer',
        'process',
        'where the agent trains: a spawned process (never holds this ' 'node\'s GIL) or a thread',
        choices=('process', 'thread'),
        read_only=True,
    ),
    params.ParamSpec(
        'trainer_priority',
        'idle',
        'CPU priority of the training process: idle = Linux '
        'SCHED_IDLE (trains only on CPU time nothing else wants), background = '
        'nice 10, normal = the node\'s own',
        choices=TRAINER_PRIORITIES,
        read_only=True,
    ),
    params.ParamSpec(
        'trainer_duty',
        1.0,
        'at most this fraction of the wall time (of one core) is spent '
        'training: the worker rests after each burst of updates (1 = train continuously; lower '
        'leaves CPU to the rest of the computer and lowers this node\'s latency, at the cost of '
        'fewer updates per second)',
        range=(0.05, 1.0),
        read_only=True,
    ),
    params.ParamSpec(
        'trainer_between_states',
        True,
        'the training worker times its updates to fall between '
        'states (it learns their rhythm and pauses before one is due), so that the node\'s '
        'CPUs are free when a state arrives: lower latency for somewhat fewer updates per second',
        read_only=True,
    ),
    params.ParamSpec(
        'sync_period_s',
        1.0,
        'wall seconds between weight syncs from the training worker',
        range=(0.05, 600.0),
        read_only=True,
    ),
)

# latencies kept for the percentiles (bounded; restarted when the published method changes)
_LATENCY_KEEP = 5000


class _Frozen:
    """A snapshot ``(config, tensors)`` with the attributes :func:`model_io.save_model` reads."""

    def __init__(self, name, seed, state):
        self.name, self.seed, self._state, self.context_length = name, seed, state, 1

    def get_state(self):
        return self._state


def _load(path, expect_dt=None):
    from ship_ident.model_io import ModelIOError, load_model

    try:
        return load_model(path, expect_dt=expect_dt)
    except ModelIOError as exc:
        raise IdentifierError(f'cannot resume from {path}: {exc}') from None


def _is_model(path):
    return bool(path) and os.path.isfile(os.path.join(path, 'metadata.json'))


class IdentifierNode(Node):
    """Online identification: ship/state + ship/rudder -> ship/prediction, /diagnostics."""

    def __init__(self):
        super().__init__(NODE_NAME)
        self.params = params.declare(self, PARAMETERS, on_change=self._on_parameters_changed)
        p = self.params.values()
        self.model_path = (
            os.path.abspath(os.path.expanduser(p['model_path'])) if p['model_path'] else ''
        )
        self.rls_path = self.model_path + '-rls' if self.model_path else ''
        agent = '' if p['agent'] == 'none' else p['agent']
        if not agent and p['method'] == 'per-ddpg':
            self.get_logger().warning('agent:=none: publishing rls')

        # resume
        dt = p['dt']
        agent_initial = rls_initial = None
        self.resumed_from = []
        if _is_model(self.model_path):
            method, meta = _load(self.model_path, expect_dt=dt or None)
            if method.name == 'rls':
                rls_initial = method.get_state()
            else:
                if agent and method.name != agent:
                    raise IdentifierError(
                        f'{self.model_path} holds a {method.name} model, the agent parameter '
                        f'is {agent}: set agent:={method.name} or another model_path'
                    )
                agent = method.name
                agent_initial = method.get_state()
            if not dt and isinstance(meta.get('dt'), (int, float)) and meta['dt'] > 0:
                dt = float(meta['dt'])
            self.resumed_from.append(self.model_path)
        if rls_initial is None and _is_model(self.rls_path):
            method, meta = _load(self.rls_path, expect_dt=dt or None)
            if method.name != 'rls':
                raise IdentifierError(f'{self.rls_path} holds a {method.name} model, expected rls')
            rls_initial = method.get_state()
            self.resumed_from.append(self.rls_path)

        cfg = OnlineConfig(
            dt=dt,
            warmup_samples=p['warmup_samples'],
            updates_per_sample=p['updates_per_sample'],
            method=p['method'] if (agent or p['method'] != 'per-ddpg') else 'rls',
            agent=agent,
            agent_hyperparameters=json.loads(p['hyperparameters']),
            rls_hyperparameters={'forgetting': p['rls_forgetting']},
            diagnostics_window=p['diagnostics_window'],
            rudder_timeout=p['rudder_timeout'],
            max_forward_jump=p['max_forward_jump_s'],
            lr_final_fraction=p['lr_final_fraction'],
            seed=p['seed'],
            trainer_mode=p['trainer'],
            trainer_priority=p['trainer_priority'],
            trainer_duty=p['trainer_duty'],
            trainer_between_states=p['trainer_between_states'],
            sync_period_s=p['sync_period_s'],
            shrink_to_persistence=p['shrink_to_persistence'],
            diagnostics_horizon_s=p['diagnostics_horizon_s'],
        )
        self.epoch = cv.StampEpoch()  # header stamps <-> the core's float seconds, ns-exact
        try:
            self.core = OnlineIdentifier(cfg, agent_initial=agent_initial, rls_initial=rls_initial)
        except ShipIdentError as exc:
            raise IdentifierError(str(exc)) from None
        if self.resumed_from:
            self.get_logger().info(f'resumed from {", ".join(self.resumed_from)} (dt {dt:g} s)')

        qos_in = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=p['qos_depth'],
            reliability=ReliabilityPolicy.BEST_EFFORT,
        )
        qos_out = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
        )
        self.pub_pred = self.create_publisher(TwistStamped, 'ship/prediction', qos_out)
        self.pub_cov = self.create_publisher(
            TwistWithCovarianceStamped, 'ship/prediction_with_covariance', qos_out
        )
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # 'identifier' in the root namespace, 'v1/identifier' in /v1: vessels apart on /diagnostics
        self._status_name = self.get_fully_qualified_name().lstrip('/')
        # the state from ship/state, or the body twist of ship/odom; rudder (and odometry) polled
        self.odom_state, self.sub_rudder, self.sub_odom = runtime.subscribe_ship_inputs(
            self, qos_in, p['state_source']
        )
        self.create_service(Trigger, '~/save', self._srv_save)
        self.create_service(Trigger, '~/reset', self._srv_reset)
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(p['diagnostics_period_s'], self._publish_diagnostics, clock=self._steady)
        if self.model_path:
            self.create_timer(p['save_period_s'], self._periodic_save, clock=self._steady)

        self.n_odom = 0
        self.n_callback_errors = (
            0  # exceptions raised while taking or handling a message (survived)
        )
        self._cb_max = (
            0.0  # s, longest state callback up to the publication (since the last diagnostics)
        )
        self._apply_max = 0.0  # s, longest weight rebuild
        self._latency = deque(maxlen=_LATENCY_KEEP)  # ns, arrival -> publication
        self._latency_method = (
            None  # what published the latencies kept (restarted when it changes)
        )
        self._next_poll = 0.0
        self._poll_period = min(0.2, p['sync_period_s'] / 2)
        self._save_lock = threading.Lock()
        self._save_thread = None
        self.save_status = 'disabled' if not self.model_path else 'not saved yet'
        self.n_saves = 0
        self._t_start = time.monotonic()
        self._last_log = 0.0
        self.get_logger().info(
            f'learning from {self.resolve_topic_name("ship/state")} + '
            f'{self.resolve_topic_name("ship/rudder")}, '
            f'publishing {self.core.config.method} on '
            f'{self.resolve_topic_name("ship/prediction")}; agent '
            f'{agent or "none"} ({p["trainer"]}), warm-up {p["warmup_samples"]} transitions'
            + (f', saving to {self.model_path}' if self.model_path else '')
        )

    # -- inputs ------------------------------------------------------------------------------
    def _on_rudder(self, msg: Float64, info):
        self.core.on_rudder(cv.rudder_from_ros(msg.data), info.get('source_timestamp') or None)

    def _on_odom(self, msg: Odometry, info=None):
        self.n_odom += 1

    def _on_odom_state(self, msg: Odometry, info):
        self.n_odom += 1
        state = self.odom_state.state(msg)
        if state is not None:
            self._on_state(state, info)

    def _on_state(self, msg: TwistStamped, info):
        t0 = time.perf_counter()
        # the rudders published before this state, so that it is paired with the one held then
        runtime.take_polled(self, (self.sub_rudder, self._on_rudder))
        state = cv.state_from_twist_stamped(msg, self.epoch)
        if state is None:
            self.core.reject_state('bad_stamp')
            return
        t, u, v, r = state
        pred = self.core.on_state(
            t, u, v, r, info.get('source_timestamp') or None, defer_learning=True
        )
        if pred is not None:
            out = TwistStamped()
            sec, nanosec = self.epoch.to_stamp_fields(pred.stamp)
            out.header.stamp = Time(sec=sec, nanosec=nanosec)
            out.header.frame_id = msg.header.frame_id or 'base_link'
            out.twist.linear.x, out.twist.linear.y, out.twist.angular.z = cv.body_frd_to_flu(
                *pred.uvr
            )
            self.pub_pred.publish(out)
            if pred.cov is not None:
                oc = TwistWithCovarianceStamped()
                oc.header = out.header
                oc.twist.twist = out.twist
                oc.twist.covariance = cv.twist_covariance_frd_to_flu(pred.cov)
                self.pub_cov.publish(oc)
            recv = info.get('received_timestamp') if info else None
            if recv:
                if pred.method != self._latency_method:  # e.g. rls -> per-ddpg after the warm-up
                    self._latency.clear()
                    self._latency_method = pred.method
                self._latency.append(time.time_ns() - recv)
        # housekeeping right after the publication, when the next state is furthest away
        t1 = time.perf_counter()
        self._cb_max = max(self._cb_max, t1 - t0)
        self.core.learn_pending()  # after the publication: RLS, window, hand-off
        now = time.monotonic()
        if now >= self._next_poll:
            self._next_poll = now + self._poll_period
            self.core.poll_trainer()
            if self.core.apply_agent_weights():
                dt_apply = time.perf_counter() - t1
                self._apply_max = max(self._apply_max, dt_apply)
                if dt_apply > 0.05:
                    self.get_logger().warning(
                        f'rebuilding the agent from its synced weights took '
                        f'{dt_apply * 1e3:.0f} ms',
                        throttle_duration_sec=10.0,
                    )

    # -- diagnostics -------------------------------------------------------------------------
    def latency_ms(self):
        if not self._latency:
            return None
        a = np.asarray(self._latency, dtype=float) * 1e-6
        return {
            'p50': float(np.percentile(a, 50)),
            'p99': float(np.percentile(a, 99)),
            'max': float(a.max()),
            'n': int(a.size),
        }

    def _publish_diagnostics(self):
        c = self.core
        c.poll_trainer()  # statistics; the weights are applied after the next publication
        d = c.diagnostics()
        kv = []

        def add(k, v):
            if isinstance(v, float):
                v = f'{v:.6g}'
            kv.append(KeyValue(key=k, value=str(v)))

        for k in (
            'states',
            'rudders',
            'transitions',
            'published',
            'dt',
            'warm',
            'method',
            'published_method',
            'agent',
            'agent_status',
            'agent_syncs',
            'best_current',
            'best_switches',
        ):
            add(k, d[k])
        add('odom', self.n_odom)
        if self.odom_state is not None:
            add('state_source', 'odometry')
            for k in ('odom_wrong_frame', 'odom_no_twist_covariance'):
                add(k, self.odom_state.counts[k])
        add('callback_errors', self.n_callback_errors)
        for name, m in d['window'].items():
            for i, dof in enumerate('uvr'):
                add(f'{name}.rmse.{dof}', float(m['rmse'][i]))
            add(f'{name}.rmse.mean_norm', m['rmse_mean_norm'])
            u = d.get('uncertainty', {}).get(name)
            if u:
                for dof in 'uvr':
                    add(f'{name}.coverage_95.{dof}', u['coverage_95'][dof])
                    add(f'{name}.mean_std.{dof}', u['mean_std'][dof])
                add(f'{name}.coverage_95.mean', u['coverage_95_mean'])
            add(f'{name}.skill', m['skill'])
            for i, dof in enumerate('uvr'):
                add(f'{name}.r2.{dof}', float(m['r2'][i]))
                add(f'{name}.r2_increment.{dof}', float(m['r2_increment'][i]))
            add(f'{name}.n', m['n'])
        for name, h in d['horizon'].items():
            add(f'{name}.horizon_skill', h['skill'])
        if d['horizon']:
            add('horizon_s', next(iter(d['horizon'].values()))['h_s'])
        for name, lam in d['shrink'].items():
            for i, dof in enumerate('uvr'):
                add(f'{name}.shrink.{dof}', lam[i])
        st = d['agent_stats']
        add('updates_per_s', float(st.get('updates_per_s', 0.0)))
        add('updates', st.get('n_updates', 0))
        add('trainer_update_ms', float(st.get('update_ms', 0.0)))
        add('trainer_paused_s', float(st.get('paused_s', 0.0)))
        add('states_during_update', d['arrivals_during_update'])
        add('buffer_fill', st.get('buffer_fill', 0))
        add('buffer_size', st.get('buffer_size', 0))
        mr = st.get('mean_reward')
        add('mean_reward', float(mr) if isinstance(mr, (int, float)) else 'n/a')
        for reason, n in sorted(d['rejections'].items()):
            add(f'rejected.{reason}', n)
        lat = self.latency_ms()
        if lat:
            add('latency_p50_ms', lat['p50'])
            add('latency_p99_ms', lat['p99'])
            add('latency_max_ms', lat['max'])
            add('latency_n', lat['n'])
        add('callback_max_ms', self._cb_max * 1e3)
        add('weights_apply_max_ms', self._apply_max * 1e3)
        self._cb_max = self._apply_max = 0.0
        add('save_status', self.save_status)
        add('saves', self.n_saves)
        add('model_path', self.model_path)

        level = DiagnosticStatus.OK
        msg = 'learning'
        if d['agent_status'].startswith('error'):
            level, msg = DiagnosticStatus.ERROR, f'agent {d["agent_status"]}'
        elif self.save_status.startswith('error'):
            level, msg = DiagnosticStatus.WARN, f'save {self.save_status}'
        elif not d['warm']:
            level, msg = (
                DiagnosticStatus.WARN,
                f'warming up ({d["transitions"]}/{c.config.warmup_samples} transitions)',
            )
        elif (
            d['published_method']
            and d['method'] == 'per-ddpg'
            and d['published_method'] != c.agent_label
        ):
            msg = f'publishing {d["published_method"]} until {c.agent_label} is ready'
        runtime.publish_status(
            self,
            self.pub_diag,
            level,
            f'{self._status_name}: online identification',
            msg,
            kv,
        )
        now = time.monotonic()
        if now - self._last_log >= 10.0:
            self._last_log = now
            parts = [
                f'{d["states"]} states, {d["published"]} predictions '
                f'({d["published_method"] or "-"})'
            ]
            for name in (c.agent_label, 'rls', 'stack'):  # the stack only when it is kept
                m = d['window'].get(name)
                if m:
                    parts.append(f'{name} skill {m["skill"]:.3f}')
            if st.get('updates_per_s'):
                parts.append(f'{st["updates_per_s"]:.0f} updates/s')
            bad = {
                k: n
                for k, n in d['rejections'].items()
                if n and k not in ('decimated', 'dt_estimation')
            }
            if bad:
                parts.append('rejected ' + ', '.join(f'{k} {n}' for k, n in sorted(bad.items())))
            self.get_logger().info('; '.join(parts))

    # -- saving ------------------------------------------------------------------------------
    def _snapshot(self):
        """Take what to save, on the executor thread (cheap copies)."""
        c = self.core
        models = c.models()
        d = c.diagnostics()
        meta = {
            'dt': c.dt if c.dt > 0 else None,
            'ship': None,
            't_time_s': float(c.agent_stats.get('train_s', 0.0)) or None,
            'source': 'ship_ident identifier (online)',
            'online': {
                'transitions': d['transitions'],
                'states': d['states'],
                'updates': c.agent_stats.get('n_updates'),
                'rejections': d['rejections'],
            },
            'metrics': {
                'window': {
                    name: {
                        'rmse': [float(x) for x in m['rmse']],
                        'skill': m['skill'],
                        'rmse_mean_norm': m['rmse_mean_norm'],
                        'n': m['n'],
                    }
                    for name, m in d['window'].items()
                }
            },
        }
        jobs = []
        if c.agent_label in models:
            jobs.append(
                (self.model_path, _Frozen(c.agent_label, c.config.seed, models[c.agent_label]))
            )
        if 'rls' in models:
            jobs.append((self.rls_path, _Frozen('rls', c.config.seed, models['rls'])))
        return jobs, meta

    def _write(self, jobs, meta) -> str:
        """
        Save, then set ``save_status`` and only after it ``n_saves``.

        So /diagnostics (another thread) never shows a new save count beside the previous save's
        status.
        """
        from ship_ident.model_io import save_model

        if not jobs:
            self.save_status = 'nothing to save yet (warming up)'
            return self.save_status
        done = []
        for path, m in jobs:
            save_model(path, m, meta)
            done.append(os.path.basename(path))
        self.save_status = f'ok: saved {", ".join(done)} at {time.strftime("%H:%M:%S")}'
        self.n_saves += 1
        return self.save_status

    def _save_worker(self, jobs, meta):
        try:
            self._write(jobs, meta)
        except ShipIdentError as exc:
            self.save_status = f'error: {exc}'
            self.get_logger().error(f'save failed: {exc}', throttle_duration_sec=30.0)
        except Exception as exc:  # OSError and the like: report, keep predicting
            self.save_status = f'error: {type(exc).__name__}: {exc}'
            self.get_logger().error(f'save failed: {self.save_status}', throttle_duration_sec=30.0)
        finally:
            self._save_lock.release()

    def save_async(self) -> bool:
        """Start a save in a background thread; False if one is still running."""
        if not self.model_path:
            return False
        if not self._save_lock.acquire(blocking=False):
            return False
        try:
            jobs, meta = self._snapshot()
        except Exception:
            self._save_lock.release()
            raise
        self._save_thread = threading.Thread(
            target=self._save_worker, args=(jobs, meta), daemon=True, name='identifier-save'
        )
        self._save_thread.start()
        return True

    def _periodic_save(self):
        self.save_async()

    def final_save(self) -> str:
        """On shutdown: fresh weights from the worker, then a synchronous save."""
        if not self.model_path:
            return 'disabled'
        if self._save_thread is not None:
            self._save_thread.join(30.0)
        tr = self.core.trainer
        if tr is not None and tr.alive:
            got = tr.request_state(timeout=10.0)
            if got is not None:
                self.core._agent_weights = (got[0], got[1])
                self.core.agent_stats = got[2]
                self.core.apply_agent_weights()
        jobs, meta = self._snapshot()
        try:
            self._write(jobs, meta)
        except Exception as exc:
            self.save_status = f'error: {exc}'
        return self.save_status

    # -- services ----------------------------------------------------------------------------
    def _srv_save(self, request, response):
        if not self.model_path:
            response.success, response.message = False, 'model_path is not set: nothing to save to'
            return response
        if self._save_thread is not None:
            self._save_thread.join(30.0)
        try:
            jobs, meta = self._snapshot()
            self._write(jobs, meta)
            response.success = self.save_status.startswith('ok')
            response.message = self.save_status
        except Exception as exc:
            self.save_status = f'error: {exc}'
            response.success, response.message = False, self.save_status
        return response

    def _srv_reset(self, request, response):
        self.core.reset()
        self._latency.clear()
        response.success, response.message = True, 'forgot everything learned; warming up again'
        self.get_logger().info('reset: learning from scratch')
        return response

    def _on_parameters_changed(self, changed):
        if 'method' in changed:
            m = changed['method']
            if m == 'per-ddpg' and not self.core.agent_label:
                self.get_logger().warning('method per-ddpg with agent none: publishing rls')
                m = 'rls'
            self.core.config.method = m
            self.get_logger().info(f'publishing {m}')

    def close(self):
        self.core.close()


def _finish(node):
    """Save a last time on shutdown; a save problem never loses the shutdown."""
    try:
        status = node.final_save()
        if status != 'disabled':
            print(f'{NODE_NAME}: final save: {status}', file=sys.stderr)
    except Exception as exc:
        print(f'{NODE_NAME}: final save failed: {exc}', file=sys.stderr)
    node.close()


def main(args=None):
    return runtime.run(NODE_NAME, IdentifierNode, args=args, finish=_finish)


if __name__ == '__main__':
    sys.exit(main())
