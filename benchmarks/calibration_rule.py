#!/usr/bin/env python3
"""
Benchmark: the held-out recalibration's rule, two-sided against widen-only, on the same models.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/calibration_rule.py [rls per-ddpg]

For each data set of the uncertainty table (Mariner 20/20 zigzag with Nlv2 noise and the 30 deg
turning circle, the KVLCC2 test zigzags, the sample USV test bag;
:mod:`ship_ident.reproduction_uncertainty`), each method is trained once as ``ship-ident train``
does (per-ddpg: K = 5, 60 s each) and evaluated with three variance scales: the split-conformal
one (two-sided, which may narrow), the same clipped at 1 (widen only, the default) and none (the
raw covariance). Prints the 95 % one-step coverage per DOF, the NLL (MaxAbs units), the free-run
band coverage and the skill. About 12 min for both methods on 2 cores.
"""

import os
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


def main(argv=None):
    import torch

    from ship_ident import reproduction as rp
    from ship_ident.evaluation import evaluate
    from ship_ident.reproduction_uncertainty import TRAIN_FRACTION, _cases, train_model

    torch.set_num_threads(1)
    methods = (argv if argv is not None else sys.argv[1:]) or ['rls', 'per-ddpg']
    out = tempfile.mkdtemp(prefix='calibration_rule_')
    ctx = rp.Context(
        budget_s=60.0, out=out, seed=0, save_models=False, log=lambda s: print(s, flush=True)
    )
    for case, (train, evals) in _cases(ctx, print).items():
        for name in methods:
            t0 = time.perf_counter()
            m, meta = train_model(
                train, name, TRAIN_FRACTION, budget_s=60.0 if name == 'per-ddpg' else None, seed=0
            )
            rec = meta['calibration']
            conformal = np.asarray(rec['conformal_scale'])
            print(
                f'{case} {name}: trained in {time.perf_counter() - t0:.0f} s; conformal scale '
                f'{np.round(conformal, 2).tolist()}, held-out raw coverage '
                f'{np.round(rec["raw_coverage"], 3).tolist()}',
                flush=True,
            )
            for label, sc in (
                ('two-sided', conformal),
                ('widen-only', np.maximum(conformal, 1.0)),
                ('raw', np.ones(3)),
            ):
                m.var_scale = sc
                for ev, trajs, frac in evals:
                    res = evaluate(m, trajs, frac, p_time_calls=0)
                    u = res['uncertainty']
                    c = u['one_step']['coverage_95']
                    print(
                        f'   {label:10s} {ev:18s} coverage {c["u"]:.3f} {c["v"]:.3f} {c["r"]:.3f}'
                        f'  NLL {u["one_step"]["nll"]:.2f}  free-run band '
                        f'{u["free_run"]["coverage_95"]["mean"]:.3f}  skill {res["skill"]:.3f}',
                        flush=True,
                    )


if __name__ == '__main__':
    main()
