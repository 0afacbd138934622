"""
ship_ident.ros start-up signal handling and ship_ident.ros.runtime, in subprocesses.

A signal handler's exception can land where Python cannot raise it (a weakref callback, a
``__del__``; seen in CI: a SIGINT 0.3 s after the player started, inside importlib's module-lock
callback): Python prints "Exception ignored ... Traceback" and goes on. The stop must still happen,
without the traceback.
"""

import subprocess
import sys

from ros_testing import ros_env

SWALLOWED = r'''
import sys
sys.argv[0] = '/opt/ros/lib/ship_ident/{entry}'      # as a node's console script: early handlers
import signal, weakref
import ship_ident.ros as r
assert r._early_handler in (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))

class A:
    pass

a = A()
# the callback raises SystemExit ...
w = weakref.ref(a, lambda _: r._early_handler(signal.SIGTERM, None))
del a  # ... where Python cannot raise it
print('still running; recorded:', r.stop_signal_received(), flush=True)
{then}
'''

RUN = r'''
from ship_ident.ros import runtime
built = []
rc = runtime.run('identifier', lambda: built.append(1))
print('rc', rc, 'built', len(built))
'''


def _run(code):
    return subprocess.run(
        [sys.executable, '-c', code], env=ros_env(), capture_output=True, text=True, timeout=120
    )


def test_swallowed_start_up_stop_is_recorded_without_a_traceback():
    p = _run(SWALLOWED.format(entry='predictor', then=''))
    assert p.returncode == 0, p.stderr
    assert 'still running; recorded: True' in p.stdout, p.stdout
    assert 'Traceback' not in p.stderr and 'Exception ignored' not in p.stderr, p.stderr


def test_runtime_run_stops_at_once_after_a_swallowed_stop():
    """
    Stop at once after a swallowed stop in runtime.run.

    main() of the identifier and predictor (runtime.run): a recorded stop means the node is not
    even built, status 0.
    """
    p = _run(SWALLOWED.format(entry='identifier', then=RUN))
    assert p.returncode == 0, p.stderr
    assert 'rc 0 built 0' in p.stdout, (p.stdout, p.stderr)
    assert 'Traceback' not in p.stderr, p.stderr


def test_other_unraisable_errors_are_still_reported():
    code = SWALLOWED.format(
        entry='simulator',
        then='''
class B:
    def __del__(self):
        raise ValueError('a real bug')
b = B(); del b
''',
    )
    p = _run(code)
    assert 'a real bug' in p.stderr, p.stderr


IMPORT_STOP = r'''
import importlib, os, signal, sys
sys.argv[0] = '/opt/ros/lib/ship_ident/simulator'    # as the node's console script: early handlers
from ship_ident.ros import entry                      # what the console script imports first
real = importlib.import_module

def import_with_a_stop(name, *a):
    if name == 'ship_ident.ros.simulator_node':
        # a SIGINT while rclpy's C extension loads: its loader turns the handler's exit into an
        # ImportError
        try:
            os.kill(os.getpid(), signal.SIGINT)
        except BaseException as exc:
            raise ImportError('librcl: import failed') from exc
    return real(name, *a)

importlib.import_module = import_with_a_stop
sys.exit(entry.simulator())
'''


def test_stop_signal_while_the_node_module_is_imported_is_a_quiet_exit():
    p = _run(IMPORT_STOP)
    assert p.returncode == 0, p.stderr
    assert 'Traceback' not in p.stderr and 'ImportError' not in p.stderr, p.stderr


HALF_BUILT = r'''
import rclpy
from rclpy.node import Node
from ship_ident.errors import ShipIdentError
from ship_ident.ros import runtime

made = []


class HalfBuilt(Node):
    def __init__(self):
        super().__init__('half_built_probe')
        made.append(self)
        self.add_on_set_parameters_callback(self._cb)  # a cycle: only a GC pass would free it
        raise ShipIdentError('parameter x: out of range')

    def _cb(self, params):
        return None

    def destroy_node(self):
        raise AssertionError('the subclass override must not be called on a half-built node')


rc = runtime.run('half_built', HalfBuilt)
node = made[0]
# rclpy's Node.destroy_node already ran: its services and publishers are gone, so is the rcl node
print('entities left', len(list(node.publishers)) + len(list(node.services)))
try:
    node.get_name()
    print('handle alive')
except Exception as exc:
    print('handle destroyed:', type(exc).__name__)
print('rc', rc)
'''


def test_a_node_whose_constructor_fails_is_destroyed_before_shutdown():
    """
    A half-built node is destroyed at once, not by a garbage collection at exit.

    Its rcl node, parameter services and rosout publisher are held in a reference cycle here (a
    parameter callback, a bound method): without :func:`runtime.construct` they would outlive
    ``rclpy.shutdown()``.
    """
    p = _run(HALF_BUILT)
    assert p.returncode == 0, p.stderr
    assert 'rc 2' in p.stdout, p.stdout + p.stderr
    assert 'entities left 0' in p.stdout, p.stdout + p.stderr
    assert 'handle destroyed: InvalidHandle' in p.stdout, p.stdout + p.stderr
    assert 'half_built: error: parameter x: out of range' in p.stderr, p.stderr
    assert 'Traceback' not in p.stderr, p.stderr
