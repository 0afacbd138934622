#!/usr/bin/env python3
"""
Benchmark: how far the predictive uncertainty can be trusted, and what it costs.

1. **Coverage table** (:func:`ship_ident.reproduction_uncertainty.table_uncertainty`): 95 %
   coverage, NLL and mean std of the one-step predictions and the free-run band coverage, per
   method, on the Mariner 20°/20° zigzag validation (Nlv2), the 30° turning circle (out of the
   training data), the KVLCC2 test zigzags and the sample USV test bag; reliability diagram.
2. **Online window coverage**: the identifier core (:class:`ship_ident.online.OnlineIdentifier`,
   RLS published) fed a USV random-manoeuvre stream with sensor noise Nlv2; the window coverage of
   the 95 % interval after the warm-up; ``online-agent``: the same stream fed at
   ``--online-speed`` times real time with the agent (``per-ddpg``, its worker training)
   published, the window coverage of its covariance (its own recent errors).
3. **P-time with uncertainty**: median wall time of one single-state ``predict_dist`` of a K = 5
   ``per-ddpg`` ensemble, against ``predict`` of one member, in the same run.
4. **The turning circle, error against spread** (``turning``): each of ``--methods`` trained as
   ``ship-ident train`` does on the Mariner 20°/20° zigzag with Nlv2, then, on its validation part
   and on the 30° turning circle: the one-step RMSE against the measured and against the
   noiseless next state, the mean predicted std (its noise and epistemic parts for an ensemble),
   the 95 % coverage and the variance scale that would make that coverage 0.95, all in the
   model's MaxAbs units: whether a wider spread out of the data is the model's error or not.
5. **Over several trainings** (``--only table --seeds S1 S2 ...``, or ``--only seeds-summary
   --runs DIR ...`` over table runs made apart): the median [min, max] of every cell, and in how
   many runs each coverage cell met its target. One training of an ensemble differs from the
   next by a few hundredths in coverage (docs/uncertainty.md): a single run is one draw.
6. **Simulated bags with a low-cost GPS/IMU** (``bag-sets``): the coverage on the bag sets of
   ``benchmarks/real_data.py`` (``make-bag``, smoothed and live-filter extraction); through the
   live filter the test zigzags run faster than any training state.

    .venv/bin/python benchmarks/uncertainty.py      # the per-ddpg part of the table ~13 min
    .venv/bin/python benchmarks/uncertainty.py --only ptime online       # ~1 min
    .venv/bin/python benchmarks/uncertainty.py --only online-agent       # ~2 min
    .venv/bin/python benchmarks/uncertainty.py --only turning --methods rls per-ddpg  # ~8 min
    .venv/bin/python benchmarks/uncertainty.py --only table --methods rls per-ddpg --seeds 0 1
    .venv/bin/python benchmarks/uncertainty.py --only seeds-summary --runs OUT1 OUT2 --out OUT
    .venv/bin/python benchmarks/uncertainty.py --only bag-sets --methods rls per-ddpg  # ~15 min
"""

import argparse
import json
import os
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


def table(args):
    """Run the coverage table at ``--seed``, or at each of ``--seeds`` (then their summary)."""
    if not args.seeds:
        return _table_one(args, args.seed, args.out)
    outs = []
    for seed in args.seeds:
        outs.append(os.path.join(args.out, f'seed{seed}'))
        _table_one(args, seed, outs[-1])
    summarize(outs, args.out)


def _table_one(args, seed, out):
    from ship_ident import reproduction as rp
    from ship_ident.reproduction_uncertainty import reliability_figure, table_uncertainty

    ctx = rp.Context(
        budget_s=args.budget_s,
        out=out,
        seed=seed,
        save_models=False,
        log=lambda s: print(s, flush=True),
    )
    os.makedirs(out, exist_ok=True)
    t = table_uncertainty(ctx, runs=args.methods)
    _print_and_write(t, os.path.join(out, 'uncertainty_table.md'))
    fig = reliability_figure(ctx, os.path.join(out, 'fig_reliability.png'))
    _write_json(
        {
            'table': t,
            'results': ctx.results.get('uncertainty'),
            'reliability': ctx.reliability,
        },
        os.path.join(out, 'uncertainty_results.json'),
    )
    print(
        f'wrote {out}/uncertainty_table.md, uncertainty_results.json'
        + (f', {fig}' if fig else '')
    )


#: the coverage columns of the table, and the band the issue asks of them
COVERAGE_COLUMNS = ('Cov u', 'Cov v', 'Cov r', 'FR cov')
TARGET_BAND = (0.90, 0.98)


def _print_and_write(t: dict, path: str) -> None:
    """Print table ``t`` and write it to the Markdown file ``path`` (atomically)."""
    from ship_ident import reproduction as rp
    from ship_ident.data import atomic_write_bytes

    text = rp.format_table(t)
    print('\n' + text + '\n', flush=True)
    atomic_write_bytes(path, ('```\n' + text + '\n```\n').encode())


def _write_json(obj, path: str) -> None:
    """Write ``obj`` (non-finite numbers as null) to the JSON file ``path`` (atomically)."""
    from ship_ident import reproduction as rp
    from ship_ident.data import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(rp._clean(obj), indent=1).encode())


def summarize(dirs, out):
    """
    Print and write the median [min, max] of every cell over the runs in ``dirs``.

    Each of ``dirs`` holds the ``uncertainty_results.json`` of one ``--only table`` run (one seed:
    the Mariner data's noise, the members' seeds and resamples, the bootstrap draws). A coverage
    cell also says in how many runs it lay in [0.90, 0.98] (the free-run band: >= 0.85).
    """
    from ship_ident.reproduction_grid import _merge_order

    tables = []
    for d in dirs:
        with open(os.path.join(d, 'uncertainty_results.json')) as f:
            tables.append(json.load(f)['table'])
    cols = tables[0]['columns']
    # every (case, method) of any run, in the runs' order
    keys = _merge_order([[tuple(r[:2]) for r in t['rows']] for t in tables])
    rows = []
    for key in keys:
        vals = [next((r for r in t['rows'] if tuple(r[:2]) == key), None) for t in tables]
        row = list(key)
        for i, c in enumerate(cols[2:], 2):
            v = np.array([float(r[i]) for r in vals if r is not None and r[i] is not None])
            if v.size == 0:
                row.append(None)
                continue
            cell = f'{np.median(v):.3g} [{v.min():.3g}, {v.max():.3g}]'
            if c in COVERAGE_COLUMNS:
                lo, hi = (0.85, 1.0) if c == 'FR cov' else TARGET_BAND
                cell += f' {int(np.sum((v >= lo) & (v <= hi)))}/{v.size}'
            row.append(cell)
        rows.append(row)
    t = {
        'title': f'Prediction uncertainty over {len(dirs)} runs: median [min, max]; coverage '
        'cells: runs in [0.90, 0.98] (FR cov: >= 0.85)',
        'columns': cols,
        'rows': rows,
        'notes': [f'runs: {", ".join(dirs)}'],
    }
    _print_and_write(t, os.path.join(out, 'uncertainty_seeds.md'))
    print(f'wrote {out}/uncertainty_seeds.md')


def seeds_summary(args):
    summarize(args.runs, args.out)


#: the columns of the bag-sets table
BAG_COLUMNS = ['Set', 'Part', 'Method', 'Cov u', 'Cov v', 'Cov r', 'Std r', 'FR cov', 'Skill']


def bag_rows(set_name, method, train, test, budget_s, seed):
    """
    Train ``method`` as ``ship-ident train`` does on ``train``; return its two rows of the table.

    Trained on the first 71.4 % of every training trajectory (the table's split; its last 20 %
    held out for the recalibration), scored on the rest of them (``val``) and on ``test``
    (never trained on): 95 % one-step coverage per DOF, the mean predicted std of r (MaxAbs units
    of the model), the free-run band's coverage (mean of u, v, r) and the one-step skill.
    """
    from ship_ident.evaluation import evaluate
    from ship_ident.reproduction_uncertainty import TRAIN_FRACTION, train_model

    m, _ = train_model(train, method, TRAIN_FRACTION, budget_s=budget_s, seed=seed)
    rows = []
    for part, trajs, frac in (('val', train, TRAIN_FRACTION), ('test', test, 0.0)):
        res = evaluate(m, trajs, frac)
        u = res.get('uncertainty') or {}
        one = u.get('one_step') or {}
        cov = one.get('coverage_95') or {}
        fr = (u.get('free_run') or {}).get('coverage_95') or {}
        std_r = (one.get('mean_std') or {}).get('r')
        rows.append(
            [
                set_name,
                part,
                method,
                cov.get('u'),
                cov.get('v'),
                cov.get('r'),
                std_r,
                fr.get('mean'),
                res['skill'],
            ]
        )
    return rows


def bag_sets(args):
    """
    Tabulate the coverage on simulated bags with a low-cost GPS/IMU's noise (``--bag-sets``).

    The data sets of ``benchmarks/real_data.py``: ``ship-ident make-bag`` bags of the USV (five
    +-20 deg zigzags to train on, four +-10 deg zigzags to test on, which lose less speed),
    extracted smoothed (``usv-noisy``) or through the live filter (``usv-causal``, what the
    identifier learns from on a boat). The live estimate drops every bag's first 30 s
    (``startup_s``) and with them the fast approach: there every test state is 12-17 % faster
    than any training state; smoothed, the approach is kept and the test states lie in range.
    """
    import tempfile
    from pathlib import Path

    sys.path.insert(0, os.path.join(REPO, 'benchmarks'))
    import real_data

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for set_name in args.bag_sets:
            train, test = real_data.load_set(set_name, Path(tmp))
            for method in args.methods:
                rows += bag_rows(set_name, method, train, test, args.budget_s, args.seed)
                for r in rows[-2:]:
                    print('  ' + ' '.join(str(x) for x in r), flush=True)
    t = {
        'title': f'95 % coverage on simulated bags with a low-cost GPS/IMU (seed {args.seed})',
        'columns': BAG_COLUMNS,
        'rows': rows,
        'notes': [
            'val: the last 28.6 % of the training bags; test: the +-10 deg zigzag bags. Std r: '
            'mean predicted 1-sigma of r (MaxAbs units); FR cov: free-run band (mean of u, v, r).'
        ],
    }
    os.makedirs(args.out, exist_ok=True)
    _print_and_write(t, os.path.join(args.out, 'uncertainty_bag_sets.md'))
    _write_json(t, os.path.join(args.out, 'uncertainty_bag_sets.json'))
    print(f'wrote {args.out}/uncertainty_bag_sets.md, uncertainty_bag_sets.json')


def _noisy_stream(args):
    """Return the online parts' stream: USV random manoeuvres (+-25 deg), Nlv2 noise, 10 Hz."""
    from ship_ident.maneuvers import simulate

    return simulate(
        ship='usv',
        maneuver='random',
        angle_deg=25.0,
        rate_hz=10.0,
        duration_s=args.online_s,
        noise='nlv2',
        seed=args.seed,
    )


def online(args):
    """Window coverage of the identifier core on a noisy stream, and the per-state cost it adds."""
    from ship_ident.online import OnlineConfig, OnlineIdentifier

    tr = _noisy_stream(args)

    def stream(with_cov):
        ident = OnlineIdentifier(
            OnlineConfig(method='rls', agent='', warmup_samples=300, diagnostics_window=600),
            start_trainer=False,
        )
        if not with_cov:
            ident.covariances = lambda s, preds: {}
        n_pub = n_cov = 0
        cover, times = [], []
        for k in range(len(tr)):
            ident.on_rudder(float(tr.delta[k]), float(tr.t[k]) - 0.01)
            t0 = time.perf_counter()
            p = ident.on_state(
                float(tr.t[k]), float(tr.u[k]), float(tr.v[k]), float(tr.r[k]), defer_learning=True
            )
            t1 = time.perf_counter()
            ident.learn_pending()
            times.append((t1 - t0, time.perf_counter() - t0))
            if p is not None:
                n_pub += 1
                n_cov += p.cov is not None
            u = ident.diagnostics()['uncertainty'].get('rls') if k % 600 == 599 else None
            if u:
                cover.append((round(float(tr.t[k])), u['coverage_95'], u['mean_std']))
        return n_pub, n_cov, cover, np.array(times)

    n_pub, n_cov, cover, t_on = stream(True)
    _, _, _, t_off = stream(False)
    print(
        f'online (USV random manoeuvres +-25 deg, Nlv2, {args.online_s:g} s at 10 Hz, RLS '
        'published): '
        f'{n_pub} predictions, {n_cov} with a covariance; window coverage (600 transitions) every '
        '60 s:'
    )
    for t, c, s in cover:
        print(
            f'  t {t:5d} s  coverage u {c["u"]:.3f} v {c["v"]:.3f} r {c["r"]:.3f}   mean std u '
            f'{s["u"]:.2e} '
            f'v {s["v"]:.2e} r {s["r"]:.2e}'
        )
    for label, col in (('arrival -> prediction', 0), ('whole state (with learning)', 1)):
        a, b = np.median(t_on[:, col]) * 1e3, np.median(t_off[:, col]) * 1e3
        print(
            f'  core time per state, {label}: {a:.3f} ms with the covariance, {b:.3f} ms without '
            f'(+{a - b:.3f} ms, median)'
        )


def online_agent(args):
    """Window coverage of the identifier's learning agent (its worker training) on the stream."""
    from ship_ident.online import OnlineConfig, OnlineIdentifier

    tr = _noisy_stream(args)
    ident = OnlineIdentifier(
        OnlineConfig(
            method='per-ddpg',
            agent='per-ddpg',
            seed=args.seed,
            warmup_samples=300,
            diagnostics_window=600,
            trainer_between_states=False,
        )
    )
    print(
        f'online agent (USV random manoeuvres +-25 deg, Nlv2, {args.online_s:g} s at 10 Hz fed at '
        f'{args.online_speed:g}x real time, per-ddpg published, its worker training): window '
        'coverage (600 transitions) every 60 s once the agent predicts:'
    )
    t0 = time.monotonic()
    next_poll = 0.0
    try:
        for k in range(len(tr)):
            wait = t0 + (float(tr.t[k]) - float(tr.t[0])) / args.online_speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            ident.on_rudder(float(tr.delta[k]), float(tr.t[k]) - 0.01)
            ident.on_state(float(tr.t[k]), float(tr.u[k]), float(tr.v[k]), float(tr.r[k]))
            now = time.monotonic()
            if now >= next_poll:
                next_poll = now + 0.2
                ident.poll_trainer()
                ident.apply_agent_weights()
            if k % 600 == 599:
                unc = ident.diagnostics()['uncertainty']
                u = unc.get('per-ddpg')
                if not u or not u.get('coverage_95'):
                    t_s = round(float(tr.t[k]))
                    print(f'  t {t_s:5d} s  agent: no window yet ({sorted(unc)})')
                    continue
                c, sd = u['coverage_95'], u['mean_std']
                print(
                    f'  t {round(float(tr.t[k])):5d} s  coverage u {c["u"]:.3f} v {c["v"]:.3f} '
                    f'r {c["r"]:.3f}   mean std u {sd["u"]:.2e} v {sd["v"]:.2e} r {sd["r"]:.2e}'
                    f'   updates {(ident.agent_stats or {}).get("steps")}'
                )
    finally:
        ident.close()


def ptime(args):
    from ship_ident.learning.uncertainty import Ensemble
    from ship_ident.maneuvers import simulate
    from ship_ident.data import transitions

    tr = simulate(
        ship='mariner', maneuver='zigzag', angle_deg=20.0, rate_hz=10.0, duration_s=200.0
    )
    S, Sn = transitions([tr])
    e = Ensemble('per-ddpg', k=5)
    e.fit(S, Sn, budget_s=20.0)
    e.var_scale = np.array([1.2, 1.1, 1.3])
    x = S[len(S) // 2]
    one = e.members[0]
    res = {}
    for _ in range(7):
        for name, f in (
            ('predict_dist, K=5', lambda: e.predict_dist(x)),
            ('predict, K=5', lambda: e.predict(x)),
            ('predict, one member', lambda: one.predict(x)),
        ):
            f()
            t0 = time.perf_counter()
            for _ in range(2000):
                f()
            res.setdefault(name, []).append((time.perf_counter() - t0) / 2000)
    base = np.median(res['predict, one member'])
    print('P-time (median of 7 x 2000 single-state calls):')
    for k, v in res.items():
        print(f'  {k:22s} {np.median(v):.2e} s  ({np.median(v) / base:.2f} x one member)')
    print(f'  load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores')


def turning(args):
    from ship_ident import reproduction as rp
    from ship_ident.learning.uncertainty import Ensemble, z_value
    from ship_ident.reproduction_uncertainty import TRAIN_FRACTION, train_model
    from ship_ident.uncertainty_eval import ensemble_split, one_step_dist

    z95 = z_value(0.95)
    ctx = rp.Context(budget_s=args.budget_s, out=args.out, seed=args.seed, save_models=False)
    zz = ctx.mariner('zigzag', 20.0, noise='nlv2')  # the uncertainty table's two Mariner cases
    cases = (
        ('val', zz, ctx.mariner('zigzag', 20.0), TRAIN_FRACTION),
        ('turning', ctx.mariner('turning', 30.0, noise='nlv2'), ctx.mariner('turning', 30.0), 0.0),
    )
    for method in args.methods:
        m, _ = train_model([zz], method, TRAIN_FRACTION, budget_s=args.budget_s, seed=args.seed)
        scale = np.asarray(m.scaler.scale, dtype=float)[:3]  # the units of the tables
        print(f'{method} (seed {args.seed}), MaxAbs units, u / v / r:')
        std = {}
        for name, tr, truth, ff in cases:
            d = one_step_dist(m, tr, ff)
            sd = np.sqrt(np.diagonal(d['cov'], axis1=-2, axis2=-1)) / scale
            e = (d['next'] - d['mean']) / scale
            e0 = (truth.states()[d['index'] + 1, :3] - d['mean']) / scale
            zs = np.abs(e) / sd
            std[name] = sd.mean(axis=0)
            rows = {
                'RMSE, measured': np.sqrt(np.mean(e**2, axis=0)),
                'RMSE, noiseless': np.sqrt(np.mean(e0**2, axis=0)),
                'mean std': std[name],
                'coverage 95 %': np.mean(zs <= z95, axis=0),
                'scale to 0.95': (np.quantile(zs, 0.95, axis=0) / z95) ** 2,
            }
            if isinstance(m, Ensemble):
                split = ensemble_split(m, d['cov'], scale)
                for key, label in (('mean_epistemic_std', 'epistemic std'),
                                   ('mean_noise_std', 'noise std')):
                    rows[label] = [split[key][c] for c in 'uvr']
            for k, v in rows.items():
                print(f'  {name:8s} {k:16s} ' + ' / '.join(f'{x:.4f}' for x in v))
        r = std['turning'] / std['val']
        print('  mean std, turning / val: ' + ' / '.join(f'{x:.2f}' for x in r))


def build_parser() -> argparse.ArgumentParser:
    """Return the command line; its training budget is ``per-ddpg``'s own default."""
    from ship_ident.learning.base import method_class

    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--out', default=os.path.join(REPO, 'results', 'uncertainty'))
    ap.add_argument(
        '--budget-s',
        type=float,
        default=method_class('per-ddpg').defaults.budget_s,
        help='neural methods: each member\'s training budget, wall s (default: per-ddpg\'s own, '
        '%(default)g, as ship-ident train and reproduce use; members stop at its 600-epoch cap '
        'first on a quiet machine)',
    )
    ap.add_argument(
        '--methods',
        nargs='+',
        default=['persistence', 'rls', 'poly3', 'per-ddpg'],
        help='runs; METHOD:K trains an ensemble of K (per-ddpg:1: one model, full budget)',
    )
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument(
        '--seeds',
        type=int,
        nargs='+',
        help='table: one run per seed (under OUT/seed<S>), then their median [min, max]',
    )
    ap.add_argument(
        '--runs', nargs='+', default=[], help='seeds-summary: the OUT folders of table runs'
    )
    ap.add_argument('--online-s', type=float, default=600.0)
    ap.add_argument(
        '--online-speed', type=float, default=5.0, help='online-agent: stream x real time'
    )
    ap.add_argument(
        '--only',
        nargs='+',
        default=['table', 'online', 'online-agent', 'ptime'],
        choices=(
            'table', 'online', 'online-agent', 'ptime', 'turning', 'seeds-summary', 'bag-sets'
        ),
    )
    ap.add_argument(
        '--bag-sets',
        nargs='+',
        default=['usv-noisy', 'usv-causal'],
        choices=('usv-noisy', 'usv-causal'),
        help='bag-sets: which of real_data.py\'s simulated bag sets',
    )
    return ap


def main():
    args = build_parser().parse_args()
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    for part in args.only:
        {
            'table': table,
            'online': online,
            'online-agent': online_agent,
            'ptime': ptime,
            'turning': turning,
            'seeds-summary': seeds_summary,
            'bag-sets': bag_sets,
        }[part](args)
    print(f'finished in {time.perf_counter() - t0:.0f} s')


if __name__ == '__main__':
    main()
