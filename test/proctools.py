"""
Process and environment pieces shared by the tests and the benchmarks (no side effects).

Import as ``from proctools import ...`` (test/ is on ``sys.path`` in the tests; a benchmark puts it
there). Unlike :mod:`ros_testing`, importing this module sets nothing in the environment, so a
benchmark that chooses its own DDS domain can use it.
"""

import os
import signal
import subprocess
import threading
from pathlib import Path


def stat_fields(pid):
    """
    Return the fields of ``/proc/<pid>/stat`` after the command name, or None.

    The fields: state, ppid, ...
    """
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None


def children(pid):
    """Pids of the direct children of ``pid`` (from /proc)."""
    out = []
    for d in os.listdir('/proc'):
        if not d.isdigit():
            continue
        fields = stat_fields(d)
        try:
            if fields is not None and int(fields[1]) == pid:
                out.append(int(d))
        except (IndexError, ValueError):
            continue
    return out


def pid_alive(pid):
    """Whether ``pid`` exists and is neither a zombie nor dead."""
    fields = stat_fields(pid)
    return fields is not None and fields[0] not in ('Z', 'X')


def rss_kb(pid):
    """Resident memory of ``pid`` in kB (VmRSS), or None when it is gone."""
    try:
        with open(f'/proc/{pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def stop_process(p: subprocess.Popen, timeout: float = 20.0, sig=signal.SIGINT):
    """
    Stop a subprocess; returns its exit status.

    Sends ``sig`` to ``p`` if it is still running, waits up to ``timeout`` s, then SIGKILLs it.
    """
    if p.poll() is None:
        p.send_signal(sig)
    try:
        p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait(10)
    return p.returncode


class SpinThread:
    """
    Spin an rclpy executor in a daemon thread until :meth:`close` (or the end of a ``with``).

    ``spin_once(timeout_sec)`` in a loop, so that closing takes at most that long; :meth:`close`
    joins the thread (up to ``join_s``) and shuts the executor down. The caller keeps the main
    thread for its own pacing (a feeder that sleeps to each message's time, a test driver).
    """

    def __init__(self, executor, timeout_sec: float = 0.05, join_s: float = 5.0):
        self.executor, self._timeout, self._join_s = executor, timeout_sec, join_s
        self._running = True
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while self._running:
            self.executor.spin_once(timeout_sec=self._timeout)

    def close(self):
        self._running = False
        self._thread.join(self._join_s)
        self.executor.shutdown(timeout_sec=1.0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def add_install_paths(env: dict, install_dir) -> dict:
    """
    ``env`` plus what ``source install/setup.bash`` would set for this package.

    For the colcon install in ``install_dir``: its site-packages first on PYTHONPATH, its prefix
    first on AMENT_PREFIX_PATH (``env`` is changed in place and returned).
    """
    prefix = Path(install_dir) / 'ship_ident'
    site = sorted(prefix.glob('lib/python3*/site-packages'))
    if site:
        env['PYTHONPATH'] = _prepend(str(site[0]), env.get('PYTHONPATH'))
    env['AMENT_PREFIX_PATH'] = _prepend(str(prefix), env.get('AMENT_PREFIX_PATH'))
    return env


def _prepend(first: str, rest) -> str:
    return os.pathsep.join([first] + [p for p in [rest] if p])
