"""
What a model of the state alone reaches one step ahead on measured data, against one with history.

    .venv/bin/python benchmarks/markov_ceiling.py [--kvlcc2-dir DIR] [--lags 0 1 2 4]

The KVLCC2 HSVA free-running tests (../shared/data, read in place; SIMMAN 2008): trained on
Z_20_10_P, tested on the nine zigzags with |delta| <= 20 deg, as ``benchmarks/real_data.py``.
Ridge least squares (lambda 1e-6 on the MaxAbs-normalised features, plus a constant) of the
increment [u, v, r](t+1) - [u, v, r](t), fitted on the whole training file, on:

* the state [u, v, r, delta](t) (the paper's inputs, a linear model);
* the same plus second-order terms of the manoeuvring equations (|v|v, |r|r, v r, u delta,
  |delta|delta: the cross-flow drag and rudder terms of the modular models, e.g. Yasukawa &
  Yoshimura 2015);
* either, plus the states of the last ``L`` samples (``--lags``).

Prints the test one-step skill against persistence (1 - mean RMSE / mean persistence RMSE over
u, v, r in training-MaxAbs units, as ``ship-ident evaluate``) and per DOF, and the lag-k
autocorrelation of the training file's increments. A model of the state alone (every method
here) is bounded by the first rows; the lagged rows show what the measured history adds.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from real_data import load_set  # noqa: E402  (the same KVLCC2 train / test split)

from ship_ident.errors import ShipIdentError  # noqa: E402

RIDGE = 1e-6


def states(tr):
    return np.column_stack([tr.u, tr.v, tr.r, tr.delta])


def features(X, lags, quadratic):
    """Rows for k = lags .. n-2: the state at k, the ``lags`` states before, terms, 1."""
    n = X.shape[0]
    cols = [X[lags - j:n - 1 - j] for j in range(lags + 1)]
    s = X[lags:n - 1]
    if quadratic:
        u, v, r, d = s.T
        cols.append(np.column_stack([np.abs(v) * v, np.abs(r) * r, v * r, u * d, np.abs(d) * d]))
    cols.append(np.ones((n - 1 - lags, 1)))
    return np.hstack(cols), X[lags + 1:, :3] - X[lags:n - 1, :3]


def skill(train, tests, lags, quadratic):
    scale = np.r_[np.max(np.abs(train[:, :3]), axis=0), 1.0]
    F, Y = features(train / scale, lags, quadratic)
    W = np.linalg.solve(F.T @ F + RIDGE * np.eye(F.shape[1]), F.T @ Y)
    err, pers = [], []
    for X in tests:
        Ft, Yt = features(X / scale, lags, quadratic)
        err.append(Yt - Ft @ W)
        pers.append(Yt)
    rm = np.sqrt(np.mean(np.concatenate(err) ** 2, axis=0))
    rp = np.sqrt(np.mean(np.concatenate(pers) ** 2, axis=0))
    return 1.0 - rm.mean() / rp.mean(), 1.0 - rm / rp


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument(
        '--kvlcc2-dir', help='the data set (default: $SHIP_IDENT_KVLCC2_DIR or ../shared/data)'
    )
    ap.add_argument('--lags', nargs='+', type=int, default=[0, 1, 2, 4])
    args = ap.parse_args(argv)
    if args.kvlcc2_dir:
        os.environ['SHIP_IDENT_KVLCC2_DIR'] = args.kvlcc2_dir
    try:
        train_trs, test_trs = load_set('kvlcc2', None)
    except ShipIdentError as exc:
        raise SystemExit(f'KVLCC2 data: {exc} (--kvlcc2-dir)') from None
    train = states(train_trs[0])
    tests = [states(t) for t in test_trs]
    print(
        f'KVLCC2: train {train_trs[0].source} ({train.shape[0]} samples), '
        f'{len(tests)} test files\n'
    )
    print('| inputs | lags | one-step skill | u | v | r |')
    print('|---|---|---|---|---|---|')
    for lags in args.lags:
        for quadratic in (False, True):
            sk, per = skill(train, tests, lags, quadratic)
            name = 'state + 2nd-order terms' if quadratic else 'state (linear)'
            print(f'| {name} | {lags} | {sk:.3f} | ' + ' | '.join(f'{x:.3f}' for x in per) + ' |')
    D = np.diff(train[:, :3], axis=0)
    D = D - D.mean(axis=0)
    print('\nAutocorrelation of the training increments at lag 1, 2, 5, 10 samples:')
    for c, name in enumerate('uvr'):
        x = D[:, c]
        ac = [float(np.dot(x[:-k], x[k:]) / np.dot(x, x)) for k in (1, 2, 5, 10)]
        print(f'  {name}: ' + ', '.join(f'{a:.3f}' for a in ac))


if __name__ == '__main__':
    main()
