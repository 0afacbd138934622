#!/usr/bin/env python3
"""
What the learning phase's heading programme and the agent's seed do to MPC on a per-ddpg model.

The closed-loop benchmark (``closed_loop.py``) learns its online model while the PD autopilot
sails a heading zigzag of ±20° setpoints, then hands over to MPC on that model for a 30° change.
Here the same programme (and others) is sailed without learning, a per-ddpg model is trained
offline on the 7000 transitions (40 s budget, as the benchmark's offline rows) for each seed, and
MPC on it makes the 30° change from straight ahead. It separates three things one online run
mixes: the data, the seed and the online schedule.

Programmes (setpoint flips every ``closed_loop.ZIGZAG_HALF_PERIOD``, the sign alternating):

* ``pm20``: ±20°, the benchmark's;
* ``pm30``: ±30°;
* ``mixed``: amplitudes 10, 20, 30, 15, 25, 5° in turn, each for one + and one − leg.

Run: ``OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/learning_programme.py --seeds 0 1 2 3``
(about 1 min per programme and seed on the 2-core machine).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'benchmarks'))

import closed_loop as B  # noqa: E402
from ship_ident import control as C  # noqa: E402
from ship_ident.learning.base import make_method  # noqa: E402
from ship_ident.maneuvers import ManeuverRun  # noqa: E402

MIXED_DEG = (10.0, 20.0, 30.0, 15.0, 25.0, 5.0)


def _sign(leg: int) -> float:
    return 1.0 if leg % 2 == 0 else -1.0


# heading setpoint (deg from the initial heading) of each leg, the sign alternating
PROGRAMMES = {
    'pm20': B.learning_setpoint_deg,
    'pm30': lambda leg: 30.0 * _sign(leg),
    'mixed': lambda leg: MIXED_DEG[(leg // 2) % len(MIXED_DEG)] * _sign(leg),
}


def sail(ship: str, programme: str):
    """PD autopilot on the programme for the benchmark's learning time: (S, S_next) and the log."""
    pd = C.PIDAutopilot.for_ship(ship)
    run = ManeuverRun(ship, 'external', rate_hz=1 / B.DT)
    s = run.step()
    half = int(B.ZIGZAG_HALF_PERIOD[ship] / B.DT)
    rows = []
    for k in range(int(B.LEARN_S[ship] / B.DT)):
        rows.append((s.u, s.v, s.r, s.delta))
        psi_d = math.radians(PROGRAMMES[programme](k // half))
        run.set_command(pd.command(s.t, s.psi, s.r, psi_d))
        s = run.step()
    X = np.asarray(rows)
    return X[:-1], X[1:], X


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--ship', default='mariner', choices=['mariner', 'usv'])
    ap.add_argument('--programmes', nargs='+', default=list(PROGRAMMES), choices=PROGRAMMES)
    ap.add_argument('--seeds', nargs='+', type=int, default=[0, 1, 2, 3])
    ap.add_argument('--budget-s', type=float, default=40.0, help='per-ddpg offline training (s)')
    ap.add_argument('--change-deg', type=float, default=30.0)
    a = ap.parse_args(argv)
    ship = a.ship
    print(f'load average at the start {B.load()}')
    print(
        '\n| programme | seed | rudder beyond 25° | heading after '
        f'{B.OPEN_LOOP_S[ship]:g} s at {B.OPEN_LOOP_RUDDER_DEG[ship]:g}° | MPC settling (s) '
        '| overshoot (deg) |'
    )
    print('|---|---|---|---|---|---|', flush=True)
    summary = {}
    for programme in a.programmes:
        S, Sn, X = sail(ship, programme)
        beyond = float(np.mean(np.abs(np.degrees(X[:, 3])) > 25.0))
        for seed in a.seeds:
            m = make_method('per-ddpg', seed=seed)
            m.fit(S, Sn, budget_s=a.budget_s)
            heading = B.open_loop_response(ship, m)[-1]
            mpc = C.make_mpc(ship, m, B.DT)
            res = C.heading_change(
                ship,
                mpc,
                a.change_deg,
                B.DURATION[ship],
                control_period_s=mpc.config.control_period_s,
            )
            settle = res.metrics['settling_s']
            summary.setdefault(programme, []).append(settle)
            print(
                f'| {programme} | {seed} | {beyond:.2f} | {heading:.1f}° | {B.fmt(settle)} | '
                f'{res.metrics["overshoot_deg"]:.2f} |',
                flush=True,
            )
    print('\n| programme | MPC settling, median over seeds (s) | min-max (s) |')
    print('|---|---|---|')
    for programme, vals in summary.items():
        print(
            f'| {programme} | {B.fmt(float(statistics.median(vals)))} | '
            f'{B.fmt(min(vals))}-{B.fmt(max(vals))} |'
        )
    print(f'\nload average at the end {B.load()}')
    print(f'({time.process_time():.0f} s of CPU)')


if __name__ == '__main__':
    main()
