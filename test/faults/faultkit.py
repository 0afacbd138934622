"""
Helpers of the fault suite (import as ``from faultkit import ...``; a unique module name).

Processes under test write their output to files (never to pipes nobody reads: a chatty node
would block on a full pipe), and are always stopped by the fixtures that started them.
"""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from proctools import children, pid_alive  # noqa: F401  (re-exported)
from ros_testing import installed_env, ros_env  # noqa: F401  (re-exported)

HERE = Path(__file__).resolve().parent
DRIVER = HERE / 'driver.py'
PARAM_PROBE = HERE / 'param_probe.py'
OBSERVER_PLAYER = HERE.parent / 'ros' / 'observer_player.py'


def bad_message_phases():
    """
    Return the bad-message phases of the identifier's and the predictor's streams, in order.

    Both stream suites send them after their warm-up; fresh dicts on every call.
    """
    return [
        dict(name='bad_values', kind='bad_values', n=90),
        dict(name='bad_unused_fields', kind='bad_unused', n=60),
        dict(name='bad_rudder', kind='bad_rudder', n=60),
        dict(name='bad_odom', kind='bad_odom', n=40),
        dict(name='zero_negative_stamps', kind='bad_stamps', n=40, variants=['zero', 'negative']),
        dict(name='future_stamps', kind='bad_stamps', n=20, variants=['future']),
        dict(name='settle_future', kind='good', n=60),
        dict(name='invalid_nanosec', kind='bad_stamps', n=20, variants=['nanosec']),
        dict(name='settle_nanosec', kind='good', n=60),
        dict(name='duplicates', kind='duplicates', n=40),
        dict(name='single_late', kind='late', n=100, every=10, lag=3),
    ]


# a bad phase and the good phase after it whose first states still count against it
SETTLE = {'future_stamps': 'settle_future', 'invalid_nanosec': 'settle_nanosec'}
# rejection reasons that mean "dropped" (the others were predicted for but not paired)
DROP_REASONS = (
    'nonfinite',
    'out_of_range',
    'zero_stamp',
    'duplicate',
    'out_of_order',
    'no_rudder',
    'rudder_nonfinite',
    'rudder_out_of_range',
    'future_stamp',
    'bad_stamp',
)

# lines a node or the CLI writes on purpose: ROS log lines ("[INFO] [...] [node]: ...")
_ROS_LOG = re.compile(r'^\[(DEBUG|INFO|WARN|WARNING|ERROR|FATAL)\] \[')


class Proc:
    """A started process whose stdout+stderr go to a log file."""

    def __init__(self, args, cwd, env, log: Path, preexec_fn=None):
        self.args = [str(a) for a in args]
        self.log_path = Path(log)
        self._f = open(self.log_path, 'w')
        self.p = subprocess.Popen(
            self.args,
            cwd=str(cwd),
            env=env,
            stdout=self._f,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=preexec_fn,
        )
        self.pid = self.p.pid
        self.kids = set()
        _STARTED.append(self)

    def alive(self):
        return self.p.poll() is None

    def text(self):
        try:
            if not self._f.closed:
                self._f.flush()
            return self.log_path.read_text(errors='replace')
        except OSError:
            return ''

    def stop(self, sig=signal.SIGINT, timeout=30.0):
        """
        Send ``sig`` (if still running), wait; SIGKILL after ``timeout``.

        Returns the exit status.
        The children it had (the identifier's training worker) are remembered for :meth:`cleanup`.
        """
        if self.p.poll() is None:
            self.kids.update(children(self.pid))
            try:
                self.p.send_signal(sig)
            except ProcessLookupError:
                pass
        try:
            self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait(10)
        self._f.close()
        return self.p.returncode

    def kill(self):
        return self.stop(signal.SIGKILL, 10.0)

    def cleanup(self):
        """
        Stop the process and kill whatever of its children outlived it.

        SIGINT, then SIGKILL after 10 s: a SIGKILLed DDS participant can leave a stale
        shared-memory port behind.
        """
        if self.alive():
            self.stop(signal.SIGINT, 10.0)
        for k in self.kids:
            if pid_alive(k):
                try:
                    os.kill(k, signal.SIGKILL)
                except OSError:
                    pass


_STARTED = []


def cleanup_all():
    """Kill every process this test process started (and their leftover children)."""
    for p in _STARTED:
        p.cleanup()
    _STARTED.clear()


def wait_gone(pids, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(pid_alive(p) for p in pids):
            return True
        time.sleep(0.1)
    return not any(pid_alive(p) for p in pids)


def run_driver(plan: dict, tmp: Path, name: str, timeout=240.0):
    """Run driver.py with ``plan`` in its own process; returns its JSON summary (and the log)."""
    plan_path = tmp / f'{name}.plan.json'
    out = tmp / f'{name}.out.json'
    plan_path.write_text(json.dumps(plan))
    p = subprocess.run(
        [sys.executable, str(DRIVER), str(plan_path), str(out), '--timeout', str(timeout)],
        cwd=str(tmp),
        env=ros_env(),
        capture_output=True,
        text=True,
        timeout=timeout + 60,
    )
    assert (
        out.exists()
    ), f'driver wrote nothing (rc {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}'
    res = json.loads(out.read_text())
    res['_driver_rc'] = p.returncode
    res['_driver_log'] = (p.stdout + p.stderr)[-3000:]
    return res


def start_driver(plan: dict, tmp: Path, name: str, timeout=240.0):
    """driver.py in the background; ``finish_driver`` collects it."""
    plan_path = tmp / f'{name}.plan.json'
    plan_path.write_text(json.dumps(plan))
    out = tmp / f'{name}.out.json'
    proc = Proc(
        [sys.executable, DRIVER, plan_path, out, '--timeout', timeout],
        tmp,
        ros_env(),
        tmp / f'{name}.driver.log',
    )
    proc.out = out
    return proc


def finish_driver(proc, timeout=300.0):
    try:
        proc.p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass
    proc.stop(signal.SIGINT, 10.0)
    assert proc.out.exists(), f'driver wrote nothing:\n{proc.text()[-3000:]}'
    res = json.loads(proc.out.read_text())
    res['_driver_rc'] = proc.p.returncode
    res['_driver_log'] = proc.text()[-3000:]
    return res


def run_probe(node: str, tmp: Path, name: str, extra=(), timeout=120.0):
    out = tmp / f'{name}.params.json'
    p = subprocess.run(
        [sys.executable, str(PARAM_PROBE), str(out), '--node', node] + list(extra),
        cwd=str(tmp),
        env=ros_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert (
        out.exists()
    ), f'probe wrote nothing (rc {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}'
    res = json.loads(out.read_text())
    res['_rc'] = p.returncode
    res['_log'] = (p.stdout + p.stderr)[-3000:]
    return res


def probe_params(node, node_name, tmp, name, writable_ok, stop_timeout=20.0, probe_timeout=120.0):
    """
    Probe the parameters of a started node, then stop it with SIGINT.

    :func:`run_probe` against ``node`` (a :class:`Proc` named ``node_name``). Returns the probe's
    JSON with the node's side: ``_alive`` (still running after the attempts), ``_rc`` (its exit
    status), ``_log`` (its output); the probe's own exit status and output as ``_probe_rc``,
    ``_probe_log``.
    """
    try:
        res = run_probe(
            node_name, tmp, name, ['--writable-ok', writable_ok], timeout=probe_timeout
        )
        res['_probe_rc'], res['_probe_log'] = res.pop('_rc'), res.pop('_log')
        res['_alive'] = node.alive()
    finally:
        rc = node.stop(signal.SIGINT, stop_timeout)
    res['_rc'] = rc
    res['_log'] = node.text()
    return res


def error_lines(text):
    """
    Return the lines of a failed start that say what is wrong.

    That is everything that is not a ROS INFO/WARN log line and not empty.
    """
    out = []
    for line in text.splitlines():
        s = line.strip()
        if not s:
            continue
        m = _ROS_LOG.match(s)
        if m and m.group(1) in ('DEBUG', 'INFO', 'WARN', 'WARNING'):
            continue
        out.append(s)
    return out


def assert_one_clear_error(rc, text, words=(), what=''):
    """
    Assert exit status 2, no traceback, exactly one line of error, naming ``words``.

    An entry of ``words`` that is a tuple is named by any of its words.
    """
    lines = error_lines(text)
    ctx = f'{what}: rc {rc}, output:\n{text[-2500:]}'
    assert 'Traceback' not in text, ctx
    assert rc == 2, ctx
    assert len(lines) == 1, f'expected one error line, got {len(lines)}; ' + ctx
    low = lines[0].lower()
    assert 'error' in low, ctx
    for w in words:
        alts = (w,) if isinstance(w, str) else tuple(w)
        assert any(a.lower() in low for a in alts), (
            f'{alts} not in the error line {lines[0]!r}; ' + ctx
        )
    return lines[0]


def diag_int(d, key, default=0):
    if not d or key not in d:
        return default
    try:
        return int(float(d[key]))
    except ValueError:
        return default


def rejections(d):
    return {k[len('rejected.'):]: diag_int(d, k) for k in (d or {}) if k.startswith('rejected.')}


MAX_LOST_SHARE = 0.5


def lost_messages(ph, before, after):
    """
    Return how many of a phase's /ship/state and /ship/rudder messages never reached the node.

    The nodes take their inputs best effort into a keep-last queue (``qos_depth``): a node that
    stalls for longer than its queue lasts (a loaded machine: the suite has seen it at a load
    average of 5) loses the oldest messages before it ever sees them. That is the transport's loss,
    not the node's: the node counts every state it receives (``states`` on /diagnostics) and every
    rudder it accepts (``rudders``) or rejects (``rejected.rudder_*``), so the sent minus the
    counted is what it never saw, and a count that should equal N may fall short by at most that.
    Fails the calling test when more than ``MAX_LOST_SHARE`` of the phase was lost (too little left
    to check).
    """
    n_states = int(ph['state_msgs'])
    n_rudders = sum(v for k, v in ph['sent'].items() if k.endswith('rudder'))
    got = deltas(before, after)
    seen_rudders = (
        diag_int(after, 'rudders')
        - diag_int(before, 'rudders')
        + sum(n for k, n in got.items() if k.startswith('rudder_'))
    )
    seen_states = diag_int(after, 'states') - diag_int(before, 'states')
    lost = max(0, n_states - seen_states) + max(0, n_rudders - seen_rudders)
    assert lost <= MAX_LOST_SHARE * (n_states + n_rudders), (
        f"{ph['name']}: {lost} of {n_states + n_rudders} messages never reached the node (a "
        'loaded machine): too many to check its counts'
    )
    return lost


def deltas(before, after):
    a, b = rejections(before), rejections(after)
    return {k: b.get(k, 0) - a.get(k, 0) for k in set(a) | set(b) if b.get(k, 0) - a.get(k, 0)}


def record(res: dict, tmp: Path, name: str):
    """Keep a driver summary for docs/hardening.md (under results/faults/ when the repo allows)."""
    from ros_testing import REPO

    d = Path(os.environ.get('SHIP_IDENT_FAULT_RESULTS', REPO / 'results' / 'faults'))
    try:
        d.mkdir(parents=True, exist_ok=True)
        (d / f'{name}.json').write_text(json.dumps(res, default=float))
    except OSError:
        pass


# =============================================================================================
# parameter checks (on the JSON of param_probe.py)
# =============================================================================================
_SYSTEM_PARAMS = ('use_sim_time', 'start_type_description_service')
P_BOOL, P_INT, P_DOUBLE, P_STRING = 1, 2, 3, 4


def own_params(probe):
    return {
        n: d
        for n, d in probe['describe'].items()
        if n not in _SYSTEM_PARAMS and not n.startswith('qos_overrides')
    }


def check_descriptors(probe):
    """
    Check that every parameter of the node's table is described and constrained.

    Each has a description, and a range (numbers) or a choice list or stated constraint
    (strings); booleans are their own choice list.
    """
    assert not probe['errors'], probe['errors']
    bad = []
    for n, d in own_params(probe).items():
        if not d['description'].strip():
            bad.append(f'{n}: no description')
        if d['type'] == P_DOUBLE and not d['floating_point_range']:
            bad.append(f'{n}: double without a floating_point_range')
        elif d['type'] == P_INT and not d['integer_range']:
            bad.append(f'{n}: integer without an integer_range')
        elif d['type'] == P_STRING and not d['additional_constraints'].strip():
            bad.append(
                f'{n}: string without a choice list or stated constraint '
                '(additional_constraints is empty)'
            )
        elif d['type'] not in (P_BOOL, P_INT, P_DOUBLE, P_STRING):
            bad.append(f'{n}: type {d["type"]} has no range or choice list')
    assert own_params(probe), 'no parameters described'
    assert not bad, '\n'.join(bad)


def check_runtime_refusals(probe):
    assert not probe['errors'], probe['errors']
    assert probe['attempts'], 'no attempts were made'
    bad = []
    for a in probe['attempts']:
        what = f'{a["service"]} {a["name"]} := {a["value"]} ({a["label"]})'
        if a['successful']:
            bad.append(f'{what}: accepted')
        elif not a['reason'].strip():
            bad.append(f'{what}: refused without a reason')
        if a['after'] != a['before']:
            bad.append(f'{what}: value changed from {a["before"]!r} to {a["after"]!r}')
    for a in probe.get('atomic', []):
        if a['bad'] is not None:
            if a['successful'] or a['after'] != a['before']:
                bad.append(
                    f'atomic {a["good"]} + bad {a["bad"]}: successful={a["successful"]}, '
                    f'{a["before"]} -> {a["after"]} (half applied)'
                )
            elif not a['reason'].strip():
                bad.append(f'atomic {a["good"]} + bad {a["bad"]}: refused without a reason')
        elif not a['successful'] or a['after'][a['good'][0]] != a['good'][1]:
            bad.append(
                f'atomic valid {a["good"]} alone: not applied ({a["reason"]}, now {a["after"]})'
            )
    assert probe.get('_alive', True), 'the node died during the parameter attempts'
    assert not bad, f'{len(bad)} of {len(probe["attempts"])} attempts misbehaved:\n' + '\n'.join(
        bad[:60]
    )


def startup_values(probe):
    """One invalid command-line value per parameter (``NAME:=TEXT``, label)."""
    out = []
    for n, d in own_params(probe).items():
        if d['type'] == P_DOUBLE and d['floating_point_range']:
            lo, hi = d['floating_point_range'][0]
            out.append((f'{n}:={hi + max(1.0, abs(hi)):.10g}', 'above range'))
        elif d['type'] == P_INT and d['integer_range']:
            lo, hi = d['integer_range'][0]
            out.append((f'{n}:={lo - 1}', 'below range'))
        elif d['type'] == P_STRING and d['additional_constraints'].startswith('one of'):
            out.append((f'{n}:=no-such-choice', 'not a choice'))
        elif d['type'] == P_BOOL:
            out.append((f'{n}:=maybe', 'wrong type'))
    doubles = [n for n, d in own_params(probe).items() if d['type'] == P_DOUBLE]
    if doubles:
        out.append((f'{doubles[0]}:=.nan', 'nan'))
    return out


def check_startup_refusals(exe, env, probe, tmp, base_args=(), workers=3):
    """
    Start the node once per invalid value: exit 2, one error line naming the parameter.

    ``workers`` processes run at a time, each worker's one after the other in a ROS domain of its
    own. In one shared domain they discovered each other, and Fast DDS 2.14 can deadlock when a
    participant is destroyed while a remote one's endpoints are being removed (seen once in CI and
    caught here with gdb: the exiting node's ``rmw_destroy_node`` -> ``destroy_participant`` ->
    ``DomainParticipant::set_listener`` waiting on a discovery callback blocked on a lock; the
    process printed its error line and never exited).
    """
    from concurrent.futures import ThreadPoolExecutor

    def one(item, env_w):
        arg, label = item
        name = arg.split(':=')[0]
        p = subprocess.Popen(
            [str(exe), '--ros-args'] + list(base_args) + ['-p', arg],
            cwd=str(tmp),
            env=env_w,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            out, err = p.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
            return f'-p {arg} ({label}): no exit within 90 s; its output:\n' + (out + err)[-3000:]
        try:
            assert_one_clear_error(p.returncode, out + err, [name], what=f'-p {arg} ({label})')
            return None
        except AssertionError as exc:
            return str(exc)[:600]

    def chunk(w):
        # this session's domain (20-99, ros_testing) + 100 + w: private too, and within 0-232
        env_w = dict(env, ROS_DOMAIN_ID=str(int(env['ROS_DOMAIN_ID']) + 100 + w))
        return [one(item, env_w) for item in vals[w::workers]]

    vals = startup_values(probe)
    assert vals
    with ThreadPoolExecutor(workers) as ex:
        fails = [f for part in ex.map(chunk, range(workers)) for f in part if f]
    assert (
        not fails
    ), f'{len(fails)} of {len(vals)} bad start-up values misbehaved:\n\n' + '\n\n'.join(fails)
