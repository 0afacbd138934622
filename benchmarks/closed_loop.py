"""
Closed-loop heading control on the simulators: PD against MPC on the true and identified models.

    .venv/bin/python benchmarks/closed_loop.py [--ships mariner usv] [--changes 10 30 60]
        [--mpc-changes 30] [--full] [--random-too] [--budget-s 40] [--online-rtf R]
        [--figure docs/closed_loop.png]

For each ship and heading change, from straight ahead at the design speed (simulator core,
10 Hz, no noise, the external rudder of ship_ident.maneuvers):

* ``pd``: the Nomoto PID autopilot (ship_ident.control, pole placement, Fossen 2011 §15.3.1);
* ``mpc-true``: MPC through the true simulator model (TrueModelPredictor, the upper bound);
* ``mpc-per-ddpg`` / ``mpc-poly3``: MPC through a model identified offline from a 20°/20° zigzag
  of the same ship (the paper's run length; per-ddpg trained ``--budget-s`` seconds);
  ``--random-too``: also ``mpc-per-ddpg-random``, per-ddpg from the random multi-step maneuver;
* ``mpc-online``: MPC through the per-ddpg model the identifier core (ship_ident.online, its
  training worker process) learned from nothing in the same run, while the PD autopilot sailed a
  setpoint zigzag (±20° about the initial heading), paced at ``--online-rtf`` times real time
  (Mariner 700 s at 5x, USV 300 s at 2x), the agent making as many updates as its worker can
  (``--updates-per-sample`` N: N per transition, the identifier's parameter); then the MPC takes
  over, holds the heading for a settling time and makes the change.

PD runs for every ``--changes``; the MPC runs (the slow part) for ``--mpc-changes`` (default 30°;
``--full``: every change). Per run: overshoot (°), settling time to ±1° (s), steady error (°, last
10 %), rudder travel ∫|δ̇| dt (°), solve time p50/p99 (ms) against the control period. Then the
identified models as simulators of the PD loop: PD run on each model (multi-step prediction,
Eq. 2 heading, servo model) against PD on the true ship, overshoot and settling time compared.
And the models' open-loop yaw response: the heading after a held rudder step near hard over
(Mariner 35 deg for 45 s, USV 30 deg for 6 s) from straight ahead, each model's multi-step
prediction against the true ship's: what an MPC plans with, beyond the zigzag's rudder angles.
Prints tables; writes the figure of the heading responses (the MPC changes). Timings are wall
clock on whatever machine runs it (the load average is printed at the start and the end).
"""

from __future__ import annotations

import argparse
import copy
import io
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ship_ident import control as C                       # noqa: E402
from ship_ident.commands.train import parse_params          # noqa: E402
from ship_ident.data import atomic_write_bytes, transitions  # noqa: E402
from ship_ident.dynamics import make_ship                 # noqa: E402
from ship_ident.learning.base import make_method          # noqa: E402
from ship_ident.maneuvers import ManeuverRun, simulate    # noqa: E402

DT = 0.1
DURATION = {'mariner': 200.0, 'usv': 25.0}  # simulated s after the change
ZIGZAG_HALF_PERIOD = {'mariner': 60.0, 'usv': 6.0}  # s between setpoint flips while learning
LEARN_S = {'mariner': 700.0, 'usv': 300.0}  # simulated s of online learning
ONLINE_RTF = {'mariner': 5.0, 'usv': 2.0}  # paced: the training worker runs in wall time
HOLD_S = {'mariner': 60.0, 'usv': 6.0}  # MPC holds the heading before the change
# open-loop check: a held rudder command near hard over from straight ahead, this long
OPEN_LOOP_RUDDER_DEG = {'mariner': 35.0, 'usv': 30.0}
OPEN_LOOP_S = {'mariner': 45.0, 'usv': 6.0}


def load():
    return '/'.join(f'{x:.1f}' for x in os.getloadavg())


def offline_models(ship, budget_s, random_too, hp=None, seed=0):
    """
    Train per-ddpg and poly3 on the 20/20 zigzag.

    With ``random_too`` also per-ddpg on the random multi-step maneuver (rudder up to 30 deg) of
    the same length, to tell data from method.
    """
    dur = make_ship(ship).reference_duration_s
    data = {
        'zigzag': transitions([simulate(ship, 'zigzag', 20.0, rate_hz=1 / DT, duration_s=dur)])
    }
    if random_too:
        data['random'] = transitions(
            [simulate(ship, 'random', 30.0, rate_hz=1 / DT, duration_s=dur)]
        )
    out = {}
    for key, name, source in (
        ('per-ddpg', 'per-ddpg', 'zigzag'),
        ('poly3', 'poly3', 'zigzag'),
        ('per-ddpg-random', 'per-ddpg', 'random'),
    ):
        if source not in data:
            continue
        S, Sn = data[source]
        m = make_method(name, seed=seed, **((hp or {}) if name == 'per-ddpg' else {}))
        t0 = time.time()
        m.fit(S, Sn, budget_s=budget_s if name == 'per-ddpg' else None)
        out[key] = m
        print(
            f'  {ship}: {name} trained offline on {len(S)} {source} transitions in '
            f'{time.time() - t0:.1f} s wall',
            flush=True,
        )
    return out


def learning_setpoint_deg(leg: int) -> float:
    """Heading setpoint (deg from the initial heading) of leg ``leg`` of the learning zigzag."""
    return 20.0 if leg % 2 == 0 else -20.0


def online_model(ship, rtf, pd, priority, updates_per_sample=0.0, hp=None, seed=0):
    """Learn per-ddpg online while PD sails a setpoint zigzag; returns (model, run)."""
    from ship_ident.online import OnlineConfig, OnlineIdentifier

    ident = OnlineIdentifier(
        OnlineConfig(
            dt=DT,
            method='per-ddpg',
            seed=seed,
            trainer_priority=priority,
            trainer_between_states=False,
            updates_per_sample=updates_per_sample,
            agent_hyperparameters=dict(hp or {}),
        )
    )
    run = ManeuverRun(ship, 'external', rate_hz=1 / DT)
    s = run.step()
    n = int(LEARN_S[ship] / DT)
    half = int(ZIGZAG_HALF_PERIOD[ship] / DT)
    wall0 = time.monotonic()
    try:
        for k in range(n):
            psi_d = math.radians(learning_setpoint_deg(k // half))
            cmd = pd.command(s.t, s.psi, s.r, psi_d)
            ident.on_rudder(s.delta)
            ident.on_state(s.t, s.u, s.v, s.r)
            if ident.poll_trainer():
                ident.apply_agent_weights()
            run.set_command(cmd)
            s = run.step()
            lag = (k + 1) * DT / rtf - (time.monotonic() - wall0)
            if lag > 0:
                time.sleep(lag)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:  # the last sync
            if ident.poll_trainer() and ident.apply_agent_weights():
                break
            time.sleep(0.2)
        stats = dict(ident.agent_stats)
        print(
            f'  {ship}: online per-ddpg after {LEARN_S[ship]:g} s simulated '
            f'({time.monotonic() - wall0:.0f} s wall): {ident.agent_status}, '
            f'{ident.agent_syncs} syncs, updates {stats.get("updates", stats.get("steps", "?"))}',
            flush=True,
        )
        agent = ident.agent
    finally:
        ident.close()
    run.last_sample = s
    return agent, run


class HeldRudder:
    """A 'controller' that commands one rudder angle (rad) throughout: an open-loop step."""

    def __init__(self, angle_rad: float):
        self.angle = float(angle_rad)
        self.solve_times = []

    def command(self, t, psi, r, psi_d, state=None):
        return self.angle


def open_loop_response(ship, model):
    """
    Heading (deg) after a third, two thirds and all of OPEN_LOOP_S under a held rudder step.

    From straight ahead at the design speed, the rudder through the servo model; the model's own
    multi-step prediction (``control.model_heading_change``, as the PD-on-the-model rows).
    """
    n = OPEN_LOOP_S[ship]
    res = C.model_heading_change(
        ship, model, DT, HeldRudder(math.radians(OPEN_LOOP_RUDDER_DEG[ship])), 0.0, n
    )
    return [
        float(np.degrees(res.psi[int(round(f * n / DT))])) for f in (1.0 / 3.0, 2.0 / 3.0, 1.0)
    ]


def fmt(v, nd=1):
    if isinstance(v, float) and math.isinf(v):
        return 'not settled'
    return f'{v:.{nd}f}' if isinstance(v, float) else str(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--ships', nargs='+', default=['mariner', 'usv'], choices=['mariner', 'usv'])
    ap.add_argument(
        '--changes',
        nargs='+',
        type=float,
        default=[10.0, 30.0, 60.0],
        help='heading changes for PD and the model-as-simulator runs',
    )
    ap.add_argument(
        '--mpc-changes',
        nargs='+',
        type=float,
        default=[30.0],
        help='heading changes for the MPC runs (the slow part)',
    )
    ap.add_argument('--full', action='store_true', help='MPC for every change of --changes')
    ap.add_argument(
        '--random-too',
        action='store_true',
        help='also per-ddpg identified offline from the random maneuver',
    )
    ap.add_argument('--budget-s', type=float, default=40.0, help='per-ddpg offline training (s)')
    ap.add_argument(
        '--online-rtf',
        type=float,
        default=None,
        help='real-time factor of the online-learning phase (default: Mariner 5, USV 2)',
    )
    ap.add_argument('--no-online', action='store_true')
    ap.add_argument(
        '--offline',
        choices=['yes', 'no'],
        default='yes',
        help='no: skip the offline-identified models (their MPC and simulator rows)',
    )
    ap.add_argument('--no-true', action='store_true', help='skip MPC on the true model')
    ap.add_argument(
        '--disturbance-gain',
        type=float,
        default=C.MPCConfig.disturbance_gain,
        help='offset-free MPC gain (0: off, the MPC as before 2026-12-17 15:10)',
    )
    ap.add_argument(
        '--trainer-priority',
        default='normal',
        choices=['idle', 'background', 'normal'],
        help='CPU priority of the online training worker (the node defaults to idle; '
        'on a machine loaded by other jobs an idle worker gets almost nothing)',
    )
    ap.add_argument(
        '--updates-per-sample',
        type=float,
        default=0.0,
        help='the online agent\'s updates per transition (the identifier parameter; 0: as many '
        'as the worker can, the node\'s default; docs/closed_loop.md measured 5 against 0)',
    )
    ap.add_argument(
        '--param',
        action='append',
        default=[],
        metavar='KEY=VALUE',
        help='per-ddpg hyperparameter override for the offline and the online agent, as '
        'ship-ident train --param (repeatable), e.g. actor_activation=tanh',
    )
    ap.add_argument(
        '--seed', type=int, default=0, help='seed of the per-ddpg agents, offline and online'
    )
    ap.add_argument('--figure', default=str(REPO / 'docs' / 'closed_loop.png'))
    args = ap.parse_args()
    hp = parse_params(args.param)
    if hp:
        print(f'per-ddpg hyperparameter overrides: {hp}', flush=True)
    changes = args.changes
    mpc_changes = changes if args.full else args.mpc_changes
    changes = sorted(set(changes) | set(mpc_changes))
    print(f'load average at the start {load()}', flush=True)
    results = []  # (ship, change, controller, metrics, period)
    curves = {}  # (ship, change) -> {controller: (t, psi_deg)}
    sim_rows = []
    open_rows = []  # (ship, model, [psi after 1/3, 2/3, 3/3 of OPEN_LOOP_S] or an error)
    for ship in args.ships:
        dur = DURATION[ship]
        models = (
            offline_models(ship, args.budget_s, args.random_too, hp, args.seed)
            if args.offline == 'yes'
            else {}
        )
        online = None
        if not args.no_online:
            rtf = args.online_rtf or ONLINE_RTF[ship]
            online = online_model(
                ship,
                rtf,
                C.PIDAutopilot.for_ship(ship),
                args.trainer_priority,
                args.updates_per_sample,
                hp,
                args.seed,
            )
        # the models' open-loop yaw response against the true ship's: what the MPC plans with
        max_step = getattr(make_ship(ship), 'max_step', None)
        step_models = {'true': C.TrueModelPredictor(ship, DT, max_step)}
        if models:
            step_models['per-ddpg (zigzag)'] = models['per-ddpg']
            step_models['poly3 (zigzag)'] = models['poly3']
        if online is not None and online[0] is not None:
            step_models['per-ddpg (online)'] = online[0]
        for name, model in step_models.items():
            try:
                open_rows.append((ship, name, open_loop_response(ship, model)))
            except C.ControlError as exc:
                open_rows.append((ship, name, str(exc)))
        for ch in changes:
            pd = C.PIDAutopilot.for_ship(ship)
            runs = {'pd': (C.heading_change(ship, pd, ch, dur), DT)}
            predictors = {} if args.no_true else {'mpc-true': C.TrueModelPredictor(ship, DT)}
            if models:
                predictors.update(
                    {'mpc-per-ddpg': models['per-ddpg'], 'mpc-poly3': models['poly3']}
                )
            if 'per-ddpg-random' in models:
                predictors['mpc-per-ddpg-random'] = models['per-ddpg-random']
            if ch not in mpc_changes:
                predictors = {}
            for name, pred in predictors.items():
                mpc = C.make_mpc(ship, pred, DT, disturbance_gain=args.disturbance_gain)
                t0 = time.time()
                runs[name] = (
                    C.heading_change(
                        ship, mpc, ch, dur, control_period_s=mpc.config.control_period_s
                    ),
                    mpc.config.control_period_s,
                )
                print(f'  {ship} {ch:g} deg {name}: {time.time() - t0:.0f} s wall', flush=True)
            if online is not None and online[0] is not None and ch in mpc_changes:
                agent = online[0]
                mpc = C.make_mpc(ship, agent, DT, disturbance_gain=args.disturbance_gain)
                # the same run: the ship as the learning phase left it (a copy for each change);
                # the MPC holds the heading, then makes the change
                run = copy.deepcopy(online[1])
                t0 = time.time()
                runs['mpc-online'] = (
                    C.heading_change(
                        ship,
                        mpc,
                        ch,
                        dur,
                        run=run,
                        control_period_s=mpc.config.control_period_s,
                        hold_s=HOLD_S[ship],
                    ),
                    mpc.config.control_period_s,
                )
                print(f'  {ship} {ch:g} deg mpc-online: {time.time() - t0:.0f} s wall', flush=True)
            for name, (res, period) in runs.items():
                results.append((ship, ch, name, res.metrics, period))
            if ch in mpc_changes:
                # from the heading the setpoint changed from (the one held before the change),
                # so that the line at the change is the setpoint even when a run drifted first
                curves[(ship, ch)] = {
                    n: (r.t, np.degrees(r.psi - (r.psi_d - math.radians(r.change_deg))))
                    for n, (r, _) in runs.items()
                }
            # the identified models as simulators of the PD loop
            true_pd = runs['pd'][0].metrics
            sims = (
                {'per-ddpg (offline)': models['per-ddpg'], 'poly3 (offline)': models['poly3']}
                if models
                else {}
            )
            if 'per-ddpg-random' in models:
                sims['per-ddpg (offline, random)'] = models['per-ddpg-random']
            if online is not None and online[0] is not None:
                sims['per-ddpg (online)'] = online[0]
            for name, model in sims.items():
                try:
                    m = C.model_heading_change(
                        ship, model, DT, C.PIDAutopilot.for_ship(ship), ch, dur
                    ).metrics
                except C.ControlError as exc:
                    m = {'overshoot_deg': math.nan, 'settling_s': math.nan, 'error': str(exc)}
                sim_rows.append((ship, ch, name, m, true_pd))

    print(f'\nload average at the end {load()}\n')
    print(
        '| ship | change (deg) | controller | overshoot (deg) | settling +-1 deg (s) | '
        'steady error (deg) | rudder travel (deg) | solve p50 (ms) | solve p99 (ms) | period (s) |'
    )
    print('|---|---|---|---|---|---|---|---|---|---|')
    for ship, ch, name, m, period in results:
        print(
            f'| {ship} | {ch:g} | {name} | {fmt(m["overshoot_deg"], 2)} | {fmt(m["settling_s"])} '
            '| '
            f'{fmt(m["steady_error_deg"], 3)} | {fmt(m["rudder_travel_deg"])} | '
            f'{fmt(m["solve_p50_ms"], 2)} | {fmt(m["solve_p99_ms"], 2)} | {period:g} |'
        )
    print('\nPD loop simulated on the identified model against the true ship:\n')
    print(
        '| ship | change (deg) | model | overshoot true / model (deg) | settling true / model (s) '
        '| settling error |'
    )
    print('|---|---|---|---|---|---|')
    for ship, ch, name, m, true in sim_rows:
        st, sm = true['settling_s'], m['settling_s']
        rel = (sm - st) / st if st and math.isfinite(st) and math.isfinite(sm) else math.nan
        print(
            f'| {ship} | {ch:g} | {name} | {fmt(true["overshoot_deg"], 2)} / '
            f'{fmt(m["overshoot_deg"], 2)} | {fmt(st)} / {fmt(sm)} | {rel * 100:+.1f} % |'
        )

    print('\nOpen loop: heading (deg) under a held rudder step from straight ahead, model against '
          'the true ship:\n')
    print('| ship | rudder (deg) | model | heading after t/3, 2t/3, t | t (s) | error at t |')
    print('|---|---|---|---|---|---|')
    truth = {ship: psi for ship, name, psi in open_rows if name == 'true'}
    for ship, name, psi in open_rows:
        if isinstance(psi, str):  # the model diverged
            print(f'| {ship} | {OPEN_LOOP_RUDDER_DEG[ship]:g} | {name} | {psi} | | |')
            continue
        ref = truth.get(ship)
        err = (psi[-1] - ref[-1]) / ref[-1] if isinstance(ref, list) else math.nan
        print(
            f'| {ship} | {OPEN_LOOP_RUDDER_DEG[ship]:g} | {name} | '
            + ', '.join(f'{p:.1f}' for p in psi)
            + f' | {OPEN_LOOP_S[ship]:g} | {err * 100:+.1f} % |'
        )

    if args.figure:
        import matplotlib

        matplotlib.use('Agg')
        import matplotlib.pyplot as plt

        keys = list(curves)
        fig, axes = plt.subplots(1, len(keys), figsize=(5.5 * len(keys), 4), squeeze=False)
        for ax, key in zip(axes[0], keys):
            for name, (t, psi) in curves[key].items():
                ax.plot(t, psi, label=name)
            ax.axhline(key[1], color='k', lw=0.5)
            ax.set_title(f'{key[0]}: {key[1]:g} deg heading change')
            ax.set_xlabel('time from the setpoint change (s)')
            ax.set_ylabel('heading change (deg)')
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format='png', dpi=110)
        atomic_write_bytes(args.figure, buf.getvalue())
        print(f'\nfigure: {args.figure}')


if __name__ == '__main__':
    main()
