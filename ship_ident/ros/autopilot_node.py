"""
The ``autopilot`` node: a heading autopilot that steers the ship by ``ship/rudder_command``.

``ros2 run ship_ident autopilot [--ros-args -p controller:=mpc -p model_path:=DIR ...]``

========================  ================================  =====================================
topic                     type                              content
========================  ================================  =====================================
``ship/state`` (in)       geometry_msgs/TwistStamped        body twist FLU (u, v, r); a state may
                                                            trigger a command (one per control
                                                            period, on the state stamps' clock)
``ship/odom`` (in)        nav_msgs/Odometry                 heading (ENU yaw of the quaternion)
``ship/rudder`` (in)      std_msgs/Float64                  actual rudder (rad), the MPC's state
``ship/heading_setpoint`` std_msgs/Float64                  (in) setpoint, ENU yaw (rad, REP 103)
``ship/rudder_command``   std_msgs/Float64                  rudder command (rad, + to starboard)
``/diagnostics``          diagnostic_msgs/DiagnosticArray   1 Hz: setpoint, commands, rejections
                                                            by reason, solve time p50/p99
========================  ================================  =====================================

Setpoint: the parameter ``heading_setpoint_deg`` (a compass heading, degrees clockwise from North,
changeable at run time) or the topic ``ship/heading_setpoint``; the latest of the two wins. A
non-finite setpoint on the topic is rejected and counted.

Controllers (the logic is :mod:`ship_ident.control`; this node only translates):

* ``pd``: the PID autopilot of Fossen (2011) §15.3.1, pole placement on the first-order Nomoto
  model of ``ship`` (fitted to its simulator's ±5° rudder steps, or ``nomoto_k``/``nomoto_t``);
* ``mpc``: model-predictive control through the model directory at ``model_path`` (the
  identifier's saves or ``ship-ident train``), reloaded when the directory is replaced (checked
  every ``model_check_period_s``; a replacement that does not load keeps the running model, counted
  ``model_reload_failed``). Rudder limits and servo from ``ship``. With ``wait_for_model`` and no
  model there yet, ``pd`` steers until the first save appears, then the MPC takes over.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from std_msgs.msg import Float64

from ship_ident.errors import ShipIdentError
from ship_ident.ros import conversions as cv
from ship_ident.ros import params, runtime

NODE_NAME = 'autopilot'


class AutopilotError(ShipIdentError):
    """The autopilot cannot start (no model for the MPC, a model it cannot load)."""


PARAMETERS = (
    params.ParamSpec(
        'controller',
        'pd',
        'pd: PID pole placement on the Nomoto model (Fossen 2011 '
        '§15.3.1); mpc: model-predictive control on the model at model_path',
        choices=('pd', 'mpc'),
        read_only=True,
    ),
    params.ParamSpec(
        'ship',
        'mariner',
        'the ship steered: its rudder limits and servo, and ' '(pd) its Nomoto model',
        choices=('mariner', 'usv'),
        read_only=True,
    ),
    params.ParamSpec(
        'heading_setpoint_deg',
        0.0,
        'heading setpoint, compass degrees clockwise '
        'from North (the topic ship/heading_setpoint also sets it; the latest wins)',
        range=(0.0, 360.0),
    ),
    params.ParamSpec(
        'control_period_s',
        0.0,
        'seconds (state stamps) between commands; 0 = every '
        'state (pd) or the ship default (mpc: Mariner 2 s, USV 0.2 s)',
        range=(0.0, 60.0),
        read_only=True,
    ),
    params.ParamSpec(
        'nomoto_k',
        0.0,
        'pd: Nomoto gain K (1/s); 0 = fitted to the ship simulator',
        range=(0.0, 100.0),
        read_only=True,
    ),
    params.ParamSpec(
        'nomoto_t',
        0.0,
        'pd: Nomoto time constant T (s); 0 = fitted to the ship ' 'simulator',
        range=(0.0, 1.0e4),
        read_only=True,
    ),
    params.ParamSpec(
        'pd_zeta', 0.9, 'pd: closed-loop relative damping', range=(0.1, 5.0), read_only=True
    ),
    params.ParamSpec(
        'pd_saturation_error_deg',
        20.0,
        'pd: heading error (deg) at which the '
        'proportional term alone reaches the rudder limit (sets Kp, then wn)',
        range=(1.0, 180.0),
        read_only=True,
    ),
    params.ParamSpec(
        'model_path',
        '',
        'mpc: model directory (identifier save or ship-ident train ' '--out); required for mpc',
        read_only=True,
        check=runtime.model_dir_check,
        constraints='the path of a model directory (metadata.json + ' 'weights.safetensors)',
    ),
    params.ParamSpec(
        'wait_for_model',
        False,
        'mpc: with no model at model_path yet, steer with '
        'pd until one is saved there (the identifier learning online), then hand '
        'over',
        read_only=True,
    ),
    params.ParamSpec(
        'model_check_period_s',
        2.0,
        'mpc: wall seconds between checks whether '
        'model_path was replaced (then reloaded); 0 = never',
        range=(0.0, 3600.0),
        read_only=True,
    ),
    params.ParamSpec(
        'horizon_s',
        0.0,
        'mpc: prediction horizon (s); 0 = 1.5 L/U of the ship ' '(Mariner 31 s, USV 4.6 s)',
        range=(0.0, 600.0),
        read_only=True,
    ),
    params.ParamSpec(
        'mpc_blocks',
        5,
        'mpc: piecewise-constant command intervals over the horizon',
        range=(1, 50),
        read_only=True,
    ),
    params.ParamSpec(
        'mpc_max_iter',
        6,
        'mpc: residual evaluations per solve (least_squares ' 'max_nfev)',
        range=(1, 200),
        read_only=True,
    ),
    params.ParamSpec(
        'mpc_disturbance_gain',
        0.5,
        'mpc: gain of the integrating disturbance estimate (offset-free MPC: a biased model '
        'still settles on the setpoint); 0 = off',
        range=(0.0, 1.0),
        read_only=True,
    ),
    params.ParamSpec(
        'max_heading_age_s',
        1.0,
        'a state more than this (s) from the last odom '
        'heading gets no command (counted stale_state)',
        range=(0.001, 60.0),
        read_only=True,
    ),
    params.ParamSpec(
        'qos_depth',
        10,
        'keep-last depth of the input subscriptions',
        range=(1, 10_000),
        read_only=True,
    ),
)


def _model_stamp(path: str):
    """
    Return what changes when a model directory is replaced.

    That is the metadata file's inode and mtime.
    """
    try:
        st = os.stat(os.path.join(os.path.expanduser(path), 'metadata.json'))
    except OSError:
        return None
    return (st.st_ino, st.st_mtime_ns, st.st_size)


class AutopilotNode(Node):
    """ship/state + ship/odom + ship/rudder + setpoint -> ship/rudder_command."""

    def __init__(self):
        super().__init__(NODE_NAME)
        from ship_ident import control

        self.control = control
        self.params = params.declare(self, PARAMETERS, on_change=self._on_parameters_changed)
        p = self.params.values()
        self.ship = p['ship']
        self.counts = {'model_reload_failed': 0}
        self.n_reloads = 0
        self.n_callback_errors = 0
        servo = control.RudderServo.of_ship(self.ship)
        self._model_stamp = None
        if p['controller'] == 'pd':
            controller = self._make_pd()
            period = p['control_period_s']
        else:
            self.model_path = p['model_path']
            if p['wait_for_model'] and self.model_path and _model_stamp(self.model_path) is None:
                self.get_logger().info(f'no model at {self.model_path} yet: pd until one is saved')
                controller = self._make_pd()
                period = 0.0
            else:
                controller = self._load_mpc()
                self._model_stamp = _model_stamp(self.model_path)
                period = controller.config.control_period_s
            if p['model_check_period_s'] > 0:
                self.create_timer(
                    p['model_check_period_s'],
                    self._check_model,
                    clock=Clock(clock_type=ClockType.STEADY_TIME),
                )
        self.core = control.Autopilot(
            controller,
            servo.max_angle,
            period,
            p['max_heading_age_s'],
            setpoint=math.radians(p['heading_setpoint_deg']),
        )
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=p['qos_depth'],
            reliability=ReliabilityPolicy.BEST_EFFORT,
        )
        self.pub_cmd = self.create_publisher(Float64, 'ship/rudder_command', 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(TwistStamped, 'ship/state', self._on_state, qos)
        self.create_subscription(Odometry, 'ship/odom', self._on_odom, qos)
        self.create_subscription(Float64, 'ship/rudder', self._on_rudder, qos)
        self.create_subscription(Float64, 'ship/heading_setpoint', self._on_setpoint, 10)
        self.create_timer(
            1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    # -- controllers -------------------------------------------------------------------------
    def _make_pd(self):
        control, p = self.control, self.params.values()
        nomoto = control.fit_nomoto(self.ship)
        if p['nomoto_k'] > 0 or p['nomoto_t'] > 0:
            if not (p['nomoto_k'] > 0 and p['nomoto_t'] > 0):
                raise AutopilotError('give both nomoto_k and nomoto_t (or neither)')
            nomoto = control.Nomoto(p['nomoto_k'], p['nomoto_t'], nomoto.delta_0)
        gains = control.PIDGains.for_ship(
            self.ship, nomoto, zeta=p['pd_zeta'], saturation_error_deg=p['pd_saturation_error_deg']
        )
        self.get_logger().info(
            f'pd on {self.ship}: Nomoto K {nomoto.K:.4g} 1/s, T {nomoto.T:.4g} s; '
            f'Kp {gains.Kp:.4g}, Kd {gains.Kd:.4g} s, Ki {gains.Ki:.4g} 1/s '
            f'(wn {gains.wn:.4g} rad/s, '
            f'zeta {gains.zeta:g})'
        )
        return control.PIDAutopilot(
            gains, control.RudderServo.of_ship(self.ship).max_angle, nomoto.delta_0
        )

    def _load_mpc(self):
        from ship_ident.model_io import ModelIOError, load_model

        p = self.params.values()
        if not self.model_path:
            raise AutopilotError(
                'controller mpc needs model_path (a model directory saved by the '
                'identifier or ship-ident train --out)'
            )
        try:
            method, meta = load_model(self.model_path)
        except ModelIOError as exc:
            raise AutopilotError(str(exc)) from None
        dt = meta.get('dt')
        if not isinstance(dt, (int, float)) or not dt > 0:
            raise AutopilotError(
                f'{self.model_path}: the model does not record its sample ' 'interval dt'
            )
        cfg = {
            'blocks': p['mpc_blocks'],
            'max_iter': p['mpc_max_iter'],
            'disturbance_gain': p['mpc_disturbance_gain'],
        }
        if p['horizon_s'] > 0:
            cfg['horizon_s'] = p['horizon_s']
        if p['control_period_s'] > 0:
            cfg['control_period_s'] = p['control_period_s']
        try:
            mpc = self.control.make_mpc(self.ship, method, float(dt), **cfg)
        except ShipIdentError as exc:
            raise AutopilotError(f'{self.model_path}: {exc}') from None
        self.get_logger().info(
            f'mpc on {self.ship}: {meta.get("method")} from {self.model_path} '
            f'(dt {dt:g} s, horizon {mpc.H * mpc.dt:g} s, '
            f'{mpc.n_blocks} blocks, period {mpc.config.control_period_s:g} s)'
        )
        return mpc

    def _check_model(self):
        stamp = _model_stamp(self.model_path)
        if stamp is None or stamp == self._model_stamp:
            return
        self._model_stamp = stamp
        try:
            mpc = self._load_mpc()
            self.core.set_controller(mpc)
            self.core.period = mpc.config.control_period_s
            self.n_reloads += 1
        except AutopilotError as exc:
            self.counts['model_reload_failed'] += 1
            self.get_logger().error(
                f'model not reloaded (keeping the running one): {exc}', throttle_duration_sec=10.0
            )

    # -- inputs ------------------------------------------------------------------------------
    def _on_parameters_changed(self, changed):
        if 'heading_setpoint_deg' in changed:
            self.core.set_setpoint(math.radians(changed['heading_setpoint_deg']))
            self.get_logger().info(f'heading setpoint {changed["heading_setpoint_deg"]:g} deg')

    def _on_setpoint(self, msg: Float64):
        if self.core.set_setpoint(cv.yaw_to_heading(msg.data)):
            deg = math.degrees(self.core.setpoint) % 360.0
            self.get_logger().info(f'heading setpoint {deg:.2f} deg (from ship/heading_setpoint)')
        else:
            self.get_logger().warning(
                f'heading setpoint {msg.data!r} rejected (not finite)', throttle_duration_sec=5.0
            )

    def _on_rudder(self, msg: Float64):
        self.core.on_rudder(cv.rudder_from_ros(msg.data))

    def _on_odom(self, msg: Odometry):
        q = msg.pose.pose.orientation
        norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
        if not (math.isfinite(norm) and abs(norm - 1.0) < 0.01):
            self.core.counts['heading_nonfinite'] += 1
            return
        yaw = cv.quaternion_to_yaw(q.x / norm, q.y / norm, q.z / norm, q.w / norm)
        self.core.on_heading(cv.stamp_to_sec(msg.header.stamp), cv.yaw_to_heading(yaw))

    def _on_state(self, msg: TwistStamped):
        tw = msg.twist
        u, v, r = cv.body_flu_to_frd(tw.linear.x, tw.linear.y, tw.angular.z)
        cmd = self.core.on_state(cv.stamp_to_sec(msg.header.stamp), u, v, r)
        if cmd is not None:
            self.pub_cmd.publish(Float64(data=cv.rudder_to_ros(cmd)))

    # -- diagnostics -------------------------------------------------------------------------
    def _publish_diagnostics(self):
        c = self.core
        kv = [
            KeyValue(key='controller', value=self.params['controller']),
            KeyValue(
                key='setpoint_deg',
                value='' if c.setpoint is None else f'{math.degrees(c.setpoint) % 360.0:.6g}',
            ),
            KeyValue(key='commands', value=str(c.n_commands)),
            KeyValue(
                key='last_command', value='' if c.last_command is None else f'{c.last_command:.6g}'
            ),
            KeyValue(key='model_reloads', value=str(self.n_reloads)),
            KeyValue(key='callback_errors', value=str(self.n_callback_errors)),
        ]
        for reason, n in sorted({**c.counts, **self.counts}.items()):
            kv.append(KeyValue(key=f'rejected.{reason}', value=str(n)))
        times = list(c.controller.solve_times)[-1000:]
        if times:
            a = np.asarray(times) * 1e3
            kv.append(KeyValue(key='solve_p50_ms', value=f'{np.percentile(a, 50):.4g}'))
            kv.append(KeyValue(key='solve_p99_ms', value=f'{np.percentile(a, 99):.4g}'))
        del c.controller.solve_times[:-1000]
        bad = sum(c.counts.values()) + sum(self.counts.values())
        runtime.publish_status(
            self,
            self.pub_diag,
            DiagnosticStatus.WARN if bad else DiagnosticStatus.OK,
            f'{self.get_name()}: heading control',
            f'{self.params["controller"]} autopilot',
            kv,
        )


def main(args=None):
    return runtime.run(NODE_NAME, AutopilotNode, args=args)


if __name__ == '__main__':
    sys.exit(main())
