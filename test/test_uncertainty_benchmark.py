"""``benchmarks/uncertainty.py``: the seed summary, the bag-sets rows and the results' files."""

import importlib.util
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _bench():
    path = os.path.join(os.path.dirname(HERE), 'benchmarks', 'uncertainty.py')
    spec = importlib.util.spec_from_file_location('bench_uncertainty', path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(tmp_path, name, rows):
    cols = ['Case', 'Method', 'Cov u', 'NLL', 'FR cov']
    d = tmp_path / name
    d.mkdir()
    table = {'title': 'T', 'columns': cols, 'rows': rows}
    (d / 'uncertainty_results.json').write_text(json.dumps({'table': table}))
    return str(d)


def test_summary_gives_median_range_and_runs_in_band(tmp_path, capsys):
    runs = [
        _run(tmp_path, 's0', [['kv', 'rls', 0.95, -18.0, 0.90], ['kv', 'm', 0.99, 1, 0.5]]),
        _run(tmp_path, 's1', [['kv', 'rls', 0.97, -17.0, 0.80], ['kv', 'm', None, 2, 0.6]]),
        # a method missing, and a case only this run has
        _run(tmp_path, 's2', [['kv', 'rls', 0.85, -19.0, 0.86], ['tc', 'rls', 0.5, 3, 0.9]]),
    ]
    _bench().summarize(runs, str(tmp_path / 'out'))
    text = (tmp_path / 'out' / 'uncertainty_seeds.md').read_text()
    rows = {tuple(c.strip() for c in line.split('|')[1:3]): line for line in text.splitlines()}
    rls = [c.strip() for c in rows[('kv', 'rls')].split('|')[3:6]]
    assert rls[0] == '0.95 [0.85, 0.97] 2/3'  # coverage: in [0.90, 0.98] at two runs of three
    assert rls[1] == '-18 [-19, -17]'  # not a coverage: no count
    assert rls[2] == '0.86 [0.8, 0.9] 2/3'  # the free-run band: >= 0.85
    m = [c.strip() for c in rows[('kv', 'm')].split('|')[3:6]]
    assert m[0] == '0.99 [0.99, 0.99] 0/1'  # the run without a value is left out
    assert m[2] == '0.55 [0.5, 0.6] 0/2'
    tc = [c.strip() for c in rows[('tc', 'rls')].split('|')[3:6]]
    assert tc[0] == '0.5 [0.5, 0.5] 0/1'
    assert 'over 3 runs' in capsys.readouterr().out


def test_bag_rows_score_the_validation_part_and_the_test_runs():
    # the bag-sets part's rows on short noisy USV zigzags (its own data sets are make-bag bags)
    from ship_ident.maneuvers import simulate

    def run(angle, seed):
        return simulate(
            ship='usv',
            maneuver='zigzag',
            angle_deg=angle,
            rate_hz=10.0,
            duration_s=80.0,
            noise='nlv2',
            seed=seed,
        )

    rows = _bench().bag_rows('synthetic', 'rls', [run(20.0, 1)], [run(10.0, 2)], None, 0)
    assert [r[:3] for r in rows] == [['synthetic', 'val', 'rls'], ['synthetic', 'test', 'rls']]
    for r in rows:
        assert all(0.0 <= c <= 1.0 for c in r[3:6] + [r[7]])
        assert r[6] > 0.0  # the mean predicted std of r
        assert np.isfinite(r[8])  # the one-step skill


def test_results_are_written_atomically_with_non_finite_numbers_as_null(tmp_path):
    path = tmp_path / 'uncertainty_bag_sets.json'
    path.write_text('{"old": true}')
    _bench()._write_json({'rows': [[1.0, float('nan'), np.float64(0.5)]]}, str(path))
    assert json.loads(path.read_text()) == {'rows': [[1.0, None, 0.5]]}
    assert os.listdir(tmp_path) == ['uncertainty_bag_sets.json']  # no temporary file left


def test_default_budget_is_the_one_users_train_with():
    """The benchmark trains as ``ship-ident train`` and ``reproduce`` do, not at its own budget."""
    from ship_ident import reproduction as rp
    from ship_ident.learning.base import make_method

    budget = _bench().build_parser().parse_args([]).budget_s
    assert budget == make_method('per-ddpg').hp.budget_s
    assert budget == rp.Context().budget_s
