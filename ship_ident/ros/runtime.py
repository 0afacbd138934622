"""
What the identifier and predictor entry points share: stop handling, the spin loop, main().

SIGINT/SIGTERM only set a flag that the spin loop checks (rclpy's own handlers are not installed),
so no KeyboardInterrupt lands inside the executor or a message conversion and a node always stops
in order. An exception raised while a message is taken or handled is counted on the node
(``n_callback_errors``), logged with throttling, and spinning goes on.
"""

from __future__ import annotations

import os
import signal
import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.callback_groups import CallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64

import ship_ident.ros as ship_ident_ros
from ship_ident.errors import ShipIdentError
from ship_ident.ros import params
from ship_ident.ros.odom_state import OdometryState


class PolledGroup(CallbackGroup):
    """
    Callback group the executor never runs.

    The node takes its subscriptions' messages itself (:func:`take_queued`), e.g. the rudder at
    the moment a state arrives.

    Used for the inputs that only matter when a state comes: the executor then wakes once per state
    instead of once per message (the rudder is published just before each state, and every wake-up
    of rclpy's executor costs a few hundred microseconds on the path of the state behind it).
    """

    def can_execute(self, entity) -> bool:
        return False

    def beginning_execution(self, entity) -> bool:
        return False

    def ending_execution(self, entity) -> None:
        pass


def take_queued(sub, callback, limit=1000) -> int:
    """
    Take up to ``limit`` messages waiting on ``sub`` and pass each to ``callback(msg, info)``.

    Returns how many. An error while taking one (a message rclpy cannot convert) is raised to the
    caller after the messages before it were handled.
    """
    n = 0
    for _ in range(limit):
        with sub.handle:
            got = sub.handle.take_message(sub.msg_type, sub.raw)
        if got is None:
            break
        n += 1
        callback(*got)
    return n


def take_polled(node, *subscriptions) -> None:
    """
    Take what waits on each ``(subscription, callback)`` of a :class:`PolledGroup`.

    A message rclpy cannot convert is counted and logged (:func:`count_and_log`) and the rest
    still taken.
    """
    for sub, callback in subscriptions:
        try:
            take_queued(sub, callback)
        except Exception as exc:      # noqa: BLE001 - counted and logged, the node stays up
            count_and_log(node, exc)


def create_polled_subscriptions(node, qos, *specs, period_s: float = 0.1):
    """
    Create subscriptions in one :class:`PolledGroup`, each ``(msg_type, topic, callback)``.

    They are for inputs that only matter when a state comes (the node takes them itself,
    :func:`take_polled`, when it does); a steady timer takes them every ``period_s`` so that they
    are counted while no state comes. Returns the subscriptions, in the order given.
    """
    group = PolledGroup()
    subs = [
        node.create_subscription(msg_type, topic, callback, qos, callback_group=group)
        for msg_type, topic, callback in specs
    ]
    pairs = [(sub, cb) for sub, (_, _, cb) in zip(subs, specs)]
    node.create_timer(
        period_s, lambda: take_polled(node, *pairs), clock=Clock(clock_type=ClockType.STEADY_TIME)
    )
    return subs


def subscribe_ship_inputs(node, qos, state_source: str):
    """
    Subscribe the state, rudder and odometry inputs of the identifier or the predictor.

    ``state_source`` 'twist': the state from ``ship/state`` (``node._on_state``), the rudder and
    the odometry polled (taken at each state and by a 10 Hz timer, never woken for by the
    executor). 'odometry': the state is the body twist of ``ship/odom``
    (``node._on_odom_state``, checked by an :class:`OdometryState`), the rudder polled. Returns
    ``(odom_state, sub_rudder, sub_odom)``: ``odom_state`` None for 'twist', ``sub_odom`` None
    for 'odometry'.
    """
    if state_source == 'odometry':
        odom_state = OdometryState(node.get_logger())
        node.create_subscription(Odometry, 'ship/odom', node._on_odom_state, qos)
        (sub_rudder,) = create_polled_subscriptions(
            node, qos, (Float64, 'ship/rudder', node._on_rudder)
        )
        return odom_state, sub_rudder, None
    node.create_subscription(TwistStamped, 'ship/state', node._on_state, qos)
    sub_rudder, sub_odom = create_polled_subscriptions(
        node,
        qos,
        (Float64, 'ship/rudder', node._on_rudder),
        (Odometry, 'ship/odom', node._on_odom),
    )
    return None, sub_rudder, sub_odom


def publish_status(node, pub, level, name: str, message: str, values, hardware_id='ship'):
    """Publish one DiagnosticStatus on ``pub`` (a /diagnostics publisher), stamped now."""
    st = DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id, values=values
    )
    arr = DiagnosticArray(status=[st])
    arr.header.stamp = node.get_clock().now().to_msg()
    pub.publish(arr)


def model_dir_check(text):
    """Parameter check of a model directory path: None when acceptable, else the reason."""
    if '\x00' in text:
        return 'a path cannot contain NUL'
    path = os.path.expanduser(text)
    if text and os.path.exists(path) and not os.path.isdir(path):
        return f'{text} exists and is not a directory'
    return None


def install_stop_handlers(also=None):
    """
    Make SIGINT/SIGTERM append to the returned ``stop`` list.

    The handler also records the signal for :func:`ship_ident.ros.stop_signal_received`, then
    calls ``also(signum)`` if given (which may raise a :class:`ship_ident.ros.StopSignal`). A stop
    recorded before, e.g. one Python swallowed during the imports, is in ``stop`` already; one
    that Python swallows later is dropped without its traceback
    (:func:`ship_ident.ros.quiet_swallowed_stops`). Returns (stop, previous handlers for
    :func:`restore_handlers`).
    """
    stop = [signal.SIGINT] if ship_ident_ros.stop_signal_received() else []

    def on_signal(signum, frame):
        stop.append(signum)
        ship_ident_ros.note_stop_signal(signum)
        if also is not None:
            also(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    ship_ident_ros.quiet_swallowed_stops()
    return stop, previous


def restore_handlers(previous) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def init_or_report(node_name: str, args, previous) -> bool:
    """
    Run ``rclpy.init`` without rclpy's signal handlers.

    The caller installed its own, ``previous`` being what they replaced. A malformed
    ``--ros-args`` rule or params file is one error line, the handlers are restored and False is
    returned (the caller exits with status 2).
    """
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        return True
    except params.RCLError as exc:
        print(f'{node_name}: error: {params.rcl_error_text(exc)}', file=sys.stderr)
        restore_handlers(previous)
        return False


def make_executor(context, events=False):
    """
    Return the executor a node spins in.

    ``events``: rclpy's EventsExecutor (``rclpy.experimental``, in C++: a message costs a fraction
    of what the SingleThreadedExecutor's Python wait set costs), where this rclpy has it, else the
    SingleThreadedExecutor. Only for nodes whose callback groups are all plain (the
    EventsExecutor does not ask a group :meth:`CallbackGroup.can_execute`, so :class:`PolledGroup`
    subscriptions would be taken by it).
    """
    if events:
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:  # an older Jazzy rclpy: the Python executor
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def spin_until_signalled(node, stop, on_error, events=False):
    """
    Spin ``node`` until ``stop`` (a list the signal handlers append to) is non-empty.

    An exception raised while the executor takes or handles a message (e.g. rclpy's
    ``RuntimeError: Unable to convert call argument '0' to Python object`` from ``take_message``
    when a message cannot be converted) is passed to ``on_error`` and spinning goes on: one bad
    message must not end a node that runs for weeks. ``events``: see :func:`make_executor`.
    """
    executor = make_executor(node.context, events)
    executor.add_node(node)
    try:
        while not stop:
            try:
                executor.spin_once(timeout_sec=0.1)
            except (KeyboardInterrupt, ExternalShutdownException):
                raise
            except ShipIdentError:
                raise
            except Exception as exc:       # noqa: BLE001 - counted and logged, the node stays up
                on_error(exc)
    finally:
        executor.shutdown(timeout_sec=1.0)


def count_and_log(node, exc):
    """
    Count and log, throttled, a message that could not be handled.

    The count is ``node.n_callback_errors``.
    """
    node.n_callback_errors += 1
    node.get_logger().error(
        f'message dropped: {type(exc).__name__}: {exc}', throttle_duration_sec=10.0
    )


def construct(node_class):
    """
    Return ``node_class()``; if its ``__init__`` raises, destroy what it had made, then re-raise.

    A node's constructor can fail after rclpy's ``Node.__init__`` created the rcl node, its
    parameter services and the rosout publisher (a parameter out of range, say). Dropped, that
    half-built node goes when its last reference does: at once, or, held in a reference cycle (a
    bound method registered as a parameter callback), at some later garbage collection, possibly
    after ``rclpy.shutdown()`` or during interpreter exit. Here it is destroyed at once, the way a
    finished node is (its entities first, then the rcl node), before the context is shut down.
    """
    node = node_class.__new__(node_class)
    try:
        node.__init__()
    except BaseException:
        # rclpy's own destroy_node, not a subclass override (which may need attributes the
        # constructor never set); an error here (Node.__init__ failed before it had a handle) is
        # dropped: the constructor's exception is the one to report
        try:
            Node.destroy_node(node)
        except Exception:
            pass
        raise
    return node


def run(node_name: str, make_node, args=None, finish=None) -> int:
    """
    Run the body of a node's ``main(args)``.

    Init, build with ``make_node()`` (a node class is built by :func:`construct`), spin until
    signalled, ``finish(node)`` (e.g. a final save) before the node is destroyed. A
    ShipIdentError while building or spinning is one error line and status 2; a signal is a clean
    stop, status 0. A node with a true ``events_executor`` attribute spins in the EventsExecutor
    (:func:`make_executor`).
    """
    rc = 0
    node = None
    previous = {}
    try:
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as exc:  # bad --ros-args and the like: one line, not a traceback
            if isinstance(exc, KeyboardInterrupt):
                raise
            print(f'{node_name}: error: {exc}', file=sys.stderr)
            return 2
        stop, previous = install_stop_handlers()
        try:
            if not stop:
                node = construct(make_node) if isinstance(make_node, type) else make_node()
            if node is not None and not stop:
                spin_until_signalled(
                    node,
                    stop,
                    lambda exc: count_and_log(node, exc),
                    events=getattr(node, 'events_executor', False),
                )
        except ShipIdentError as exc:
            print(f'{node_name}: error: {exc}', file=sys.stderr)
            rc = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # a clean stop, then finish() below
    finally:
        if node is not None:
            if finish is not None:
                finish(node)
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
        restore_handlers(previous)
    return rc
