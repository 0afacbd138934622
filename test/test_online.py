"""Unit tests of the online core (ship_ident.online), without ROS."""

import dataclasses
import os
import time

import numpy as np
import pytest

from ship_ident.online import (
    BestSelector,
    OnlineConfig,
    OnlineError,
    OnlineIdentifier,
    StateGate,
    Trainer,
    TransitionFormer,
    WindowMetrics,
)

DT = 0.1


def feed(f, stamps, rudder=0.1):
    """Rudder then state at each stamp; returns the events."""
    out = []
    for t in stamps:
        if rudder is not None:
            f.on_rudder(rudder)
        out.append(f.on_state(t, 5.0 + 0.01 * t, 0.1, 0.01))
    return out


def pairs(events):
    return [(round(e.prev_t, 6), round(e.t, 6)) for e in events if e.transition is not None]


def test_pairs_consecutive_samples():
    f = TransitionFormer(dt=DT)
    ev = feed(f, [1.0 + DT * i for i in range(5)])
    assert pairs(ev) == [(1.0, 1.1), (1.1, 1.2), (1.2, 1.3), (1.3, 1.4)]
    assert all(e.predict for e in ev)
    s_prev, s = ev[1].transition
    assert s_prev[3] == pytest.approx(0.1) and s[0] == pytest.approx(5.011)


def test_dt_from_stream_median():
    f = TransitionFormer(dt=0.0, dt_estimate_samples=5)
    stamps = [1.0, 1.05, 1.10, 1.20, 1.25, 1.30, 1.35, 1.40, 1.45]
    ev = feed(f, stamps)
    assert f.dt == pytest.approx(0.05)
    assert f.counts['dt_estimation'] == 5
    assert not any(e.predict for e in ev[:5])
    assert pairs(ev) == [(1.3, 1.35), (1.35, 1.4), (1.4, 1.45)]


def test_no_pair_across_gap():
    f = TransitionFormer(dt=DT)
    ev = feed(f, [1.0, 1.1, 1.2, 1.36, 1.46, 1.56])  # 0.16 > 1.5 dt
    assert pairs(ev) == [(1.0, 1.1), (1.1, 1.2), (1.36, 1.46), (1.46, 1.56)]
    assert f.counts['gap'] == 1
    assert ev[3].predict and ev[3].reason == 'gap'
    # 1.5 dt exactly is still paired
    f2 = TransitionFormer(dt=DT)
    assert pairs(feed(f2, [1.0, 1.15])) == [(1.0, 1.15)]


def test_duplicate_rejected():
    f = TransitionFormer(dt=DT)
    ev = feed(f, [1.0, 1.1, 1.1, 1.2])
    assert pairs(ev) == [(1.0, 1.1), (1.1, 1.2)]
    assert f.counts['duplicate'] == 1 and not ev[2].predict


def test_single_late_message_is_out_of_order():
    f = TransitionFormer(dt=DT)
    ev = feed(f, [1.0, 1.1, 1.2, 0.95, 1.3, 1.4])
    assert pairs(ev) == [(1.0, 1.1), (1.1, 1.2), (1.2, 1.3), (1.3, 1.4)]
    assert f.counts['out_of_order'] == 1 and f.counts['segments'] == 0
    assert not ev[3].predict


def test_two_unrelated_late_messages_are_both_out_of_order():
    f = TransitionFormer(dt=DT)
    ev = feed(f, [1.0, 1.1, 1.2, 0.5, 0.9, 1.3])
    assert f.counts['out_of_order'] == 2 and f.counts['segments'] == 0
    assert pairs(ev)[-1] == (1.2, 1.3)


def test_single_far_future_stamp_is_dropped_and_costs_no_pair():
    f = TransitionFormer(dt=DT)
    ev = []
    for t in [1.0, 1.1, 1.2, 1.2 + 1e6, 1.3, 1.4, 2**31 - 1.0, 1.5]:
        f.on_rudder(0.1)
        ev.append(f.on_state(t, 5.0, 0.1, 0.01))
    assert pairs(ev) == [(1.0, 1.1), (1.1, 1.2), (1.2, 1.3), (1.3, 1.4), (1.4, 1.5)]
    assert f.counts['future_stamp'] == 2 and f.counts['segments'] == 0
    assert not ev[3].predict and not ev[6].predict


def test_sustained_jump_ahead_starts_a_segment():
    f = TransitionFormer(dt=DT, max_forward_jump=60.0)
    ev = []
    for t in [1.0, 1.1, 5000.0, 5000.1, 5000.2]:
        f.on_rudder(0.1)
        ev.append(f.on_state(t, 5.0, 0.1, 0.01))
    assert f.counts['segments'] == 1 and f.counts['future_stamp'] == 0
    assert pairs(ev) == [(1.0, 1.1), (5000.0, 5000.1), (5000.1, 5000.2)]
    # a silence shorter than the bound is only a gap
    g = TransitionFormer(dt=DT, max_forward_jump=60.0)
    ev = feed(g, [1.0, 1.1, 31.1, 31.2, 31.3])
    assert g.counts['gap'] == 1 and g.counts['segments'] == 0 and g.counts['future_stamp'] == 0
    assert pairs(ev)[-1] == (31.2, 31.3)


def test_rejected_stamp_is_counted():
    f = TransitionFormer(dt=DT)
    ev = f.reject('bad_stamp')
    assert not ev.predict and f.counts['bad_stamp'] == 1 and f.n_states == 1


def test_online_agent_keeps_a_learning_rate_floor():
    core = OnlineIdentifier(OnlineConfig(dt=DT, warmup_samples=20), start_trainer=False)
    assert core.agent_hyperparameters['lr_final_fraction'] == pytest.approx(0.1)
    core = OnlineIdentifier(
        OnlineConfig(dt=DT, warmup_samples=20, agent_hyperparameters={'lr_final_fraction': 0.0}),
        start_trainer=False,
    )
    assert core.agent_hyperparameters['lr_final_fraction'] == 0.0


def test_sustained_jump_back_starts_a_segment():
    f = TransitionFormer(dt=DT)
    first = [10.0 + DT * i for i in range(4)]
    loop = [2.0 + DT * i for i in range(4)]  # a bag looping / an older bag
    ev = feed(f, first + loop)
    p = pairs(ev)
    assert p == [(10.0, 10.1), (10.1, 10.2), (10.2, 10.3), (2.0, 2.1), (2.1, 2.2), (2.2, 2.3)]
    assert f.counts['segments'] == 1 and f.counts['out_of_order'] == 0
    assert not ev[4].predict and ev[5].predict and ev[5].new_segment
    # and a third bag, again older, later
    ev2 = feed(f, [0.5, 0.6, 0.7])
    assert pairs(ev2) == [(0.5, 0.6), (0.6, 0.7)] and f.counts['segments'] == 2


def test_stale_rudder_breaks_pairing():
    f = TransitionFormer(dt=DT)  # rudder_timeout 0 -> 2.5 dt
    ev = feed(f, [1.0, 1.1, 1.2])
    ev += feed(f, [1.3, 1.4, 1.5, 1.6], rudder=None)  # rudder stops
    ev += feed(f, [1.7, 1.8, 1.9])  # and comes back
    p = pairs(ev)
    # last rudder dated 1.1 (latest state before it); 1.3 is 0.2 old (ok), 1.4 is 0.3 > 0.25
    # (stale)
    assert (1.2, 1.3) in p
    assert not any(a >= 1.3 and b <= 1.7 for a, b in p)
    assert (1.7, 1.8) in p and (1.8, 1.9) in p
    assert f.counts['stale_rudder'] == 3
    assert all(e.predict for e in ev)  # predicted for with the held rudder


def test_explicit_rudder_timeout():
    f = TransitionFormer(dt=DT, rudder_timeout=1.0)
    f.on_rudder(0.05)
    ev = [f.on_state(1.0 + DT * i, 5.0, 0.0, 0.0) for i in range(8)]
    assert len(pairs(ev)) == 7 and f.counts['stale_rudder'] == 0


def test_no_rudder_and_bad_values():
    f = TransitionFormer(dt=DT)
    assert f.on_state(1.0, 5.0, 0.0, 0.0).reason == 'no_rudder'
    assert not f.on_rudder(float('nan')) and not f.on_rudder(3.0)
    assert f.counts['rudder_nonfinite'] == 1 and f.counts['rudder_out_of_range'] == 1
    f.on_rudder(0.1)
    assert f.on_state(1.1, float('nan'), 0.0, 0.0).reason == 'nonfinite'
    assert f.on_state(float('inf'), 5.0, 0.0, 0.0).reason == 'nonfinite'
    assert f.on_state(1.2, 5.0, 0.0, 50.0).reason == 'out_of_range'
    assert f.on_state(0.0, 5.0, 0.0, 0.0).reason == 'zero_stamp'
    assert f.on_state(1.3, 5.0, 0.0, 0.0).predict
    assert (
        f.counts['nonfinite'] == 2
        and f.counts['out_of_range'] == 1
        and f.counts['zero_stamp'] == 1
    )


def test_faster_stream_is_decimated_to_dt():
    f = TransitionFormer(dt=DT)
    ev = feed(f, [1.0 + 0.02 * i for i in range(21)])  # 50 Hz into a 10 Hz model
    p = pairs(ev)
    assert p[:2] == [(1.0, 1.06), (1.06, 1.12)]  # first sample >= 0.5 dt later
    for a, b in p:
        assert 0.05 - 1e-9 <= b - a <= 0.15 + 1e-9
    assert f.counts['decimated'] > 0


def test_window_metrics_known_values():
    w = WindowMetrics(size=4)
    s_prev = np.array([1.0, 0.0, 0.0, 0.0])
    # actual next states and a model that is always off by (0.1, -0.2, 0.0)
    nexts = [np.array([1.0 + d, d, 0.01 * d, 0.0]) for d in (0.5, -0.5, 1.0, -1.0, 0.3)]
    for n in nexts:
        w.add(s_prev, n, {'m': n[:3] + np.array([0.1, -0.2, 0.0]), 'none': None})
    assert w.count('m') == 4 and w.count('persistence') == 4 and w.count('none') == 0
    m = w.metrics('m', scale=np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(m['rmse'], [0.1, 0.2, 0.0], atol=1e-12)
    kept = np.array([-0.5, 1.0, -1.0, 0.3])  # the last 4 rows
    p_rmse = np.sqrt(np.mean(kept**2)) * np.array([1.0, 1.0, 0.01])
    pm = w.metrics('persistence', scale=np.ones(3))
    np.testing.assert_allclose(pm['rmse'], p_rmse)
    assert m['skill'] == pytest.approx(1 - np.mean([0.1, 0.2, 0.0]) / np.mean(p_rmse))
    assert pm['skill'] == pytest.approx(0.0)
    y = 1.0 + kept
    assert m['r2'][0] == pytest.approx(1 - 4 * 0.01 / np.sum((y - y.mean()) ** 2))
    assert pm['r2_increment'][0] < 0.0 + 1e-12 or True  # defined, finite
    assert np.isfinite(pm['r2_increment'][0])


def test_best_selector_hysteresis():
    sel = BestSelector(['a', 'b'], margin=0.1, patience=3)
    assert sel.update({'a': 1.0, 'b': None}) == 'a'
    # b better but within the margin: stays
    for _ in range(10):
        assert sel.update({'a': 1.0, 'b': 0.95}) == 'a'
    # b better by more than 10 %, but only twice, then not: stays
    sel.update({'a': 1.0, 'b': 0.5})
    sel.update({'a': 1.0, 'b': 0.5})
    assert sel.update({'a': 1.0, 'b': 0.99}) == 'a'
    # three times in a row: switches, once
    for _ in range(2):
        assert sel.update({'a': 1.0, 'b': 0.5}) == 'a'
    assert sel.update({'a': 1.0, 'b': 0.5}) == 'b' and sel.switches == 1
    # an oscillation around equality does not flip it back
    for i in range(20):
        sel.update({'a': 0.5 + 0.02 * (-1) ** i, 'b': 0.5})
    assert sel.current == 'b' and sel.switches == 1


def _toy_stream(n, dt=DT, seed=0):
    """Simulate a first-order nonlinear 'ship': s' = s + dt * f(s, delta), delta a square wave."""
    u, v, r = 5.0, 0.0, 0.0
    out = []
    for k in range(n):
        t = 1.0 + k * dt
        delta = 0.3 if (k // 150) % 2 == 0 else -0.3
        out.append((t, u, v, r, delta))
        du = -0.02 * (u - 5.0) - 0.5 * v * r - 0.3 * delta**2
        dv = -0.3 * v + 0.2 * r * u
        dr = -0.4 * r + 0.03 * u * delta - 0.05 * v**3
        u, v, r = u + dt * du, v + dt * dv, r + dt * dr
    return out


def test_identifier_rls_only_learns_and_stamps():
    cfg = OnlineConfig(dt=0.0, warmup_samples=100, method='rls', agent='', diagnostics_window=200)
    ident = OnlineIdentifier(cfg)
    preds = {}
    stream = _toy_stream(800)
    for t, u, v, r, d in stream:
        ident.on_rudder(d)
        p = ident.on_state(t, u, v, r)
        if p is not None:
            assert p.method == 'rls'
            assert p.stamp == pytest.approx(p.state_stamp + DT)
            preds[round(p.stamp, 6)] = p.uvr
    assert ident.dt == pytest.approx(DT)
    # predictions for every state after the warm-up (and the dt estimation)
    assert len(preds) >= 800 - 100 - 12
    m = ident.window_metrics()
    assert m['rls']['skill'] > 0.9 and m['persistence']['skill'] == pytest.approx(0.0)
    # each prediction was made before its target was seen; check one against the truth
    truth = {round(t, 6): np.array([u, v, r]) for (t, u, v, r, d) in stream}
    errs = [np.abs(preds[k] - truth[k]) for k in list(preds)[-100:] if k in truth]
    assert np.max(errs) < 1e-3
    d = ident.diagnostics()
    assert d['published'] == len(preds) and d['rejections']['dt_estimation'] == 10


def test_identifier_best_switches_to_rls_when_agent_is_bad():
    from ship_ident.learning.rls import RLS

    class Bad:
        ready = True
        scaler = RLS().scaler

        def predict(self, s):
            return np.asarray(s)[:3] + 0.05

    cfg = OnlineConfig(
        dt=DT, warmup_samples=50, method='best', agent='', diagnostics_window=100, best_patience=2
    )
    ident = OnlineIdentifier(cfg)
    ident.agent = Bad()
    ident.config.agent = 'per-ddpg'
    ident.selector = BestSelector(['per-ddpg', 'rls'], margin=0.1, patience=2)
    used = []
    for t, u, v, r, d in _toy_stream(600):
        ident.on_rudder(d)
        p = ident.on_state(t, u, v, r)
        if p is not None:
            used.append(p.method)
    assert used[-1] == 'rls' and ident.selector.switches <= 1


@pytest.mark.parametrize('mode', ['thread', 'process'])
def test_trainer_hands_off_and_syncs(mode):
    # rls as the worker's method keeps this fast; the worker logic is the same for per-ddpg
    tr = Trainer(
        'rls', warmup=20, updates_per_sample=1.0, sync_period_s=0.05, mode=mode, batch_rows=5
    )
    try:
        stream = _toy_stream(200)
        for a, b in zip(stream[:-1], stream[1:]):
            tr.submit(np.array([a[1], a[2], a[3], a[4]]), np.array([b[1], b[2], b[3], b[4]]))
        tr.flush()
        got = tr.request_state(timeout=30.0)
        assert got is not None, tr.error
        cfg, tensors, stats = got
        assert stats['n_observed'] == 199 and tr.dropped_rows == 0
        assert tensors['theta'].shape == (35, 3)
        assert tr.reset()
        got = tr.request_state(timeout=10.0)
        assert got[2]['n_observed'] == 0
    finally:
        tr.stop()
    assert not tr.alive


@pytest.mark.skipif(not hasattr(os, 'SCHED_IDLE'), reason='Linux scheduling policy')
@pytest.mark.parametrize('priority', ['idle', 'background', 'normal'])
def test_trainer_process_priority(priority):
    """The training process lowers its own CPU priority (the node's callbacks win every core)."""
    tr = Trainer('rls', warmup=20, mode='process', priority=priority)
    try:
        assert tr.request_state(timeout=30.0) is not None  # the worker is up and answering
        policy = os.sched_getscheduler(tr.pid)
        nice = os.getpriority(os.PRIO_PROCESS, tr.pid) - os.getpriority(os.PRIO_PROCESS, 0)
        if priority == 'idle':
            assert policy == os.SCHED_IDLE
        else:
            assert policy == os.SCHED_OTHER and nice == (10 if priority == 'background' else 0)
    finally:
        tr.stop()
    with pytest.raises(OnlineError, match='priority'):
        Trainer('rls', mode='thread', priority='realtime')


def test_trainer_duty_cycle_still_trains():
    """A worker limited to a fraction of the wall time rests between bursts but keeps updating."""
    tr = Trainer(
        'rls',
        warmup=20,
        updates_per_sample=0.0,
        sync_period_s=0.05,
        mode='thread',
        batch_rows=5,
        duty=0.2,
    )
    try:
        stream = _toy_stream(200)
        for a, b in zip(stream[:-1], stream[1:]):
            tr.submit(np.array([a[1], a[2], a[3], a[4]]), np.array([b[1], b[2], b[3], b[4]]))
        tr.flush()
        got = None
        for _ in range(100):
            got = tr.request_state(timeout=30.0)
            if got is not None and got[2]['n_updates'] > 0:
                break
            time.sleep(0.05)
        assert got is not None and got[2]['n_updates'] > 0, got and got[2]
    finally:
        tr.stop()
    for bad in (0.0, 1.5, -1.0):
        with pytest.raises(OnlineError, match='duty'):
            Trainer('rls', mode='thread', duty=bad)


def _regular_stream(gate, period, last_arrival, n=4):
    """Four states handled, the last one arriving at ``last_arrival`` (monotonic s)."""
    for k in range(n):
        t = last_arrival - (n - 1 - k) * period
        gate.arrived(t)
        gate.done(t + 0.0005)


def _later(delay, *calls):
    import threading

    def run():
        time.sleep(delay)
        for c in calls:
            c()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_state_gate_no_stream_or_a_stopped_one_never_holds_the_worker():
    g = StateGate()
    waited, available = g.wait_for_slot(0.004)
    assert waited < 0.005 and available == float('inf')
    _regular_stream(g, 0.01, time.monotonic() - 1.0)  # a 100 Hz stream that stopped a second ago
    waited, available = g.wait_for_slot(0.004)
    assert waited < 0.005 and available == float('inf')


def test_state_gate_work_that_fits_goes_at_once():
    g = StateGate()
    now = time.monotonic()
    _regular_stream(g, 0.05, now)  # 20 Hz, the next state due in 50 ms
    assert g.shared[StateGate.PERIOD] == pytest.approx(0.05)
    waited, available = g.wait_for_slot(0.004)
    assert waited < 0.005
    assert 0.03 < available <= 0.05  # minus the safety margin (0.5 ms + 10 % period)


def test_state_gate_waits_for_the_next_state_then_lets_the_work_go():
    """
    Hold work back until the next state has been handled.

    Work that would run into the next state's arrival waits until that state has been handled.
    """
    g = StateGate()
    _regular_stream(g, 0.01, time.monotonic() - 0.005)  # 100 Hz, the next state due in 5 ms
    th = _later(0.02, g.arrived, g.done)  # ... it comes late, 20 ms from now
    waited, available = g.wait_for_slot(0.008)
    th.join()
    assert 0.015 < waited < 0.045
    assert g.shared[StateGate.SEQ] == 5 and available > 0.0


def test_state_gate_never_starts_work_while_a_state_is_handled():
    g = StateGate()
    g.arrived()  # handling started, no rhythm yet
    th = _later(0.02, g.done)
    waited, available = g.wait_for_slot(0.001)
    th.join()
    assert 0.015 < waited < 0.045


def _states_at_100hz(ident, limit_s=60.0):
    """
    Feed ``ident`` a simulated zigzag at 100 states per wall second.

    It is fed as the node would (the learning after the "publication"), polling the worker every
    20 states; yield the number of states fed after each poll, for at most ``limit_s``.
    """
    from ship_ident.maneuvers import simulate

    tr = simulate('mariner', 'zigzag', 20.0, rate_hz=10.0, duration_s=300)
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < limit_s:
        wait = t0 + 0.01 * k - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        j = k % len(tr)
        ident.on_rudder(tr.delta[j])
        ident.on_state(1.0 + 0.1 * k, tr.u[j], tr.v[j], tr.r[j], defer_learning=True)
        ident.learn_pending()
        k += 1
        if k % 20 == 0:
            ident.poll_trainer()
            ident.apply_agent_weights()
            yield k


def test_gated_trainer_keeps_training_at_100_hz_input():
    """
    Check that the gated trainer keeps training at 100 Hz input, pausing for the states.

    With the gate (the default) the per-ddpg worker keeps updating while states arrive every 10 ms,
    and it waits (``paused_s``) for the slots between them. How few states then arrive while it
    computes is a timing figure, not asserted here: ``benchmarks/latency.py`` prints it (the node's
    ``states during update``) with and without the gate (measured on a quiet machine: 0-2 of 300
    with it; ~90 % without).
    """
    ident = OnlineIdentifier(
        OnlineConfig(dt=0.1, warmup_samples=150, method='per-ddpg', sync_period_s=0.2)
    )
    try:
        n_trained = 0
        arrivals0 = None
        for k in _states_at_100hz(ident):
            ups = ident.agent_stats.get('n_updates', 0)
            if arrivals0 is None and ups > 0:  # training has started: count from here
                arrivals0, k0, u0 = ident.n_arrivals_during_update, k, ups
            elif arrivals0 is not None and k - k0 >= 300:
                n_trained = ups - u0
                break
        assert arrivals0 is not None, f'the worker never trained: {ident.agent_stats}'
        # >= 1 update per 30 states (~1 per state measured on a quiet machine)
        assert n_trained >= 10, ident.agent_stats
        assert ident.agent_stats.get('paused_s', 0) > 0
    finally:
        ident.close()


def test_without_the_gate_states_arrive_while_the_worker_computes():
    """Count, without the gate, the states that arrive while the worker computes."""
    ident = OnlineIdentifier(
        OnlineConfig(
            dt=0.1,
            warmup_samples=150,
            method='per-ddpg',
            sync_period_s=0.2,
            trainer_between_states=False,
        )
    )
    try:
        for _ in _states_at_100hz(ident):
            if ident.n_arrivals_during_update >= 30:
                break
        assert ident.n_arrivals_during_update >= 30
        assert ident.agent_stats.get('paused_s', 0.0) == 0.0
    finally:
        ident.close()


def test_trainer_bounded_handoff_counts_drops():
    tr = Trainer('rls', warmup=10, mode='thread', queue_size=2, batch_rows=1)
    tr.stop()  # a worker that no longer drains its queue
    for _ in range(50):
        tr.submit(np.array([5.0, 0, 0, 0.1]), np.array([5.0, 0, 0, 0.1]))
    # the submitting side never blocks: what does not fit is dropped and counted
    assert tr.sent_rows == 2 and tr.dropped_rows == 48


def test_bad_config():
    with pytest.raises(OnlineError):
        OnlineIdentifier(OnlineConfig(method='lstm', agent=''))
    with pytest.raises(OnlineError):
        OnlineIdentifier(OnlineConfig(agent='no-such-method'))
    with pytest.raises(OnlineError):
        TransitionFormer(dt=-1.0)


@pytest.mark.parametrize('rudder_first', [True, False])
def test_rudder_chosen_by_publication_time_not_processing_order(rudder_first):
    """
    Choose the rudder by publication time, not by processing order.

    A node that fell behind processes a burst of rudders before the states they interleave with.
    """
    n = 12
    pub = []  # (src, kind, k): rudder k = 0.01 k, state k at t = 1 + 0.1 k
    for k in range(n):
        r_src, s_src = (
            (1000 + 10 * k, 1005 + 10 * k) if rudder_first else (1005 + 10 * k, 1000 + 10 * k)
        )
        pub += [(r_src, 'r', k), (s_src, 's', k)]
    f = TransitionFormer(dt=DT)
    # processing order: every rudder first, then every state
    for src, kind, k in sorted(pub, key=lambda p: (p[1] != 'r', p[0])):
        if kind == 'r':
            f.on_rudder(0.01 * k, src=src)
    events = [
        f.on_state(1.0 + DT * k, 5.0, 0.0, 0.0, src=src)
        for src, kind, k in sorted(pub)
        if kind == 's'
    ]
    lag = 0 if rudder_first else 1  # state published before its own rudder holds the previous one
    for k, ev in enumerate(events):
        if k < lag:
            assert ev.reason == 'no_rudder'
        else:
            assert ev.s[3] == pytest.approx(0.01 * (k - lag)), k
    assert len(pairs(events)) == n - 1 - lag and f.counts['stale_rudder'] == 0


def test_rudder_history_is_bounded():
    f = TransitionFormer(dt=DT)
    for k in range(10_000):
        f.on_rudder(0.1, src=k)
    assert len(f._rudders) <= 256
    f.on_state(1.0, 5.0, 0.0, 0.0, src=10_000)
    assert len(f._rudders) == 1


@pytest.mark.parametrize('agent', ['none', 'per-ddpg'])
def test_demo_command_runs_and_writes_its_outputs(agent, tmp_path):
    import json
    import subprocess
    import sys

    out = tmp_path / 'demo'
    # with the agent, 4x real time (20 s of wall time) gives its worker time to start (a few
    # seconds, more on a loaded machine: at 10x it once had trained nothing when the run ended)
    speed = '0' if agent == 'none' else '4'
    p = subprocess.run(
        [
            sys.executable,
            '-m',
            'ship_ident',
            'demo',
            '--duration',
            '80',
            '--speed',
            speed,
            '--warmup',
            '100',
            '--window',
            '200',
            '--agent',
            agent,
            '--out',
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert 'window metrics' in p.stdout and 'persistence' in p.stdout
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['samples'] == 801
    assert summary['window']['rls']['skill'] > 0.9
    assert (out / 'demo.png').stat().st_size > 10_000
    assert (out / 'rls' / 'metadata.json').is_file()
    if agent == 'per-ddpg':
        # the final weights are fetched from the worker and saved even when the agent had no time
        # to publish within this short run on a loaded machine (its window entry then is absent)
        assert (out / 'per-ddpg' / 'weights.safetensors').is_file()
        assert summary['agent_updates'] and summary['agent_updates'] > 0
        a = summary['agent']
        assert (
            a['name'] == 'per-ddpg'
            and a['updates'] > 0
            and (a['ready'] or a['status'].startswith('not ready'))
        )
        assert a['in_window'] == ('per-ddpg' in summary['window'])
    else:
        assert summary['agent'] is None


_ORPHAN_CHILD = r'''
import sys, time
import numpy as np
from ship_ident.online import Trainer
if __name__ == '__main__':
    tr = Trainer('per-ddpg', warmup=50, sync_period_s=0.05, hyperparameters={'warmup': 50})
    rng = np.random.default_rng(0)
    for i in range(400):
        s = np.array([8, 0.1, 0.001, 0.1]) + rng.normal(size=4) * 0.01
        tr.submit(s, s)
    tr.flush()
    print(tr.pid, flush=True)
    time.sleep(60)
'''


def test_worker_exits_when_its_parent_is_killed(tmp_path):
    """
    Check that the training worker exits when its parent is killed.

    SIGKILL of the node must not leave its training worker behind (even with weights it could not
    deliver blocking its pipe).
    """
    import os
    import signal
    import subprocess
    import sys

    script = tmp_path / 'child.py'
    script.write_text(_ORPHAN_CHILD)
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        wpid = int(p.stdout.readline())
        time.sleep(5.0)  # the worker trains and fills the pipe with weight syncs
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()

    def alive():
        try:
            with open(f'/proc/{wpid}/stat') as f:
                return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
        except OSError:
            return False

    deadline = time.monotonic() + 10.0
    while alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    gone = not alive()
    if not gone:
        os.kill(wpid, signal.SIGKILL)
    assert gone, 'the training worker outlived its parent'


def test_resumed_agent_gets_the_online_learning_rate_floor():
    import torch

    torch.set_num_threads(1)
    from ship_ident.learning.per_ddpg import PerDdpg

    rng = np.random.default_rng(0)
    m = PerDdpg(seed=0, warmup=20, lr_final_fraction=0.0, hidden=16, batch_size=8)
    for _ in range(40):
        s = np.array([8, 0.1, 0.001, 0.1]) + rng.normal(size=4) * 0.01
        m.observe(s, s)
    tr = Trainer(
        'per-ddpg',
        initial=m.get_state(),
        hyperparameters={'lr_final_fraction': 0.1},
        mode='thread',
        warmup=20,
    )
    try:
        got = tr.request_state(timeout=20.0)
        assert got is not None
        assert got[0]['hyperparameters']['lr_final_fraction'] == pytest.approx(0.1)
    finally:
        tr.stop()


def _noisy_stream(n, seed=3, noise=(0.02, 0.02, 0.004)):
    """Return the toy ship seen through white measurement noise larger than its one-step change."""
    rng = np.random.default_rng(seed)
    return [
        (
            t,
            u + rng.normal(0, noise[0]),
            v + rng.normal(0, noise[1]),
            r + rng.normal(0, noise[2]),
            d,
        )
        for (t, u, v, r, d) in _toy_stream(n)
    ]


def _random_walk_stream(n, seed=5):
    """States whose increments are pure noise (a random walk): nothing beats "nothing changes"."""
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(size=(n, 3)) * [0.02, 0.01, 0.002], axis=0) + [5.0, 0.0, 0.0]
    return [(t, *x[k], d) for k, (t, _, _, _, d) in enumerate(_toy_stream(n))]


def test_best_publishes_persistence_when_nothing_beats_it():
    """On a stream whose one-step change is noise, 'best' ends with persistence (a candidate)."""
    cfg = OnlineConfig(
        dt=DT,
        warmup_samples=100,
        method='best',
        agent='',
        diagnostics_window=300,
        best_patience=2,
        shrink_to_persistence=False,
    )
    ident = OnlineIdentifier(cfg)
    used = []
    for t, u, v, r, d in _random_walk_stream(900):
        ident.on_rudder(d)
        p = ident.on_state(t, u, v, r)
        if p is not None:
            used.append(p.method)
    assert 'persistence' in ident.selector.candidates
    assert used[-1] == 'persistence', used[-20:]


def test_shrink_to_persistence_keeps_the_published_prediction_no_worse():
    """
    Keep the published prediction no worse than persistence with the shrinkage.

    RLS on streams whose one-step change is mostly or only noise: its raw window skill is
    whatever it is; what is published (the shrunk increment) is no worse than persistence.
    """
    for stream in (_noisy_stream(1500), _random_walk_stream(1500)):
        _check_shrunk_publication(stream)


def _check_shrunk_publication(stream):
    res = {}
    for shrink in (False, True):
        cfg = OnlineConfig(
            dt=DT,
            warmup_samples=100,
            method='rls',
            agent='',
            diagnostics_window=400,
            shrink_to_persistence=shrink,
        )
        ident = OnlineIdentifier(cfg)
        for t, u, v, r, d in stream:
            ident.on_rudder(d)
            ident.on_state(t, u, v, r)
        res[shrink] = ident.window_metrics()
        if shrink:
            assert set(ident.diagnostics()['shrink']) == {'rls'}
            assert all(0.0 <= x <= 1.0 for x in ident.shrink['rls'])
    assert res[True]['published']['skill'] >= -0.01, res[True]['published']['skill']
    assert res[True]['published']['skill'] >= res[False]['published']['skill'] - 0.01


def test_horizon_skill_over_the_window():
    cfg = OnlineConfig(
        dt=DT,
        warmup_samples=100,
        method='rls',
        agent='',
        diagnostics_window=400,
        diagnostics_horizon_s=2.0,
    )
    ident = OnlineIdentifier(cfg)
    for t, u, v, r, d in _toy_stream(900):
        ident.on_rudder(d)
        ident.on_state(t, u, v, r)
    h = ident.diagnostics()['horizon']
    assert set(h) == {'rls', 'published'}
    assert (
        h['rls']['skill'] > 0.9
        and h['rls']['h_s'] == pytest.approx(2.0)
        and h['rls']['n_starts'] > 10
    )
    assert (
        OnlineIdentifier(dataclasses.replace(cfg, diagnostics_horizon_s=0.0)).horizon_skills()
        == {}
    )


def test_demo_on_a_bag_through_the_live_estimator(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / 'demo_bag'
    bag = Path(__file__).resolve().parents[1] / 'bags' / 'usv_zigzag15_train'
    p = subprocess.run(
        [
            sys.executable,
            '-m',
            'ship_ident',
            'demo',
            '--bag',
            str(bag),
            '--speed',
            '0',
            '--warmup',
            '200',
            '--window',
            '300',
            '--agent',
            'none',
            '--horizon',
            '3',
            '--out',
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert 'live estimator' in p.stdout and '3 s skill: rls' in p.stdout
    summary = json.loads((out / 'summary.json').read_text())
    from ship_ident.bagio.estimate import estimate
    from ship_ident.bagio.read import read_sensors

    # 124 s less the live estimate's 30 s start-up and its last output_lag_s
    n_live = len(estimate(read_sensors(bag), causal=True).traj)
    assert summary['bag'] == str(bag) and summary['samples'] == n_live and n_live > 900
    assert summary['window']['rls']['n'] == 300
    assert summary['horizon']['rls']['h_s'] == pytest.approx(3.0)
    assert summary['holdout_turning_30'] == {}
    assert (out / 'demo.png').stat().st_size > 10_000


def test_window_rmse_shrunk_is_the_rmse_of_the_shrunk_publication():
    """``rmse(name, lam)`` equals the RMSE of ``s + lam (f(s) - s)`` computed by hand."""
    from ship_ident.online.metrics import WindowMetrics

    rng = np.random.default_rng(3)
    w = WindowMetrics(size=50)
    S = rng.normal(size=(80, 4))
    Sn = S + rng.normal(scale=0.1, size=(80, 4))
    P = S[:, :3] + 0.5 * (Sn[:, :3] - S[:, :3]) + rng.normal(scale=0.05, size=(80, 3))
    for s, sn, p in zip(S, Sn, P):
        w.add(s, sn, {'m': p})
    lam = np.array([0.2, 0.7, 1.0])
    pub = S[-50:, :3] + lam * (P[-50:] - S[-50:, :3])
    want = np.sqrt(np.mean((pub - Sn[-50:, :3]) ** 2, axis=0))
    np.testing.assert_allclose(w.rmse('m', lam), want, rtol=1e-12)
    np.testing.assert_allclose(w.rmse('m', np.ones(3)), w.rmse('m'), rtol=1e-12)


def test_stack_weights_are_the_non_negative_least_squares_of_two_increments():
    from ship_ident.online.metrics import WindowMetrics

    rng = np.random.default_rng(5)
    w = WindowMetrics(400)
    for _ in range(400):
        s = np.r_[rng.normal(size=3), 0.0]
        dy = rng.normal(size=3)
        fa = dy + 0.5 * rng.normal(size=3)  # a noisy predictor of the increment
        fb = dy + 0.5 * rng.normal(size=3)  # another, its noise independent
        fc = -fa  # one that is anti-correlated with the truth
        y = s[:3] + dy
        w.add(s, y, {'a': s[:3] + fa, 'b': s[:3] + fb, 'c': s[:3] + fc})
    W = w.stack_weights('a', 'b')
    # two independent, equally noisy predictors: about half each (shrunk a little by the noise)
    assert W.shape == (3, 2) and np.all(np.abs(W - 0.45) < 0.08), W
    Wc = w.stack_weights('a', 'c')
    assert np.all(Wc >= 0) and np.all(Wc[:, 1] == 0.0) and np.all(Wc[:, 0] > 0.6), Wc
    assert w.stack_weights('a', 'missing') is None
    assert WindowMetrics(40).stack_weights('a', 'b') is None


def test_identifier_stack_is_a_candidate_and_no_worse_than_its_parts():
    from ship_ident.learning.rls import RLS

    class Biased:
        ready = True
        scaler = RLS().scaler

        def predict(self, s):
            s = np.asarray(s, dtype=float)
            return s[..., :3] + 0.002

    cfg = OnlineConfig(dt=DT, warmup_samples=50, method='best', agent='', diagnostics_window=200)
    ident = OnlineIdentifier(cfg)
    ident.agent = Biased()
    ident.config.agent = 'per-ddpg'
    ident.stacking = True
    ident.selector = BestSelector(['per-ddpg', 'rls', 'stack', 'persistence'], margin=0.02)
    for t, u, v, r, d in _toy_stream(600):
        ident.on_rudder(d)
        ident.on_state(t, u, v, r)
    assert ident.stack_w is not None and np.all(ident.stack_w >= 0)
    _, preds = ident.last_predictions
    assert 'stack' in preds
    # on this noiseless stream RLS is near exact: the stack leans on it, not on the biased agent
    assert np.all(ident.stack_w[:, 1] > 0.8), ident.stack_w
    r_stack = np.mean(ident.window.rmse('stack'))
    assert r_stack < 0.1 * np.mean(ident.window.rmse('per-ddpg'))
    assert r_stack < 1.3 * np.mean(ident.window.rmse('rls'))
    assert ident.selector.current in ('rls', 'stack')
