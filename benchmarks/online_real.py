"""
Online on a real stream: the published prediction on test bags after the training bags.

    .venv/bin/python benchmarks/online_real.py [--sets bags usv-causal] [--seeds 3]
        [--speed 2] [--agent per-ddpg] [--param KEY=VALUE ...]

The identifier's core (``OnlineIdentifier``, the agent training in its worker process, as in the
node) is fed the live (causal) estimate of the training bags, then of the test bags, at ``--speed``
times real time (the stream as ``player rate:=2`` replays it; the worker trains meanwhile). A gap
of 10 s of stream time separates the bags (a new segment: nothing is paired across). Data sets as
in ``benchmarks/real_data.py``: ``bags`` (the sample bags, usv_zigzag15_train then
usv_zigzag10_test) and ``usv-causal`` (five +-20 deg zigzags, then four +-10 deg zigzags, written
by ``make-bag`` with a low-cost GPS/IMU's noise).

Each prediction is the one made at a state before its next state arrived. Printed per data set and
seed, over every transition of the test bags (none of which the models had seen when they
predicted it): the one-step RMSE (mean of u, v, r over the warm-up's MaxAbs, as /diagnostics) and
the skill against persistence of each raw model (``per-ddpg``, ``rls``, their window-fitted
``stack``, a candidate of ``best``), of what ``method:=best``
published, and of what ``method:=per-ddpg`` and ``method:=rls`` would have published (the same
models shrunk toward persistence by the window factor of ``shrink_to_persistence``); then the
identifier's own rolling 5 s horizon skill at the end of the stream. Printed, never asserted.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from real_data import _extract, load_set  # noqa: E402
from ship_ident.online import OnlineConfig, OnlineIdentifier  # noqa: E402

GAP_S = 10.0
COLS = ('per-ddpg', 'rls', 'stack', 'published best', 'published per-ddpg', 'published rls')


def load(name, work):
    """Return the causal estimates (train, test) of data set ``name``."""
    if name == 'bags':
        bags = REPO / 'bags'
        return (
            [_extract(bags / 'usv_zigzag15_train', work / 'b_train_c.csv', causal=True)],
            [_extract(bags / 'usv_zigzag10_test', work / 'b_test_c.csv', causal=True)],
        )
    if name == 'usv-causal':
        return load_set(name, work)
    raise SystemExit(f'unknown data set {name!r}')


def stream(train, test):
    """Yield (t, u, v, r, delta, is_test) over the bags one after the other, gaps between."""
    t_next = 1.0
    for trajs, is_test in ((train, False), (test, True)):
        for tr in trajs:
            a = tr.to_array()[:, [0, 1, 2, 3, 7]]
            off = t_next - a[0, 0]
            for row in a:
                yield row[0] + off, row[1], row[2], row[3], row[4], is_test
            t_next = a[-1, 0] + off + GAP_S


def run(train, test, seed, speed, agent, params=None):
    cfg = OnlineConfig(
        method='best',
        agent=agent,
        seed=seed,
        trainer_between_states=False,
        agent_hyperparameters=dict(params or {}),
    )
    ident = OnlineIdentifier(cfg)
    rows = []  # (truth next, {name: prediction}) of the test transitions
    prev = None
    t0 = time.monotonic()
    t_first = None
    next_poll = 0.0
    try:
        for t, u, v, r, d, is_test in stream(train, test):
            if t_first is None:
                t_first = t
            if speed > 0:
                wait = t0 + (t - t_first) / speed - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            ident.on_rudder(d)
            ident.on_state(t, u, v, r)
            if prev is not None and is_test and 0 < t - prev[0] < 1.5 * ident.dt:
                rows.append((np.array([u, v, r]), prev[1]))
            pt, preds = ident.last_predictions
            prev = None
            if (
                pt == t
                and ident.warm
                and agent in preds
                and 'published' in preds
                and 'stack' in preds
            ):
                s = np.array([u, v, r, d])
                out = {
                    'persistence': preds['persistence'],
                    'per-ddpg': preds[agent],
                    'rls': preds['rls'],
                    'stack': preds['stack'],
                    'published best': preds['published'],
                    'published per-ddpg': ident.published_value(agent, s, preds[agent]),
                    'published rls': ident.published_value('rls', s, preds['rls']),
                }
                prev = (t, out)
            now = time.monotonic()
            if now >= next_poll:
                next_poll = now + 0.2
                ident.poll_trainer()
                ident.apply_agent_weights()
        if not rows:
            raise SystemExit('no test transition had every prediction (the agent never got ready: '
                             'a slower --speed gives its worker time to train)')
        scale = ident.metric_scale
        truth = np.array([a for a, _ in rows])

        def rmse(name):
            p = np.array([b[name] for _, b in rows])
            return float(np.mean(np.sqrt(np.mean(((p - truth) / scale) ** 2, axis=0))))

        base = rmse('persistence')
        res = {'n': len(rows), 'persistence_rmse': base}
        for c in COLS:
            e = rmse(c)
            res[c] = (e, 1.0 - e / base)
        res['horizon'] = {
            k: h['skill'] for k, h in ident.horizon_skills().items() if h.get('skill') is not None
        }
        res['updates'] = (ident.agent_stats or {}).get('steps')
        res['wall_s'] = time.monotonic() - t0
        return res
    finally:
        ident.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--sets', nargs='+', default=['bags', 'usv-causal'])
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--speed', type=float, default=2.0)
    ap.add_argument('--agent', default='per-ddpg')
    ap.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help="the agent's hyperparameter, as ship-ident train --param (repeatable)",
    )
    a = ap.parse_args(argv)
    from ship_ident.commands.train import parse_params

    params = parse_params(a.param)
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.sets:
            train, test = load(name, Path(tmp))
            print(f'\n## {name}: {len(train)} training bags, {len(test)} test bags, '
                  f'speed {a.speed:g}x', flush=True)
            print('| seed | updates | ' + ' | '.join(f'{c} skill' for c in COLS)
                  + ' | horizon 5 s (published, per-ddpg, rls) | n |')
            print('|' + '---|' * (len(COLS) + 4))
            per = {c: [] for c in COLS}
            for seed in range(a.seeds):
                res = run(train, test, seed, a.speed, a.agent, params)
                for c in COLS:
                    per[c].append(res[c][1])
                h = res['horizon']
                hs = ', '.join(
                    f'{h[k]:+.3f}' if k in h else '-' for k in ('published', a.agent, 'rls')
                )
                print(f'| {seed} | {res["updates"]} | '
                      + ' | '.join(f'{res[c][1]:+.3f}' for c in COLS)
                      + f' | {hs} | {res["n"]} |', flush=True)
            print('| mean | | ' + ' | '.join(
                f'{statistics.mean(per[c]):+.3f}' for c in COLS) + ' | | |')


if __name__ == '__main__':
    main()
