"""
Every method on measured and noisy data: one-step and 1 / 5 / 10 s skill, free run, divergences.

    .venv/bin/python benchmarks/real_data.py [--sets kvlcc2 bags usv-noisy] [--methods ...]
        [--seeds 3] [--budget-s 60] [--out results/real_data] [--quick]

Data sets (each: train on the training files whole, test on the test files, none seen in training):

* ``kvlcc2``: the HSVA free-running model tests of the KVLCC2 (SIMMAN 2008, ../shared/data, read in
  place): trained on Z_20_10_P, tested on the nine zigzags with |delta| <= 20 deg.
* ``bags``: the sample bags (bags/): ``ship-ident extract --rate 10`` of usv_zigzag15_train for
  training, usv_zigzag10_test for testing.
* ``usv-noisy``: the paper's USV protocol on simulated bags written by ``ship-ident make-bag`` with
  the sensor noise of a low-cost GPS/IMU (its defaults: GPS 1 m per axis at 5 Hz with 0.1 s
  latency, IMU heading 0.2 deg + 0.15 deg Gauss-Markov, gyro 0.01 deg/s/sqrt(Hz) with bias, rudder
  0.1 deg; ship_ident/bagio/sensors.py): five +-20 deg zigzags for training (seeds 11-15, starboard
  and port first), four +-10 deg zigzags for testing (seeds 21-24), each extracted at 10 Hz.
* ``usv-causal``: the same bags through the causal (live) filter, ``extract --causal``: what the
  identifier learns from on a boat, noisier than the smoothed extraction.

Per method and data set, over ``--seeds`` training seeds: mean and spread (half of max - min) of
the test one-step skill, the 1 / 5 / 10 s rollout skills
(``ship_ident.evaluation.horizon_errors``), the free-run RMSE (mean over u, v, r, in units of the
training data's MaxAbs, the same for every method) and the persistence free-run RMSE, the number of
test files whose free run diverged, and the training time. Persistence is a row of its own (its
skill is 0 by construction). Printed as Markdown tables and written to ``--out``/real_data.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ship_ident import cli  # noqa: E402
from ship_ident.commands.train import parse_params  # noqa: E402
from ship_ident.data import read_csv, transitions  # noqa: E402
from ship_ident.evaluation import evaluate  # noqa: E402
from ship_ident.learning.base import make_method  # noqa: E402
from ship_ident.reproduction import (  # noqa: E402
    HSVA_TEST_IN_RANGE,
    HSVA_TRAIN,
    KVLCC2_DIR_DEFAULT,
    read_hsva,
)

METHODS = ('persistence', 'arx', 'poly3', 'rls', 'mlp', 'per-ddpg')
DETERMINISTIC = ('persistence', 'arx', 'poly3', 'rls')
AGENTS = ('per-ddpg', 'ddpg')  # name prefixes of the agent family: --steps and --param apply


def _extract(bag, out_csv, causal=False):
    rc = cli.main(
        ['extract', '--bag', str(bag), '--rate', '10', '--out', str(out_csv), '--quiet']
        + (['--causal'] if causal else [])
    )
    if rc != 0:
        raise SystemExit(f'extract failed for {bag}')
    tr = read_csv(out_csv)
    tr.source = Path(bag).name
    return tr


def load_set(name, work: Path):
    if name == 'kvlcc2':
        d = os.path.join(os.environ.get('SHIP_IDENT_KVLCC2_DIR', KVLCC2_DIR_DEFAULT), 'hsva')
        return [read_hsva(os.path.join(d, HSVA_TRAIN))], [
            read_hsva(os.path.join(d, f)) for f in HSVA_TEST_IN_RANGE
        ]
    if name == 'bags':
        bags = REPO / 'bags'
        return (
            [_extract(bags / 'usv_zigzag15_train', work / 'bags_train.csv')],
            [_extract(bags / 'usv_zigzag10_test', work / 'bags_test.csv')],
        )
    if name in ('usv-noisy', 'usv-causal'):
        causal = name == 'usv-causal'
        train, test = [], []
        for i, (angle, seed, dur) in enumerate(
            [
                (20, 11, 90),
                (20, 12, 90),
                (20, 13, 90),
                (20, 14, 90),
                (20, 15, 90),
                (10, 21, 60),
                (10, 22, 60),
                (10, 23, 60),
                (10, 24, 60),
            ]
        ):
            bag = work / f'usv_z{angle}_s{seed}'
            signed = -angle if i % 2 else angle  # odd runs port first
            args = [
                'make-bag',
                '--ship',
                'usv',
                '--maneuver',
                'zigzag',
                '--angle',
                str(signed),
                '--heading',
                str(angle),
                '--duration',
                str(dur),
                '--seed',
                str(seed),
                '--out',
                str(bag),
                '--force',
            ]
            if not bag.exists() and cli.main(args) != 0:
                raise SystemExit(f'make-bag failed: {args}')
            (train if angle == 20 else test).append(
                _extract(bag, work / f'{bag.name}{"_c" if causal else ""}.csv', causal)
            )
        return train, test
    raise SystemExit(f'unknown data set {name!r}')


def run_one(method, seed, budget_s, train, test, steps=None, hp=None):
    S, Sn = transitions(train)
    m = make_method(method, seed=seed, **(hp or {}))
    t0 = time.perf_counter()
    kw = {'budget_s': budget_s} if method not in DETERMINISTIC else {}
    if steps and method.startswith(AGENTS):
        kw = {'n_steps': steps}
    m.fit(S, Sn, **kw)
    t_time = time.perf_counter() - t0
    res = evaluate(m, test, 0.0, p_time_calls=0, t_time_s=t_time, do_uncertainty=False)
    fr = res['free_run']
    # free-run RMSE in one set of units for every method: the training data's MaxAbs (each model
    # reports it in its own scaler's units, and RLS's scale carries a headroom)
    to_common = np.array([res['scale'][d] for d in 'uvr']) / np.max(np.abs(S[:, :3]), axis=0)

    def common(d):
        v = np.array([d[k] if d[k] is not None else np.nan for k in 'uvr'])
        return float(np.mean(v * to_common)) if np.all(np.isfinite(v)) else None

    return {
        'skill': res['skill'],
        'h1': res['horizons']['1']['skill'],
        'h5': res['horizons']['5']['skill'],
        'h10': res['horizons']['10']['skill'],
        'free_run_rmse': common(fr['rmse']),
        'free_run_persistence_rmse': common(fr['persistence_rmse']),
        'divergences': sum(1 for e in fr['per_file'] if e['diverged_at_s'] is not None),
        'n_files': len(fr['per_file']),
        't_time_s': t_time,
    }


def _ms(vals, fmt='{:+.3f}'):
    vals = [v for v in vals if v is not None]
    if not vals:
        return '—'
    if len(vals) == 1:
        return fmt.format(vals[0])
    return f'{fmt.format(float(np.mean(vals)))} ± {(max(vals) - min(vals)) / 2:.3f}'


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--sets', nargs='+', default=['kvlcc2', 'bags', 'usv-noisy'])
    ap.add_argument('--methods', nargs='+', default=list(METHODS))
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument(
        '--budget-s', type=float, default=60.0, help='training budget of the neural methods'
    )
    ap.add_argument(
        '--steps',
        type=int,
        default=None,
        help='train the agents for this many updates instead of --budget-s (independent of load)',
    )
    ap.add_argument('--out', default=str(REPO / 'results' / 'real_data'))
    ap.add_argument('--quick', action='store_true', help='one seed, 10 s budgets (a smoke run)')
    ap.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help='hyperparameter override for the per-ddpg family, as ship-ident train --param '
        '(repeatable), e.g. actor_activation=tanh',
    )
    a = ap.parse_args(argv)
    hp = parse_params(a.param)
    if a.quick:
        a.seeds, a.budget_s = 1, 10.0
    import torch

    torch.set_num_threads(1)
    os.makedirs(a.out, exist_ok=True)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.sets:
            train, test = load_set(name, Path(tmp))
            print(
                f'\n## {name}: train {", ".join(t.source for t in train)} '
                f'({sum(len(t) for t in train)} samples); '
                f'test {len(test)} files ({sum(len(t) for t in test)} samples)\n',
                flush=True,
            )
            print(
                '| method | one-step skill | 1 s skill | 5 s skill | 10 s skill | free-run RMSE '
                '(persistence) '
                '| divergences | T-time (s) |'
            )
            print('|---|---|---|---|---|---|---|---|', flush=True)
            results[name] = {}
            for method in a.methods:
                seeds = [0] if method in DETERMINISTIC else list(range(a.seeds))
                kw = hp if method.startswith(AGENTS) else {}
                rows = [
                    run_one(method, s, a.budget_s, train, test, a.steps, kw) for s in seeds
                ]
                results[name][method] = rows
                pers = rows[0]['free_run_persistence_rmse']
                print(
                    f'| {method} | {_ms([r["skill"] for r in rows])} | '
                    f'{_ms([r["h1"] for r in rows])} | '
                    f'{_ms([r["h5"] for r in rows])} | {_ms([r["h10"] for r in rows])} | '
                    f'{_ms([r["free_run_rmse"] for r in rows], "{:.3f}")} ({pers:.3f}) | '
                    f'{sum(r["divergences"] for r in rows)}/{sum(r["n_files"] for r in rows)} | '
                    f'{_ms([r["t_time_s"] for r in rows], "{:.1f}")} |',
                    flush=True,
                )
    out = os.path.join(a.out, 'real_data.json')
    with open(out, 'w') as f:
        json.dump(
            {
                'argv': sys.argv[1:],
                'budget_s': a.budget_s,
                'seeds': a.seeds,
                'hyperparameters': hp,
                'results': results,
            },
            f,
            indent=1,
        )
    print(f'\nwrote {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
