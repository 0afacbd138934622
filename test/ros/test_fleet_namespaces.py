"""
Three vessels on one DDS graph, in three namespaces, without crosstalk.

Three vessels on one DDS graph: three installed simulators (different ships and seeds) and three
identifiers in the namespaces /v1, /v2, /v3 (config/fleet/vN.yaml, as launch/fleet.launch.py gives
them), observed from a fourth process. No crosstalk: each identifier counts only its own vessel's
states, each learns (RLS skill over persistence on /diagnostics and on its own predictions), and
the predictions are on /vN/ship/prediction, stamped with that vessel's own state stamps.
"""

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

from ros_testing import installed_env, ros_env

HERE = Path(__file__).resolve().parent
VESSELS = ('v1', 'v2', 'v3')
DT_MS = 100


def _ms(ns):
    """
    Return a stamp in whole milliseconds.

    The predictions' stamps (state + dt) carry float rounding.
    """
    return int(round(ns / 1e6))


def _start(args, cwd, env):
    return subprocess.Popen(
        [str(a) for a in args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _stop(proc, timeout=30.0):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err


def test_three_vessels_in_namespaces_without_crosstalk(ros_executable, colcon_install, tmp_path):
    share = Path(colcon_install) / 'ship_ident' / 'share' / 'ship_ident' / 'config' / 'fleet'
    out = tmp_path / 'fleet.json'
    obs = _start(
        [
            sys.executable,
            HERE / 'observer_fleet.py',
            out,
            '--vessels',
            *VESSELS,
            '--timeout',
            120,
            '--min-states',
            600,
            '--skill',
            0.5,
        ],
        tmp_path,
        ros_env(),
    )
    procs = []
    for v in VESSELS:
        vessel_file = share / f'{v}.yaml'
        assert vessel_file.is_file()
        procs.append(
            _start(
                [
                    ros_executable('identifier'),
                    '--ros-args',
                    '-r',
                    f'__ns:=/{v}',
                    '--params-file',
                    vessel_file,
                    '-p',
                    'method:=rls',
                    '-p',
                    'agent:=none',
                    '-p',
                    'warmup_samples:=200',
                ],
                tmp_path,
                installed_env(colcon_install),
            )
        )
        procs.append(
            _start(
                [
                    ros_executable('simulator'),
                    '--ros-args',
                    '-r',
                    f'__ns:=/{v}',
                    '--params-file',
                    vessel_file,
                    '-p',
                    'real_time_factor:=5.0',
                    '-p',
                    'duration_s:=600.0',
                    '-p',
                    'wait_for_subscribers_s:=30.0',
                    '-p',
                    'log_period_s:=0.0',
                ],
                tmp_path,
                installed_env(colcon_install),
            )
        )
    try:
        o_out, o_err = obs.communicate(timeout=160)
    finally:
        if obs.poll() is None:
            obs.kill()
            obs.communicate()
        results = [_stop(p) for p in procs]
    assert out.exists(), o_err + ''.join(r[2][-2000:] for r in results)
    rec = json.loads(out.read_text())
    assert rec['ok'], (json.dumps(rec['status'])[:3000], [r[2][-1500:] for r in results])
    stamps = {v: {_ms(s[0]) for s in rec['records'][v]['state']} for v in VESSELS}
    speeds = {}
    for v in VESSELS:
        st = rec['status'][f'{v}/identifier: online identification']
        n_own = len(rec['records'][v]['state'])
        # the identifier's count never exceeds its own vessel's stream (crosstalk would triple it)
        assert 600 <= int(st['states']) <= n_own + 20, (v, st['states'], n_own)
        assert float(st['rls.skill']) > 0.5
        preds = rec['records'][v]['prediction']
        assert len(preds) > 100, v
        # every prediction is stamped with the time of one of this vessel's own next states
        own = [p for p in preds if _ms(p[0]) in stamps[v]]
        assert len(own) >= 0.95 * len(preds), (v, len(own), len(preds))
        for w in VESSELS:
            if w != v:  # exact ns: vessels started in the same millisecond share ms stamps
                assert not {s[0] for s in rec['records'][v]['state']} & {
                    s[0] for s in rec['records'][w]['state']
                }
        states = {_ms(s[0]): np.array(s[1:4]) for s in rec['records'][v]['state']}
        err, pers = [], []
        for p in preds:
            prev, nxt = states.get(_ms(p[0]) - DT_MS), states.get(_ms(p[0]))
            if prev is not None and nxt is not None:
                err.append(np.array(p[1:4]) - nxt)
                pers.append(prev - nxt)
        skill = 1.0 - float(
            np.mean(
                np.sqrt(np.mean(np.square(err), axis=0))
                / np.sqrt(np.mean(np.square(pers), axis=0))
            )
        )
        assert skill > 0.3, (v, skill)
        speeds[v] = float(np.median([s[1] for s in rec['records'][v]['state']]))
    # different ships: the Mariner (about 7.7 m/s) and the USV (about 2.5 m/s) apart
    assert speeds['v2'] < 4.0 < min(speeds['v1'], speeds['v3']), speeds
