"""ship-ident train → evaluate round trip on small simulated CSV files, and the one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ship_ident.cli import main
from ship_ident.data import read_csv, write_csv
from ship_ident.maneuvers import simulate
from ship_ident.model_io import load_model

KEYS = [
    'one_step.rmse',
    'one_step.r2',
    'one_step.r2_increment',
    'persistence.rmse',
    'free_run.rmse',
]


@pytest.fixture(scope='module')
def csvs(tmp_path_factory):
    d = tmp_path_factory.mktemp('data')
    a, b, c = d / 'zz20.csv', d / 'zz10.csv', d / 'zz20_5hz.csv'
    write_csv(a, simulate(maneuver='zigzag', angle_deg=20.0, rate_hz=10.0, duration_s=80.0))
    write_csv(b, simulate(maneuver='zigzag', angle_deg=10.0, rate_hz=10.0, duration_s=60.0))
    write_csv(c, simulate(maneuver='zigzag', angle_deg=20.0, rate_hz=5.0, duration_s=60.0))
    return a, b, c


def _get(d, dotted):
    for k in dotted.split('.'):
        d = d[k]
    return d


def test_train_evaluate_round_trip(tmp_path, csvs, capsys):
    a, b, _ = csvs
    model = tmp_path / 'poly3'
    assert (
        main(
            [
                'train',
                '--data',
                str(a),
                str(b),
                '--method',
                'poly3',
                '--ship',
                'mariner',
                '--out',
                str(model),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert 'training-set metrics' in out and 'saved' in out
    m, meta = load_model(model)
    ta, tb = read_csv(a), read_csv(b)
    na, nb = int(0.714 * len(ta) + 0.5), int(0.714 * len(tb) + 0.5)
    assert meta['n_transitions'] == (na - 1) + (nb - 1)  # no pair straddles the two files
    assert [d['file'] for d in meta['training_data']] == ['zz20.csv', 'zz10.csv']
    assert all(len(d['sha256']) == 64 for d in meta['training_data'])
    assert meta['dt'] == pytest.approx(0.1) and meta['ship'] == 'mariner' and meta['t_time_s'] >= 0

    js, pred = tmp_path / 'val.json', tmp_path / 'val.csv'
    assert (
        main(
            [
                'evaluate',
                '--model',
                str(model),
                '--data',
                str(a),
                '--from-fraction',
                '0.714',
                '--json',
                str(js),
                '--predictions',
                str(pred),
            ]
        )
        == 0
    )
    res = json.loads(js.read_text())
    for k in KEYS:
        for dof in ('u', 'v', 'r', 'mean'):
            assert isinstance(_get(res, k)[dof], float)
    for k in ('skill', 'p_time_s', 't_time_s', 'n_samples'):
        assert isinstance(res[k], (int, float))
    assert isinstance(res['free_run']['heading_error_deg'], float)
    assert res['n_samples'] == len(ta) - 1 - int(0.714 * len(ta) + 0.5)
    assert res['skill'] > 0.5  # poly3 on the Mariner (itself a cubic model)
    rows = np.loadtxt(pred, delimiter=',', skiprows=1, ndmin=2)
    assert rows.shape == (res['n_samples'], 16)
    sd = np.sqrt(np.diagonal(m.predict_dist(rows[:, 3:7])[1], axis1=1, axis2=2))
    np.testing.assert_allclose(rows[:, 13:16], sd, rtol=1e-12)  # u_std, v_std, r_std
    for dof in ('u', 'v', 'r', 'mean'):
        assert 0.0 <= res['uncertainty']['one_step']['coverage_95'][dof] <= 1.0
        assert 0.0 <= res['uncertainty']['free_run']['coverage_95'][dof] <= 1.0
    assert isinstance(res['uncertainty']['one_step']['nll'], float)
    # the band coverage at evaluate()'s horizons, keyed as its horizons
    assert set(res['uncertainty']['horizons']) == {
        k for k, h in res['horizons'].items() if h['n_starts']
    }
    assert (
        meta['calibration']['refitted_on_all']
        and len(meta['uncertainty']['calibration']['scale']) == 3
    )
    # an analytic method's sampled runs draw white noise (no persistence recorded)
    assert 'rollout_rho' not in meta['uncertainty']['calibration'] and m.rollout_rho is None
    assert np.array_equal(rows[:, 10:13], m.predict(rows[:, 3:7]))  # full precision in the CSV
    assert np.array_equal(rows[:, 7:10], ta.states()[rows[:, 1].astype(int) + 1, :3])


def test_train_mlp_with_params_and_budget(tmp_path, csvs):
    import torch

    torch.set_num_threads(1)
    a, _, _ = csvs
    model = tmp_path / 'mlp'
    assert (
        main(
            [
                'train',
                '--data',
                str(a),
                '--method',
                'mlp',
                '--param',
                'max_steps=200',
                '--param',
                'width=32',
                '--budget-s',
                '20',
                '--seed',
                '2',
                '--quiet',
                '--out',
                str(model),
            ]
        )
        == 0
    )
    m, meta = load_model(model)
    # an ensemble of 5 by default, each member a normal mlp
    assert meta['config']['ensemble']['k'] == 5 and meta['seed'] == 2
    assert (
        meta['config']['members'][0]['width'] == 32
        and meta['fit_log']['members'][0]['steps'] <= 200
    )
    assert meta['uncertainty']['available'] and meta['calibration']['kind'] == 'variance_scale'
    # the ensemble's noise persistence of the sampled runs is saved and reloaded with it
    rho = meta['uncertainty']['calibration']['rollout_rho']
    np.testing.assert_array_equal(m.rollout_rho, rho)
    assert len(rho) == 3 and all(0.0 <= v < 1.0 for v in rho)
    assert main(['evaluate', '--model', str(model), '--data', str(a), '--no-free-run']) == 0


def test_errors_are_one_line_exit_2(tmp_path, csvs, capsys):
    a, _, c = csvs
    model = tmp_path / 'arx'
    assert (
        main(['train', '--data', str(a), '--method', 'arx', '--quiet', '--out', str(model)]) == 0
    )
    capsys.readouterr()
    bad = tmp_path / 'bad.csv'
    bad.write_text('t,u,v\n1,2,3\n')
    cases = [
        ['train', '--data', str(bad), '--method', 'arx', '--out', str(tmp_path / 'x')],
        [
            'train',
            '--data',
            str(a),
            '--method',
            'arx',
            '--train-fraction',
            '1.5',
            '--out',
            str(tmp_path / 'x'),
        ],
        [
            'train',
            '--data',
            str(a),
            '--method',
            'arx',
            '--param',
            'bogus=1',
            '--out',
            str(tmp_path / 'x'),
        ],
        [
            'train',
            '--data',
            str(a),
            str(c),
            '--method',
            'arx',
            '--out',
            str(tmp_path / 'x'),
        ],  # 10 Hz + 5 Hz
        ['evaluate', '--model', str(tmp_path / 'missing'), '--data', str(a)],
        ['evaluate', '--model', str(model), '--data', str(c)],  # dt mismatch
        ['evaluate', '--model', str(model), '--data', str(bad)],
        ['evaluate', '--model', str(model), '--data', str(a), '--from-fraction', '1.0'],
        ['evaluate', '--model', str(model), '--data', str(a), '--horizons-s', '5', '-1'],
        ['evaluate', '--model', str(model), '--data', str(a), '--horizons-s', 'soon'],
        ['evaluate', '--model', str(model), '--data', str(a), '--horizon-stride', '0'],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith(f'ship-ident {argv[0]}: error: ') and '\n' not in err, err
    (model / 'metadata.json').write_text('{garbage')
    assert main(['evaluate', '--model', str(model), '--data', str(a)]) == 2
    assert 'not valid JSON' in capsys.readouterr().err


def test_cli_subprocess_lists_methods(csvs):
    p = subprocess.run(
        [sys.executable, '-m', 'ship_ident', 'train', '--help'],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0
    for name in ('persistence', 'arx', 'poly3', 'mlp', 'lstm'):
        assert name in p.stdout


def test_hsva_reader_conventions():
    import os
    from ship_ident import reproduction as rp

    path = os.path.join(rp.KVLCC2_DIR_DEFAULT, 'hsva', rp.HSVA_TRAIN)
    if not os.path.isfile(path):
        pytest.skip('KVLCC2 data not available')
    tr = rp.read_hsva(path)
    assert tr.dt == pytest.approx(0.05)
    assert tr.u[0] == pytest.approx(1.179, abs=0.01) and abs(tr.v[0]) < 0.01
    # our convention: positive rudder turns the ship to starboard (positive r some seconds later)
    k = 20
    assert np.corrcoef(tr.delta[:-k], tr.r[k:])[0, 1] > 0.3
    # r is the heading rate
    assert np.corrcoef(np.gradient(tr.psi, tr.t), tr.r)[0, 1] > 0.99


def test_reproduction_smoke(tmp_path):
    from ship_ident import reproduction as rp

    ctx = rp.Context(
        budget_s=1.0, out=str(tmp_path), methods=['poly3'], save_models=False, log=lambda s: None
    )
    res = rp.run(ctx, tables=['2', '3'], figs=False)
    t2 = res['tables']['2']
    labels = [r[0] for r in t2['rows']]
    assert labels[:3] == ['paper: LSTM', 'paper: Improved DDPG', 'paper: Improved PER-DDPG']
    assert labels[3:] == ['persistence', 'poly3']
    pers = ctx.results['zigzag20_10Hz']['persistence']['val']
    assert (
        pers['skill'] == 0.0 and 1e-3 < pers['one_step']['rmse']['mean'] < 2e-3
    )  # at 10 Hz: ≈ 0.0013
    assert ctx.results['zigzag20_10Hz']['poly3']['val']['skill'] > 0.9
    text = (tmp_path / 'tables.md').read_text()
    assert 'Table 2.' in text and 'Table 3.' in text
    json.loads((tmp_path / 'results.json').read_text())
