"""
Fault suite of the installed ``identifier`` (docs/hardening.md), driven from other processes.

* ``stream``: one identifier (method rls published, the per-ddpg agent training in its worker
  process all along) fed by test/faults/driver.py with an adversarial plan: NaN/Inf/absurd values
  in every field (hypothesis), bad rudders and odometry, zero/negative/far-future/invalid stamps,
  duplicates, single late messages, a sustained jump back, a burst of 10 000 messages, a long
  silence, a rudder that stops, a state topic that stops, a best-effort publisher, an incompatible
  subscriber, then good data again at 100 Hz. The checks compare the rejection counters on
  /diagnostics before and after each phase with what was sent, the transitions formed with the
  good samples sent, and the predictions' one-step error with persistence's.
* faults: SIGKILL at random moments and during saves, SIGTERM/SIGINT, a read-only and a full model
  directory, resuming.
* untrusted model directories (pickle that would create a marker file, truncated, mismatched,
  garbage JSON, other version or dt).
* parameters over the parameter services, and bad values at start-up.

Where the node does not meet these requirements, these tests fail (on purpose; see
docs/hardening.md).
"""

import json
import os
import random
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from faultkit import (
    DROP_REASONS,
    HERE,
    SETTLE,
    Proc,
    assert_one_clear_error,
    bad_message_phases,
    children,
    deltas,
    diag_int,
    finish_driver,
    installed_env,
    lost_messages,
    probe_params,
    record,
    ros_env,
    start_driver,
    wait_gone,
)
import badfiles

DT = 0.1
WARMUP = 200

PLAN = [
    # warm-up, with bad data mixed in before the scaler is fixed
    dict(name='warm_good', kind='good', n=60),
    dict(name='warm_bad_values', kind='bad_values', n=60),
    dict(name='warm_bad_rudder', kind='bad_rudder', n=40),
    dict(name='warm_rest', kind='good', n=250),
    dict(name='baseline', kind='good', n=300),
    # bad messages
    *bad_message_phases(),
    dict(name='settle_1', kind='good', n=30),
    dict(name='jump_back', kind='good', n=200, shift_s=-40.0),
    dict(name='burst', kind='burst', n=5000, diag_wait_s=8.0),  # 10 000 messages (state + rudder)
    dict(name='after_burst', kind='good', n=100),
    dict(name='silence', kind='silence', seconds=4.0, advance_s=4.0),
    dict(name='after_silence', kind='good', n=100),
    dict(name='rudder_stops', kind='good', n=60, rudder=False),
    dict(name='rudder_back', kind='good', n=60),
    dict(name='state_stops', kind='good', n=60, state=False),
    dict(name='state_back', kind='good', n=60),
    dict(name='best_effort_publisher', kind='good', n=150, qos='best_effort'),
    # good data again, 100 Hz, training on: learning continues, the node keeps up
    dict(name='final_100hz', kind='good', n=1000, rate_hz=100),
]
PHASE = {p['name']: i for i, p in enumerate(PLAN)}


def _dom_env(domain):
    # the SIGKILL test: its own domain, DDS over UDP only (no shared-memory transport to wedge)
    return {'ROS_DOMAIN_ID': domain, 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'} if domain else {}


def _identifier(ros_executable, install, tmp, name, params=(), preexec_fn=None, domain=None):
    # /diagnostics at 4 Hz: each phase's counters are read as soon as the node has taken it in
    args = [
        ros_executable('identifier'),
        '--ros-args',
        '-p',
        'method:=rls',
        '-p',
        f'dt:={DT}',
        '-p',
        f'warmup_samples:={WARMUP}',
        '-p',
        'diagnostics_period_s:=0.25',
    ] + [a for kv in params for a in ('-p', kv)]
    env = installed_env(install, **_dom_env(domain))
    return Proc(args, tmp, env, tmp / f'{name}.log', preexec_fn=preexec_fn)


def _other_domain():
    """
    Return a DDS domain for the SIGKILL test alone.

    A DDS domain for the SIGKILL test alone: a participant killed at a random moment can leave
    Fast DDS shared-memory state behind that makes a later participant of the same domain hang at
    start-up (seen twice in this suite); it must not take the other tests with it.
    """
    return str((int(os.environ['ROS_DOMAIN_ID']) + 100) % 200 + 21)


# =============================================================================================
# the adversarial stream
# =============================================================================================
@pytest.fixture(scope='module')
def stream(ros_executable, colcon_install, tmp_path_factory):
    tmp = tmp_path_factory.mktemp('ident_stream')
    model = tmp / 'model'
    node = _identifier(
        ros_executable,
        colcon_install,
        tmp,
        'identifier',
        [f'model_path:={model}', 'save_period_s:=3600.0'],
    )
    try:
        drv = start_driver({'dt': DT, 'wait_s': 90, 'phases': PLAN}, tmp, 'stream', timeout=300)
        res = finish_driver(drv, timeout=400)
        alive_at_end = node.alive()
        kids = children(node.pid)
        rc = node.stop(signal.SIGINT, 40)
        trainer_gone = wait_gone(kids, 10)
    finally:
        if node.alive():
            node.stop(signal.SIGINT, 10)
    res['_node_rc'] = rc
    res['_node_alive_at_end'] = alive_at_end
    res['_trainer_gone'] = trainer_gone
    res['_log'] = node.text()
    record({k: v for k, v in res.items() if k != '_log'}, tmp, 'identifier_stream')
    return res, model


def _phase(res, name):
    i = PHASE[name]
    ph = res['phases'][i]
    before = res['phases'][i - 1]['diag'] if i > 0 else res['diag_before']
    return ph, before, ph['diag']


def _trans(before, after):
    return diag_int(after, 'transitions') - diag_int(before, 'transitions')


def test_driver_ran_the_whole_plan(stream):
    res, _ = stream
    assert res['_driver_rc'] == 0 and not res['errors'], res['errors'] or res['_driver_log']
    assert len(res['phases']) == len(PLAN)
    assert all(p['diag'] is not None for p in res['phases']), [
        p['name'] for p in res['phases'] if p['diag'] is None
    ]


def test_node_stays_up_and_stops_cleanly(stream):
    res, _ = stream
    assert res['_node_alive_at_end'] and res['node_alive'], res['_log'][-3000:]
    assert res['_node_rc'] == 0, res['_log'][-3000:]
    assert 'Traceback' not in res['_log'], res['_log'][-5000:]
    assert res['_trainer_gone'], 'the training worker outlived the node'


@pytest.mark.parametrize(
    'name',
    [
        'warm_bad_values',
        'bad_values',
        'warm_bad_rudder',
        'bad_rudder',
        'zero_negative_stamps',
        'duplicates',
        'single_late',
    ],
)
def test_each_rejection_counted_by_reason(stream, name):
    res, _ = stream
    ph, before, after = _phase(res, name)
    got = deltas(before, after)
    lost = lost_messages(ph, before, after)  # 0 unless the machine was loaded
    for reason, n in ph['expect'].items():
        assert n - lost <= got.get(reason, 0) <= n, (
            f'{name}: sent {n} messages to be rejected as {reason!r} ({lost} messages of the '
            f'phase never reached the node); the counters moved by {got}'
        )


@pytest.mark.parametrize('name', ['future_stamps', 'invalid_nanosec'])
def test_impossible_stamps_rejected_without_losing_good_data(stream, name):
    """
    Reject impossible stamps without losing good data.

    A state stamped 11 days or more ahead of the stream (or with nanosec >= 1e9, an invalid Time)
    is a bad message: it must be counted as a rejection, must not open a new segment, and the good
    states around it must still be paired.
    """
    res, _ = stream
    ph, before, _ = _phase(res, name)
    settle, _, after = _phase(res, SETTLE[name])  # the phase after it
    got = deltas(before, after)
    n_bad = sum(ph['expect'].values())
    n_good = ph['sent']['good_state'] + settle['sent']['good_state']
    dropped = sum(got.get(r, 0) for r in DROP_REASONS)
    # a message the transport lost costs at most two transitions and may start a segment
    lost = lost_messages(ph, before, ph['diag']) + lost_messages(settle, ph['diag'], after)
    trans = _trans(before, after)
    assert (
        n_bad - lost <= dropped <= n_bad + lost
        and got.get('segments', 0) <= lost
        and n_good - 2 * lost <= trans <= n_good
    ), (
        f'{name}: {n_bad} bad stamps among {ph["sent"]["good_state"]} good states '
        f'(+{settle["sent"]["good_state"]} after them) -> counters {got}, '
        f'{trans} transitions formed (expected {n_good}, no segment; {lost} messages never '
        'reached the node)'
    )
    assert (
        res['by_phase'].get('-1', {}).get('predictions', 0) == 0
    ), f'predictions published for states that were not good ones: {res["by_phase"].get("-1")}'


@pytest.mark.parametrize(
    'name',
    [
        'warm_bad_values',
        'bad_values',
        'bad_unused_fields',
        'warm_bad_rudder',
        'bad_rudder',
        'bad_odom',
        'zero_negative_stamps',
        'duplicates',
        'single_late',
        'best_effort_publisher',
    ],
)
def test_no_good_data_lost(stream, name):
    """
    Check that no good data are lost.

    Every good state sent in the phase was paired with its predecessor: the bad messages between
    them cost nothing.
    """
    res, _ = stream
    ph, before, after = _phase(res, name)
    n_good = ph['sent'].get('good_state', 0) + ph['sent'].get('state_bad_unused_fields', 0)
    # a message the transport lost costs at most two transitions and may start a segment
    lost = lost_messages(ph, before, after)
    trans = _trans(before, after)
    assert n_good - 2 * lost <= trans <= n_good, (
        f'{name}: {n_good} good states, {trans} transitions ({lost} messages never reached the '
        f'node); counters {deltas(before, after)}'
    )
    assert deltas(before, after).get('segments', 0) <= lost


def test_nothing_bad_reaches_the_predictions(stream):
    res, _ = stream
    bp = res['by_phase']
    assert all(v['nonfinite'] == 0 for v in bp.values()), {
        k: v['nonfinite'] for k, v in bp.items()
    }
    assert res['predictions']['reliable'] > 2000


def test_scaler_and_models_untouched_by_bad_data(stream):
    """
    Check that the scalers and models are untouched by bad data.

    Bad values were sent during the warm-up (while the scalers were being fitted): the saved
    models' MaxAbs scales must be those of the good data, finite.
    """
    from ship_ident.maneuvers import ManeuverRun
    from ship_ident.model_io import load_model

    res, model = stream
    run = ManeuverRun(ship='mariner', maneuver='zigzag', angle_deg=20.0, rate_hz=1 / DT, seed=0)
    good = np.array(
        [[s.u, s.v, s.r, s.delta] for s in (run.step() for _ in range(res['samples_drawn']))]
    )
    maxabs = np.abs(good).max(axis=0)
    assert 'final save: ok' in res['_log'], res['_log'][-3000:]
    for path in (model, Path(str(model) + '-rls')):
        method, meta = load_model(path)
        scale = np.asarray(method.scaler.scale, dtype=float)
        assert np.all(np.isfinite(scale)), (path, scale)
        # per-ddpg widens its warm-up MaxAbs by scale_margin, with floors min_scale (per_ddpg.py)
        # rls: a headroom factor (rls.py), applied on the first fit and on growth
        hp = getattr(method, 'hp', None)
        margin = float(getattr(hp, 'scale_margin', getattr(method, 'headroom', 1.0)))
        floor = np.asarray(getattr(hp, 'min_scale', np.zeros(4)), dtype=float)
        bound = np.maximum(maxabs * margin, floor)
        assert np.all(scale[:4] <= bound * (1 + 1e-9) + 1e-12), (path, scale, bound)
        tensors = method.get_state()[1]
        assert all(np.all(np.isfinite(np.asarray(t))) for t in tensors.values()), path


def test_replay_buffer_holds_only_good_transitions(stream):
    res, _ = stream
    d = res['diag_last']
    fill = diag_int(d, 'buffer_fill')
    assert 0 < fill <= diag_int(d, 'transitions'), (fill, diag_int(d, 'transitions'))
    assert diag_int(d, 'buffer_size') >= fill


def _error_in_baseline_units(r, base):
    # the phase's settled one-step RMSE per DOF over the baseline's persistence RMSE (one fixed
    # yardstick for every phase: a phase where a DOF hardly changes, e.g. r on a steady stretch
    # of the zigzag, has a persistence RMSE near zero and its own skill is then ill-conditioned)
    e = np.asarray(r.get('rmse_settled', [np.inf] * 3), dtype=float)
    pe = np.asarray(base['persistence_rmse_settled'], dtype=float)
    return float(np.mean(e / pe))


def test_predictions_for_good_data_stay_as_good(stream):
    res, _ = stream
    bp = res['by_phase']
    b = bp[str(PHASE['baseline'])]
    base = b['skill_settled']
    assert base > 0.9, b
    base_err = _error_in_baseline_units(b, b)
    for name in (
        'bad_values',
        'bad_unused_fields',
        'bad_rudder',
        'bad_odom',
        'zero_negative_stamps',
        'duplicates',
        'single_late',
        'after_burst',
        'after_silence',
        'rudder_back',
        'state_back',
        'best_effort_publisher',
        'final_100hz',
    ):
        r = bp.get(str(PHASE[name]), {})
        # as good: as much better than persistence as in the baseline phase, or (where the
        # phase's own persistence is near zero) an error no larger on the baseline's yardstick
        err = _error_in_baseline_units(r, b)
        assert r.get('skill_settled', -1) >= base - 0.05 or err <= base_err + 0.05, (
            f'{name}: skill {r.get("skill_settled")} vs baseline {base:.4f}, error in the '
            f'baseline\'s persistence units {err:.4f} vs {base_err:.4f}: {r}'
        )


def test_learning_continues_after_faults(stream):
    res, _ = stream
    ph, before, after = _phase(res, 'final_100hz')
    assert _trans(before, after) >= 0.95 * ph['sent']['good_state'], deltas(before, after)
    base = res['phases'][PHASE['baseline']]['diag']
    assert diag_int(after, 'updates') > diag_int(base, 'updates') > 0, 'the agent stopped training'
    assert float(after['rls.skill']) > 0.9


def test_sustained_jump_back_is_a_new_segment(stream):
    res, _ = stream
    ph, before, after = _phase(res, 'jump_back')
    got = deltas(before, after)
    assert got.get('segments', 0) == 1, got
    assert _trans(before, after) >= ph['sent']['good_state'] - 2, (got, _trans(before, after))
    assert res['by_phase'][str(PHASE['jump_back'])]['predictions'] >= ph['sent']['good_state'] - 2


def test_burst_is_dropped_not_queued(stream):
    """
    Drop a burst instead of queueing it.

    10 000 states + rudders in about a second: the node drops what it cannot take (bounded
    queues) and is back to live predictions right after, instead of working off a backlog.
    """
    res, _ = stream
    ph, before, after = _phase(res, 'burst')
    nxt = res['by_phase'][str(PHASE['after_burst'])]
    n_after = res['phases'][PHASE['after_burst']]['sent']['good_state']
    assert nxt['predictions'] >= 0.95 * n_after, nxt
    # counted in messages, not milliseconds: right after the burst each prediction comes before a
    # couple more states were sent (a node working off 10 000 queued messages would be thousands
    # behind)
    assert nxt['behind']['p50'] <= 2 and nxt['behind']['max'] <= 100, nxt['behind']


def test_long_silence(stream):
    res, _ = stream
    ph, before, after = _phase(res, 'silence')
    assert ph['notes']['diagnostics_during'] >= 2, 'no /diagnostics while the inputs were silent'
    nph, nb, na = _phase(res, 'after_silence')
    assert deltas(nb, na).get('gap', 0) == 1, deltas(nb, na)
    # the first state after the silence holds the rudder from before it (stale): n - 2 transitions
    assert _trans(nb, na) >= nph['sent']['good_state'] - 2, deltas(nb, na)


def test_rudder_stops_while_states_continue(stream):
    res, _ = stream
    ph, before, after = _phase(res, 'rudder_stops')
    got = deltas(before, after)
    assert _trans(before, after) <= 2, (got, _trans(before, after))
    assert got.get('stale_rudder', 0) >= ph['sent']['good_state'] - 3, got
    nph, nb, na = _phase(res, 'rudder_back')
    assert _trans(nb, na) >= nph['sent']['good_state'] - 2, deltas(nb, na)


def test_state_stops_while_rudder_continues(stream):
    res, _ = stream
    ph, before, after = _phase(res, 'state_stops')
    assert diag_int(after, 'states') == diag_int(before, 'states')
    assert diag_int(after, 'rudders') - diag_int(before, 'rudders') == ph['sent']['good_rudder']
    nph, nb, na = _phase(res, 'state_back')
    assert _trans(nb, na) >= nph['sent']['good_state'] - 2, deltas(nb, na)


def test_qos_mismatches(stream):
    """
    Check QoS mismatches.

    Best-effort and reliable publishers both reach the node; reliable and best-effort
    subscribers both get every prediction; a subscriber asking for transient-local durability
    (incompatible) gets nothing and does not disturb anything.
    """
    res, _ = stream
    pr = res['predictions']
    assert pr['best_effort'] >= 0.99 * pr['reliable'] > 0, pr
    assert pr.get('transient_local', 0) == 0 and res['incompatible_qos_events'] >= 1, pr


def test_100hz_with_training_keeps_up(stream):
    """
    Keep up with 100 Hz input while the agent trains.

    Resources: 1000 states at 100 Hz with the agent training: a prediction for nearly
    every state, and the lag from state publication to prediction publication does not grow.
    """
    res, _ = stream
    ph, before, after = _phase(res, 'final_100hz')
    n = ph['sent']['good_state']
    bp = res['by_phase'][str(PHASE['final_100hz'])]
    assert bp['predictions'] >= 0.95 * n, bp
    assert diag_int(after, 'states') - diag_int(before, 'states') >= 0.95 * n
    # keeping up, counted in messages: each prediction is out before a few more states were sent,
    # never a queue's worth (qos_depth 100) behind, and the count does not grow over the phase
    behind = bp['behind']
    assert behind['p50'] <= 2 and behind['max'] < 100, behind
    # a queue that grows over the phase would add hundreds; a few is a loaded machine's stall
    assert behind['p50_last_third'] <= behind['p50_first_third'] + 5, behind


def test_rejections_are_logged_with_throttling(stream):
    res, _ = stream
    log = res['_log']
    lines = [ln for ln in log.splitlines() if 'rejected' in ln]
    assert lines, 'no log line reports the rejections'
    # the run lasted about a minute and rejected thousands of messages: a few lines, not thousands
    assert len(lines) <= res['elapsed_s'] / 5 + 5, len(lines)


# =============================================================================================
# faults: kills, signals, disks
# =============================================================================================
def _sim(ros_executable, install, tmp, name, rtf=10.0, domain=None):
    env = installed_env(install, **_dom_env(domain))
    return Proc(
        [
            ros_executable('simulator'),
            '--ros-args',
            '-p',
            f'real_time_factor:={rtf}',
            '-p',
            'publish_clock:=false',
            '-p',
            'log_period_s:=0.0',
        ],
        tmp,
        env,
        tmp / f'{name}.log',
    )


def _observe(tmp, name, until, timeout=60.0, extra=(), domain=None):
    """test/ros/observer_identifier.py (reused): until the diagnostics conditions hold."""
    out = tmp / f'{name}.json'
    p = subprocess.run(
        [
            sys.executable,
            str(HERE.parent / 'ros' / 'observer_identifier.py'),
            str(out),
            '--timeout',
            str(timeout),
            '--no-records',
        ]
        + [a for u in until for a in ('--until', u)]
        + list(extra),
        cwd=tmp,
        env=ros_env(**_dom_env(domain)),
        capture_output=True,
        text=True,
        timeout=timeout + 40,
    )
    rec = json.loads(out.read_text()) if out.exists() else {'ok': False, 'diagnostics': []}
    rec['_rc'] = p.returncode
    return rec


def _wait_for(pred, timeout, step=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def _loadable(model):
    from ship_ident.model_io import load_model

    a, ma = load_model(model)
    b, mb = load_model(str(model) + '-rls')
    return ma, mb


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT], ids=['SIGTERM', 'SIGINT'])
def test_signal_shuts_down_cleanly_and_saves(ros_executable, colcon_install, tmp_path, sig):
    model = tmp_path / 'model'
    sim = _sim(ros_executable, colcon_install, tmp_path, 'sim')
    node = _identifier(
        ros_executable,
        colcon_install,
        tmp_path,
        'ident',
        [f'model_path:={model}', 'save_period_s:=3600.0'],
    )
    try:
        rec = _observe(
            tmp_path, 'obs', [f'transitions>{WARMUP + 200}', 'agent_syncs>0'], timeout=90
        )
        assert rec['ok'], rec.get('diagnostics', [])[-1:]
        seen = diag_int(rec['diagnostics'][-1], 'transitions')
        kids = children(node.pid)
        rc = node.stop(sig, 40)
        log = node.text()
        assert rc == 0 and 'Traceback' not in log, log[-3000:]
        assert 'final save: ok' in log, log[-3000:]
        assert wait_gone(kids, 10), 'the training worker outlived the node'
        ma, mb = _loadable(model)
        assert ma['online']['transitions'] >= seen and mb['online']['transitions'] >= seen
    finally:
        for p in (sim, node):
            if p.alive():
                p.stop(signal.SIGINT, 10)


def _readonly(path: Path):
    """Make ``path`` (a directory) unwritable even for root; returns an undo function."""
    if os.geteuid() != 0:
        os.chmod(path, 0o555)
        return lambda: os.chmod(path, 0o755)
    r = subprocess.run(['chattr', '+i', str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.fail(f'cannot make {path} read-only as root (chattr +i: {r.stderr.strip()})')
    return lambda: subprocess.run(['chattr', '-i', str(path)], capture_output=True)


def _full_disk(path: Path):
    """
    Make a directory on a full filesystem: a 4 MiB tmpfs (as root) filled up; return (dir, undo).

    4 MiB: once the filler is gone, room for the atomic swap's two copies of both models (the
    agent's is about 0.55 MB; with 1 MiB the second save after the space came back failed again).
    Without root, the node is started under RLIMIT_FSIZE instead (see _fsize_limit).
    """
    path.mkdir()
    r = subprocess.run(
        ['mount', '-t', 'tmpfs', '-o', 'size=4m', 'tmpfs', str(path)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        return None, lambda: None
    filler = path / 'filler'
    with open(filler, 'wb') as f:
        try:
            while True:
                f.write(b'\0' * 65536)
        except OSError:
            pass
    return filler, lambda: subprocess.run(['umount', '-l', str(path)], capture_output=True)


def _fsize_limit():
    import resource

    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))


@pytest.mark.parametrize('kind', ['read_only', 'full'])
def test_unwritable_model_dir_reported_and_node_keeps_predicting(
    ros_executable, colcon_install, tmp_path, kind
):
    base = tmp_path / 'models'
    preexec = None
    filler = None
    if kind == 'read_only':
        base.mkdir()
        undo = _readonly(base)
    else:
        filler, undo = _full_disk(base)
        if filler is None:
            preexec = _fsize_limit  # no mount here: files larger than 4 KiB cannot be written
    model = base / 'model'
    sim = _sim(ros_executable, colcon_install, tmp_path, 'sim')
    node = _identifier(
        ros_executable,
        colcon_install,
        tmp_path,
        'ident',
        [f'model_path:={model}', 'save_period_s:=1.0'],
        preexec_fn=preexec,
    )
    try:
        rec = _observe(tmp_path, 'obs', ['published>200', 'agent_syncs>0'], timeout=90)
        assert rec['ok'], rec.get('diagnostics', [])[-1:]
        diags = rec['diagnostics']
        d = diags[-1]
        assert d['save_status'].startswith('error'), d['save_status']
        assert d['_level'] >= 1 and 'save' in d['_message'], (d['_level'], d['_message'])
        words = (
            ('read-only', 'permission', 'not permitted')
            if kind == 'read_only'
            else ('no space', 'too large', 'quota')
        )
        assert any(w in d['save_status'].lower() for w in words), d['save_status']
        # still predicting while the saves fail
        pub = [
            diag_int(x, 'published')
            for x in diags
            if 'save_status' in x and x['save_status'].startswith('error')
        ]
        assert len(pub) >= 2 and pub[-1] > pub[0], pub
        assert node.alive()
        log = node.text()
        assert 'save failed' in log
        assert log.count('save failed') <= 3, 'save errors are not throttled in the log'
        if filler is not None:  # space again: the next save succeeds
            filler.unlink()
            rec2 = _observe(tmp_path, 'obs2', ['saves>0'], timeout=30)
            assert rec2['ok'] and rec2['diagnostics'][-1]['save_status'].startswith('ok'), rec2[
                'diagnostics'
            ][-1:]
        rc = node.stop(signal.SIGINT, 40)
        assert 'Traceback' not in node.text(), node.text()[-3000:]
        assert rc == 0
    finally:
        for p in (sim, node):
            if p.alive():
                p.stop(signal.SIGINT, 10)
        undo()


# =============================================================================================
# untrusted model directories
# =============================================================================================
@pytest.fixture(scope='module')
def bad_models(tmp_path_factory):
    return badfiles.bad_model_dirs(tmp_path_factory.mktemp('bad_models'))


def test_untrusted_model_dirs_refused(ros_executable, colcon_install, bad_models, tmp_path):
    """
    Refuse untrusted model directories.

    The identifier resumes from model_path: every bad directory is one clear error line and exit
    status 2 (the pickle is never unpickled: no marker file), and the directory is left as it was.
    """
    cases, marker, _ = bad_models
    env = installed_env(colcon_install)
    exe = str(ros_executable('identifier'))

    def one(item):
        name, (path, words, extra) = item
        before = badfiles.snapshot(path)
        args = [exe, '--ros-args', '-p', f'model_path:={path}'] + [
            a for kv in extra.get('identifier', ()) for a in ('-p', kv)
        ]
        p = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=90)
        return name, p.returncode, p.stdout + p.stderr, before == badfiles.snapshot(path)

    with ThreadPoolExecutor(3) as ex:
        results = list(
            ex.map(
                one,
                [(n, c) for n, c in cases.items() if c[2].get('identifier', True) is not False],
            )
        )
    failures = []
    for name, rc, text, unchanged in results:
        try:
            assert_one_clear_error(rc, text, cases[name][1], what=name)
            assert unchanged, f'{name}: the model directory was modified'
        except AssertionError as exc:
            failures.append(str(exc)[:800])
    assert not marker.exists(), 'a pickle was unpickled: the marker file exists'
    assert not failures, '\n\n'.join(failures)


# =============================================================================================
# parameters
# =============================================================================================
@pytest.fixture(scope='module')
def ident_params(ros_executable, colcon_install, tmp_path_factory):
    tmp = tmp_path_factory.mktemp('ident_params')
    node = _identifier(ros_executable, colcon_install, tmp, 'ident')
    return probe_params(node, '/identifier', tmp, 'identifier', 'method="best"', stop_timeout=30)


def test_every_parameter_has_a_range_or_choices(ident_params):
    from faultkit import check_descriptors

    check_descriptors(ident_params)


def test_invalid_values_at_run_time_refused_never_half_applied(ident_params):
    from faultkit import check_runtime_refusals

    check_runtime_refusals(ident_params)


def test_invalid_values_at_start_up_refused(
    ros_executable, colcon_install, ident_params, tmp_path
):
    from faultkit import check_startup_refusals

    check_startup_refusals(
        ros_executable('identifier'), installed_env(colcon_install), ident_params, tmp_path
    )


# the last test of the module (see _other_domain)
def test_sigkill_at_random_moments_and_during_saves(ros_executable, colcon_install, tmp_path):
    """
    Survive SIGKILL at random moments and during saves.

    SIGKILL 4 times (twice the moment a save's temporary directory appears, twice at a random
    moment): each time both model directories load with model_io.load_model, the training worker
    does not outlive its node, and the restarted identifier resumes from the last model.
    """
    model = tmp_path / 'model'
    dom = _other_domain()
    sim = _sim(ros_executable, colcon_install, tmp_path, 'sim', domain=dom)
    rng = random.Random(6)
    params = [f'model_path:={model}', 'save_period_s:=1.0']
    try:
        node = _identifier(ros_executable, colcon_install, tmp_path, 'ident0', params, domain=dom)
        assert _wait_for(
            lambda: (model / 'metadata.json').is_file()
            and (Path(str(model) + '-rls') / 'metadata.json').is_file(),
            90,
        ), node.text()[-3000:]
        killed_in_save = 0
        orphans = []
        for cycle in range(4):
            kids = children(node.pid)
            if cycle % 2 == 0:
                # the moment a save is under way: its temporary directory exists
                in_save = _wait_for(
                    lambda: any(
                        p.name.startswith('.model') and '.tmp-' in p.name
                        for p in tmp_path.iterdir()
                    ),
                    20,
                    step=0.0005,
                )
                killed_in_save += bool(in_save)
            else:
                time.sleep(rng.uniform(0.2, 2.5))
            node.kill()
            if not wait_gone(kids, 8):
                orphans.append(
                    f'cycle {cycle}: training worker {kids} outlived the killed node by 8 s'
                )
                node.cleanup()  # (after noting it) so that the next cycles run on a clean machine
            ma, mb = _loadable(model)
            assert ma['method'] == 'per-ddpg' and mb['method'] == 'rls'
            node = _identifier(
                ros_executable, colcon_install, tmp_path, f'ident{cycle + 1}', params, domain=dom
            )
            assert _wait_for(lambda: 'resumed from' in node.text(), 60), node.text()[-3000:]
            # wait for a save of the restarted node before the next kill
            t_saved = (model / 'metadata.json').stat().st_mtime
            assert _wait_for(
                lambda: (model / 'metadata.json').is_file()
                and (model / 'metadata.json').stat().st_mtime > t_saved,
                30,
            ), node.text()[-3000:]
        assert killed_in_save >= 1, 'never caught a save in progress'
        # the last restart predicts at once: a published prediction for every state it received
        # (a fresh RLS publishes nothing before its first min_samples = 70 transitions), and well
        # (window skill over persistence; 250+ transitions). Not > 0.9: the one-step skill moves
        # with the zigzag's phase the window covers (0.88-0.92 here and in CI late in the run,
        # where persistence's error is a quarter of that at the start; 0.95 for a fresh node's
        # first 300 transitions), not with the resumption.
        rec = _observe(
            tmp_path, 'after_kills', ['published>300', 'rls.n>250'], timeout=60, domain=dom
        )
        assert rec['ok'], rec.get('diagnostics', [])[-1:]
        d = rec['diagnostics'][-1]
        assert int(d['published']) >= int(d['states']) - 1, d
        assert float(d.get('rls.skill', 'nan')) > 0.75 and d['agent_status'] in (
            'resumed',
            'training',
        ), d
        assert 'Traceback' not in node.text()
        kids = children(node.pid)
        assert node.stop(signal.SIGINT, 40) == 0, node.text()[-3000:]
        assert wait_gone(kids, 10)
        assert not orphans, '\n'.join(orphans)
    finally:
        for p in [sim] + ([node] if 'node' in locals() else []):
            if p.alive():
                p.stop(signal.SIGINT, 10)
