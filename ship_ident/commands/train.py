r"""
``ship-ident train``: learn a model of the ship's dynamics from CSV files.

The model is saved as a model directory.

Example::

    ship-ident train --data zigzag20.csv --method poly3 --out models/poly3
    ship-ident train --data zz20.csv zz10.csv --method per-ddpg --budget-s 300 --seed 1 \
        --out models/ddpg

Each file contributes the transitions of its first ``--train-fraction`` (the paper's 71.4 %, Zhu et
al. 2023 sec. 4.1) of samples; pairs never straddle two files nor a gap in time. The MaxAbs scaler
is fitted on those training states. The command prints progress, then the evaluation indexes on the
training data (they are *training* metrics: validate with ``ship-ident evaluate --from-fraction``),
and saves the model directory (:mod:`ship_ident.model_io`).

:func:`train_model` is the same procedure as a function (used by the reproduction benchmark).
"""

from __future__ import annotations

import json
import math
import os
import time
from typing import Callable, Optional, Sequence

import numpy as np

from ship_ident.data import Trajectory, common_dt, read_csv, training_slices
from ship_ident.learning.base import MethodError, method_names


def _method_choices():
    try:
        return method_names()
    except Exception:  # a method module that fails to import must not break the whole CLI
        return None


def register(sub):
    p = sub.add_parser(
        'train',
        help='train an identification method on CSV files and save a model directory',
        description='Train a model of the next [u, v, r] from [u, v, r, delta] on the first '
        '--train-fraction of each CSV file, print progress and training-set metrics, and '
        'save a model directory (weights.safetensors + metadata.json).',
    )
    p.add_argument('--data', nargs='+', required=True, metavar='CSV', help='training CSV file(s)')
    choices = _method_choices()
    p.add_argument(
        '--method',
        required=True,
        choices=choices,
        metavar='METHOD',
        help='identification method' + (f': {", ".join(choices)}' if choices else ''),
    )
    p.add_argument(
        '--train-fraction',
        type=float,
        default=0.714,
        metavar='F',
        help='leading fraction of every file used for training (default: 0.714, Zhu et al. 2023)',
    )
    p.add_argument(
        '--budget-s',
        type=float,
        default=None,
        metavar='S',
        help='wall-clock training budget in seconds (default: the method\'s own stopping rule)',
    )
    p.add_argument('--seed', type=int, default=0, metavar='N', help='random seed (default: 0)')
    p.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help='hyperparameter override, VALUE parsed as JSON if possible (repeatable)',
    )
    p.add_argument(
        '--ensemble',
        type=int,
        default=None,
        metavar='K',
        help='train K members (moving-block bootstrap resamples, own seeds) for the '
        'predictive uncertainty, and one model of all the data for the point prediction; '
        'default 5 for per-ddpg, ddpg, per-ddpg-faithful, mlp, lstm '
        'and 0 (the method alone, its analytic covariance) for the others; every model '
        'gets --budget-s (T-time K + 1 times one model\'s) unless --split-budget',
    )
    p.add_argument(
        '--split-budget',
        action='store_true',
        help='split --budget-s between the ensemble members (faster, worse: docs/uncertainty.md)',
    )
    p.add_argument(
        '--calibration-fraction',
        type=float,
        default=None,
        metavar='F',
        help='hold out the last F of every training slice to recalibrate the predicted '
        'variance (default 0.2; 0: no recalibration). Methods without an ensemble are '
        'then refitted on the whole slice and keep the scale',
    )
    p.add_argument(
        '--calibration-two-sided',
        action='store_true',
        help='let the recalibration narrow the predicted variance too (default: it only widens '
        'it; docs/uncertainty.md "Widen only")',
    )
    p.add_argument('--ship', default=None, help='ship name stored in the metadata (e.g. mariner)')
    p.add_argument('--out', required=True, metavar='MODEL_DIR', help='model directory to write')
    p.add_argument('--quiet', action='store_true', help='print no progress lines')
    p.set_defaults(func=run)


def parse_params(items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition('=')
        if not sep or not key.strip():
            raise MethodError(f'--param {item!r}: expected KEY=VALUE')
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            out[key.strip()] = value
    return out


def train_model(
    trajs: Sequence[Trajectory],
    method: str,
    train_fraction: float = 0.714,
    budget_s: Optional[float] = None,
    seed: int = 0,
    params: Optional[dict] = None,
    callback: Optional[Callable[[dict], None]] = None,
    ship: Optional[str] = None,
    files: Optional[Sequence[str]] = None,
    training_metrics: bool = True,
    ensemble: Optional[int] = None,
    calibration_fraction: Optional[float] = None,
    split_budget: bool = False,
    widen_only: bool = True,
):
    """
    Train ``method`` on the leading ``train_fraction`` of each trajectory.

    Returns ``(method_object, metadata)``; metadata is ready
    for :func:`ship_ident.model_io.save_model`
    (dt, ship, t_time_s, training_data with SHA-256 of each file or trajectory, fit log, metrics).
    ``ensemble`` and ``calibration_fraction``: see :mod:`ship_ident.learning.uncertainty` (None:
    the defaults; the held-out part is the last ``calibration_fraction`` of each training slice).
    """
    from ship_ident.learning import uncertainty as unc
    from ship_ident.evaluation import evaluate
    from ship_ident.model_io import file_sha256

    if budget_s is not None and not (budget_s > 0 and math.isfinite(budget_s)):
        raise MethodError(f'--budget-s must be a positive number of seconds, got {budget_s}')
    trajs = list(trajs)
    dt = common_dt(trajs)
    train = training_slices(trajs, train_fraction)
    cal_fraction = (
        unc.DEFAULT_CALIBRATION_FRACTION if calibration_fraction is None else calibration_fraction
    )
    t0 = time.perf_counter()
    m, log, calibration, (S, S_next) = unc.train_calibrated(
        train,
        method,
        seed=seed,
        params=params,
        ensemble=ensemble,
        budget_s=budget_s,
        callback=callback,
        calibration_fraction=cal_fraction,
        split_budget=split_budget,
        widen_only=widen_only,
    )
    t_time = time.perf_counter() - t0
    data = []
    for i, (tr, sl) in enumerate(zip(trajs, train)):
        f = files[i] if files is not None else tr.source
        entry = {
            'file': os.path.basename(f) if f else '',
            'path': os.path.abspath(f) if f and os.path.isfile(f) else None,
            'n_samples': len(tr),
            'n_train': len(sl),
        }
        entry['sha256'] = file_sha256(f) if f and os.path.isfile(f) else None
        entry['data_sha256'] = tr.sha256()
        data.append(entry)
    meta = {
        'dt': dt,
        'ship': ship,
        't_time_s': t_time,
        'train_fraction': train_fraction,
        'budget_s': budget_s,
        'n_transitions': int(S.shape[0]),
        'training_data': data,
        'hyperparameters': dict(params or {}),
        'calibration': calibration,
        'calibration_fraction': cal_fraction if calibration else 0.0,
        'ensemble': getattr(m, 'k', 0),
    }
    try:
        text = json.dumps(log, allow_nan=False, default=float)
        meta['fit_log'] = log if len(text) < 200_000 else {'omitted': f'{len(text)} characters'}
    except (TypeError, ValueError):
        meta['fit_log'] = {'omitted': 'not JSON-able'}
    if training_metrics:
        meta['metrics'] = {
            'train': evaluate(
                m, train, 0.0, t_time_s=t_time, p_time_calls=200, do_uncertainty=False
            )
        }
    return m, meta


def _progress_printer(quiet: bool):
    last = [0.0]
    t0 = time.perf_counter()

    def cb(info: dict):
        if quiet:
            return
        now = time.perf_counter()
        if now - last[0] < 2.0:
            return
        last[0] = now
        parts = [f'{now - t0:7.1f} s']
        for k, v in info.items():
            if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
                parts.append(f'{k} {v}')
            elif isinstance(v, (float, np.floating)) and k != 'elapsed_s':
                parts.append(f'{k} {v:.4g}')
        print('  ' + '  '.join(parts), flush=True)

    return cb


def run(args):
    from ship_ident.evaluation import format_table
    from ship_ident.model_io import save_model

    params = parse_params(args.param)
    trajs = [read_csv(p) for p in args.data]
    print(
        f'training {args.method} on {len(trajs)} file(s), first {args.train_fraction:.1%} of each'
        + (f', budget {args.budget_s:g} s' if args.budget_s else ''),
        flush=True,
    )
    m, meta = train_model(
        trajs,
        args.method,
        args.train_fraction,
        args.budget_s,
        args.seed,
        params,
        callback=_progress_printer(args.quiet),
        ship=args.ship,
        files=args.data,
        ensemble=args.ensemble,
        calibration_fraction=args.calibration_fraction,
        split_budget=args.split_budget,
        widen_only=not args.calibration_two_sided,
    )
    print(
        f'trained in {meta["t_time_s"]:.1f} s on {meta["n_transitions"]} transitions '
        f'(dt {meta["dt"]:g} s); training-set metrics:'
    )
    print(format_table(meta['metrics']['train']))
    out = save_model(args.out, m, meta)
    print(f'saved {out}')
    return 0
