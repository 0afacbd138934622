"""
The uncertainty table and reliability diagram of ``ship-ident reproduce``.

They are selected by ``--tables uncertainty``.

Every run is trained as ``ship-ident train`` does by default
(:func:`ship_ident.learning.uncertainty.train_calibrated`: ensembles of K = 5 for the neural
methods, the analytic covariance for the others; the variance recalibrated on the held-out last
20 % of the training slice, the non-ensembles then refitted on all of it) and scored by
:func:`ship_ident.uncertainty_eval.uncertainty_summary` on data it never saw:

=====================  ==========================================================================
case                   trained on -> evaluated on
=====================  ==========================================================================
``mariner_nlv2``       Mariner 20°/20° zigzag with noise Nlv2 (Zhu et al. 2023, Eq. 20), first
                       71.4 % -> its last 28.6 % (the paper's validation split)
``mariner_turning30``  the same models -> the 30° turning circle with Nlv2 (out of the training
                       data: the zigzag never holds the rudder long enough to reach the steady
                       turn)
``kvlcc2``             HSVA KVLCC2 20°/10° zigzag (port), first 71.4 % -> the test zigzags within
                       the training rudder range (the real-data table's "Test" files)
``usv_bag``            bags/usv_zigzag15_train (extracted) first 71.4 % -> bags/usv_zigzag10_test
=====================  ==========================================================================

Columns: the 95 % one-step coverage per DOF and its mean, the NLL (3-D Gaussian, MaxAbs units),
the mean predicted std of r (MaxAbs units), and the free-run 95 % band coverage (mean of u, v, r;
position). The reliability figure plots observed against nominal coverage at 50/80/90/95/99 %.
"""

from __future__ import annotations

import os
import time
from typing import Dict, Optional, Sequence

import numpy as np

from ship_ident.data import read_csv
from ship_ident.evaluation import evaluate

RUNS = ('persistence', 'rls', 'poly3', 'per-ddpg')
COLUMNS = [
    'Case',
    'Method',
    'Cov u',
    'Cov v',
    'Cov r',
    'Cov mean',
    'NLL',
    'Std r',
    'Epi r',
    'FR cov',
    'FR pos cov',
    'RMSE',
    'Skill',
]
TRAIN_FRACTION = 0.714


def _cases(ctx, log):
    """{case: (train trajectories, [(eval name, trajectories, from_fraction)])}."""
    from ship_ident import reproduction as rp

    cases = {}
    zz = ctx.mariner('zigzag', 20.0, noise='nlv2')
    tc = ctx.mariner('turning', 30.0, noise='nlv2')
    cases['mariner'] = (
        [zz],
        [('mariner_nlv2 val', [zz], TRAIN_FRACTION), ('mariner_turning30', [tc], 0.0)],
    )
    d = ctx.kvlcc2_dir or os.environ.get('SHIP_IDENT_KVLCC2_DIR') or rp.KVLCC2_DIR_DEFAULT
    hsva = os.path.join(d, 'hsva')
    if os.path.isfile(os.path.join(hsva, rp.HSVA_TRAIN)):
        train = rp.read_hsva(os.path.join(hsva, rp.HSVA_TRAIN))
        tests = [
            rp.read_hsva(os.path.join(hsva, f))
            for f in rp.HSVA_TEST_IN_RANGE
            if os.path.isfile(os.path.join(hsva, f))
        ]
        cases['kvlcc2'] = (
            [train],
            [('kvlcc2 val', [train], TRAIN_FRACTION), ('kvlcc2 test', tests, 0.0)],
        )
    else:
        log(f'  (skipping KVLCC2: no data under {hsva})')
    bags = getattr(ctx, 'bag_csvs', None) or _extract_bags(ctx, log)
    if bags:
        tr, te = read_csv(bags[0]), read_csv(bags[1])
        cases['usv'] = ([tr], [('usv_bag val', [tr], TRAIN_FRACTION), ('usv_bag test', [te], 0.0)])
    return cases


def _extract_bags(ctx, log):
    """Extract (train CSV, test CSV) from the sample USV bags into ``ctx.out`` (None if absent)."""
    from ship_ident.bagio.estimate import extract
    from ship_ident.bagio.read import ExtractSettings
    from ship_ident.data import write_csv

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = []
    for name in ('usv_zigzag15_train', 'usv_zigzag10_test'):
        bag = os.path.join(repo, 'bags', name)
        if not os.path.isdir(bag):
            log(f'  (skipping the USV bag case: {bag} not found)')
            return None
        csv = os.path.join(ctx.out, name + '.csv')
        if not os.path.isfile(csv):
            os.makedirs(ctx.out, exist_ok=True)
            write_csv(csv, extract(bag, ExtractSettings(rate_hz=10.0)).traj)
        out.append(csv)
    return out


def _row(case, label, res) -> list:
    u = res.get('uncertainty') or {}
    one = u.get('one_step') or {}
    fr = u.get('free_run') or {}
    c = one.get('coverage_95') or {}
    fc = fr.get('coverage_95') or {}
    return [
        case,
        label,
        c.get('u'),
        c.get('v'),
        c.get('r'),
        c.get('mean'),
        one.get('nll'),
        (one.get('mean_std') or {}).get('r'),
        (one.get('mean_epistemic_std') or {}).get('r'),
        fc.get('mean'),
        fc.get('position'),
        res['one_step']['rmse']['mean'],
        res['skill'],
    ]


def train_model(
    trajs,
    method: str,
    train_fraction: float,
    budget_s=None,
    seed: int = 0,
    ensemble: Optional[int] = None,
    split_budget: bool = False,
):
    """
    Train as ``ship-ident train`` does; return (method, {'calibration': record}).

    Its defaults: ensemble, held-out recalibration. ``budget_s`` applies to the neural methods
    only (the least squares and persistence have none).
    """
    from ship_ident.data import training_slices
    from ship_ident.learning.uncertainty import train_calibrated
    from ship_ident.reproduction import NEURAL

    if method not in NEURAL:
        budget_s = None

    m, _, rec, _ = train_calibrated(
        training_slices(trajs, train_fraction),
        method,
        seed=seed,
        ensemble=ensemble,
        budget_s=budget_s,
        split_budget=split_budget,
    )
    return m, {'calibration': rec}


def table_uncertainty(ctx, runs: Sequence[str] = RUNS, ensemble: Optional[int] = None) -> dict:
    """Train ``runs`` on every case and tabulate their uncertainty (see the module docstring)."""
    log = ctx.log
    rows, reliab, results = [], {}, {}
    runs = [r for r in runs if ctx.methods is None or r in ctx.methods or r == 'persistence']
    for case, (train, evals) in _cases(ctx, log).items():
        for label in runs:
            # "METHOD:K" trains an ensemble of K (K = 1: one model, noise only); "METHOD:Ksplit"
            # splits the budget between the members
            name, _, k = label.partition(':')
            split = k.endswith('split')
            k = int(k[:-5] if split else k) if k else ensemble
            t0 = time.perf_counter()
            m, meta = train_model(
                train,
                name,
                TRAIN_FRACTION,
                budget_s=ctx.budget_s,
                seed=ctx.seed,
                ensemble=k,
                split_budget=split,
            )
            log(
                f'  {case}: trained {label} in {time.perf_counter() - t0:.1f} s'
                + (
                    f' (calibration scale {np.round(m.var_scale, 2).tolist()})'
                    if m.var_scale is not None
                    else ''
                )
            )
            for name, trajs, frac in evals:
                res = evaluate(m, trajs, frac, p_time_calls=200)
                results[f'{name}/{label}'] = {
                    'uncertainty': res.get('uncertainty'),
                    'one_step': res['one_step'],
                    'skill': res['skill'],
                    'p_time_s': res['p_time_s'],
                    'calibration': meta.get('calibration'),
                }
                rows.append(_row(name, label, res))
                one = (res.get('uncertainty') or {}).get('one_step')
                if one:
                    reliab[f'{name}/{label}'] = {
                        lv: one['reliability'][lv]['mean'] for lv in one['reliability']
                    }
    ctx.results['uncertainty'] = results
    ctx.reliability = reliab
    return {
        'title': 'Prediction uncertainty: 95 % interval coverage (one step and free-run band), '
        'NLL and mean predicted std, on data never trained on',
        'columns': COLUMNS,
        'rows': rows,
        'notes': [
            'Coverage: share of samples whose measured next value lies in the predicted central '
            '95 % interval (target 0.90-0.98). NLL: mean 3-D Gaussian negative log-likelihood, '
            'MaxAbs units. Std r: mean predicted 1-sigma of r, MaxAbs units; Epi r: its '
            'epistemic part, the ensemble members\' spread (ensembles only).',
            'FR cov: share of free-run time steps inside the 95 % band of 50 sampled runs (mean '
            'of u, v, r); FR pos cov: inside the 95 % position ellipse.',
            'Neural methods: ensembles of K = 5 (bootstrap, own seeds, each member the budget), '
            'variance recalibrated on the last 20 % of the training slice (split-conformal 95 % '
            'quantile); "METHOD:1": one model; "METHOD:5split": 5 members sharing the budget. '
            'Others: analytic covariance, recalibrated the same way, then refitted on the whole '
            'training slice.',
        ],
    }


def reliability_figure(ctx, path: str) -> Optional[str]:
    """Observed vs nominal coverage (50/80/90/95/99 %) of every case and method (PNG)."""
    rel = getattr(ctx, 'reliability', None)
    return plot_reliability(rel, path) if rel else None


def plot_reliability(rel: Dict[str, dict], path: str) -> str:
    """
    Plot the reliability diagram: one panel per data set ('mariner', 'kvlcc2', 'usv').

    A colour per method, solid for the first evaluation of the set (validation) and dashed for the
    second (turning circle / test).
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    sets = []
    for key in rel:
        ds = key.split('_')[0].split(' ')[0]
        if ds not in sets:
            sets.append(ds)
    methods = sorted({k.split('/', 1)[1] for k in rel})
    colours = plt.rcParams['axes.prop_cycle'].by_key()['color']
    fig, axes = plt.subplots(1, len(sets), figsize=(4.5 * len(sets), 4.6), squeeze=False)
    for ax, ds in zip(axes[0], sets):
        evals = []
        for key in rel:
            e = key.split('/', 1)[0]
            if key.split('_')[0].split(' ')[0] == ds and e not in evals:
                evals.append(e)
        ax.plot([0.45, 1.0], [0.45, 1.0], 'k:', lw=1)
        for key, d in sorted(rel.items()):
            e, meth = key.split('/', 1)
            if e not in evals:
                continue
            lv = sorted(float(k) for k in d)
            ax.plot(
                lv,
                [d[f'{v:g}'] for v in lv],
                marker='o',
                ms=3,
                lw=1.2,
                ls='-' if evals.index(e) == 0 else '--',
                color=colours[methods.index(meth) % len(colours)],
                label=f'{meth} ({e.split(" ")[-1] if " " in e else e.split("_", 1)[-1]})',
            )
        ax.set_title(ds)
        ax.set_xlim(0.45, 1.0)
        ax.set_ylim(0.0, 1.02)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel('nominal coverage')
        ax.legend(fontsize=6, loc='lower right')
    axes[0][0].set_ylabel('observed coverage (mean of u, v, r)')
    fig.suptitle('Reliability of the one-step 50/80/90/95/99 % intervals (dotted: perfect)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
