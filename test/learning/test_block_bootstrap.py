"""The moving-block bootstrap of the least-squares parameter covariance (block_bootstrap)."""

import numpy as np
import pytest

from ship_ident.learning import block_bootstrap as bb
from ship_ident.learning.base import MethodError, make_method


def _ar1(n, rho, rng):
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0] / np.sqrt(1.0 - rho * rho)
    for t in range(1, n):
        x[t] = rho * x[t - 1] + e[t]
    return x


def test_block_length_follows_the_dependence():
    rng = np.random.default_rng(0)
    white = [bb.block_length(rng.standard_normal(2000)) for _ in range(5)]
    assert max(white) <= 3.0
    slow = [bb.block_length(_ar1(2000, 0.95, rng)) for _ in range(5)]
    assert min(slow) > 10.0
    assert max(slow) <= 3.0 * np.sqrt(2000)
    assert bb.block_length(np.ones(100)) == 1.0
    with pytest.raises(bb.BlockBootstrapError, match='8 finite'):
        bb.block_length(np.arange(5.0))
    with pytest.raises(bb.BlockBootstrapError):
        bb.block_length(np.r_[np.zeros(20), np.nan])


def test_moving_block_indices_are_whole_blocks():
    rng = np.random.default_rng(1)
    idx = bb.moving_block_indices(103, 10, rng)
    assert idx.shape == (103,) and idx.min() >= 0 and idx.max() < 103
    blocks = idx[:100].reshape(10, 10)
    assert np.all(np.diff(blocks, axis=1) == 1)  # consecutive samples within every block
    assert np.array_equal(bb.moving_block_indices(5, 1, rng).shape, (5,))


def _regression(n, rho, rng):
    """Return features and targets of y = 2 x + e, x and e AR(1) of coefficient rho."""
    x = _ar1(n, rho, rng)
    e = 0.5 * _ar1(n, rho, rng)
    Phi = np.c_[np.ones(n), x]
    return Phi, (2.0 * x + e)[:, None]


def _ols(Phi, T):
    return np.linalg.lstsq(Phi, T, rcond=None)[0]


def test_resample_fits_are_the_fits_of_the_resampled_rows(monkeypatch):
    # the counts' normal equations (chunked over resamples and samples) equal a weighted least
    # squares on the gathered rows of the same draws, a near-singular resample included
    monkeypatch.setattr(bb, '_CHUNK_RESAMPLES', 7)
    monkeypatch.setattr(bb, '_CHUNK_SAMPLES', 50)
    rng = np.random.default_rng(4)
    n, p = 230, 5
    Phi = rng.standard_normal((n, p))
    Phi[:, 4] = 1.0
    T = Phi @ rng.standard_normal((p, 2)) + rng.standard_normal((n, 2))
    w = 0.99 ** np.arange(n)[::-1]
    reg = np.diag(np.r_[np.full(p - 1, 1e-3), 0.0])
    got = bb._resample_fits(Phi, T, w, reg, 9, 20, np.random.default_rng(11))
    draws = np.random.default_rng(11)
    for b in range(20):
        idx = bb.moving_block_indices(n, 9, draws)
        P, Y, wb = Phi[idx], T[idx], w[idx]
        A = (P * wb[:, None]).T @ P / wb.sum() + reg
        np.testing.assert_allclose(
            got[b], np.linalg.solve(A, (P * wb[:, None]).T @ Y / wb.sum()), rtol=1e-9, atol=1e-12
        )
    # a column that no resample excites: the batched solve falls back per resample, finite
    Phi0 = Phi.copy()
    Phi0[:, 2] = 0.0
    th = bb._resample_fits(Phi0, T, w, np.zeros((p, p)), 9, 10, np.random.default_rng(2))
    assert th.shape == (10, p, 2) and np.all(np.isfinite(th))


def test_white_residuals_give_the_textbook_covariance():
    rng = np.random.default_rng(2)
    Phi, T = _regression(1500, 0.0, rng)
    th = _ols(Phi, T)
    cov, lengths = bb.parameter_covariance(Phi, T, th, [0.0, 0.0], n_boot=300, seed=3)
    s2 = float(np.mean((T - Phi @ th) ** 2))
    textbook = s2 * np.linalg.inv(Phi.T @ Phi)
    assert lengths[0] <= 3
    assert 0.7 < cov[0, 1, 1] / textbook[1, 1] < 1.4


def test_dependent_residuals_give_the_true_sampling_variance():
    # x and e AR(1) with rho 0.95: the slope's variance is ~ (1 + rho^2) / (1 - rho^2) = 19.5
    # times the independent-residual formula; the bootstrap must see most of it
    rng = np.random.default_rng(4)
    n, rho = 2000, 0.95
    slopes, boot, textbook = [], [], []
    for rep in range(40):
        Phi, T = _regression(n, rho, rng)
        th = _ols(Phi, T)
        slopes.append(th[1, 0])
        if rep < 6:
            cov, lengths = bb.parameter_covariance(Phi, T, th, [0.0, 0.0], n_boot=100, seed=rep)
            assert lengths[0] > 10
            boot.append(cov[0, 1, 1])
            s2 = float(np.mean((T - Phi @ th) ** 2))
            textbook.append(s2 * np.linalg.inv(Phi.T @ Phi)[1, 1])
    true_var = float(np.var(slopes, ddof=1))
    assert np.median(textbook) < true_var / 5.0
    assert true_var / 3.0 < np.median(boot) < true_var * 3.0


def test_parameter_covariance_refuses_bad_input():
    Phi, T = np.ones((5, 2)), np.ones((5, 1))
    with pytest.raises(bb.BlockBootstrapError, match='n >='):
        bb.parameter_covariance(Phi, T, np.zeros((2, 1)), [0.0, 0.0])
    Phi, T = np.ones((50, 2)), np.ones((50, 1))
    T[3] = np.inf
    with pytest.raises(bb.BlockBootstrapError, match='infinite'):
        bb.parameter_covariance(Phi, T, np.zeros((2, 1)), [0.0, 0.0])


def test_check_covariance():
    good = np.stack([np.eye(4)] * 3)
    assert bb.check_covariance(good, 4).shape == (3, 4, 4)
    for bad, word in [
        (np.ones((3, 4, 5)), 'finite'),
        (np.where(np.eye(4) > 0, np.nan, 0.0)[None].repeat(3, 0), 'finite'),
        (-good, 'negative'),
        (good + np.triu(np.ones((4, 4)), 1)[None], 'symmetric'),
    ]:
        with pytest.raises(bb.BlockBootstrapError, match=word):
            bb.check_covariance(bad, 4)


def _persistent_error_data(n=3000, seed=5):
    """Simulate a first-order plant with a slow unmodelled drift the models cannot learn."""
    rng = np.random.default_rng(seed)
    d = np.repeat(rng.uniform(-0.3, 0.3, n // 100 + 1), 100)[:n]
    S = np.zeros((n + 1, 4))
    S[0, 0] = 1.0
    drift = 0.002 * _ar1(n, 0.99, rng)
    for t in range(n):
        u, v, r, _ = S[t]
        S[t, 3] = d[t]
        S[t + 1, :3] = [
            u + 0.01 * (1.0 - u),
            v + 0.02 * (-v + 0.2 * d[t]) + drift[t],
            r + 0.03 * (-r + 0.5 * d[t]) + 0.5 * drift[t],
        ]
        S[t + 1, :3] += 1e-4 * rng.standard_normal(3)
    S[n, 3] = d[-1]
    return S[:-1], S[1:]


@pytest.mark.parametrize('name', ['rls', 'poly3', 'arx'])
def test_least_squares_use_and_save_the_bootstrap_covariance(name, tmp_path):
    from ship_ident import model_io

    S, S_next = _persistent_error_data()
    m = make_method(name, seed=0)
    log = m.fit(S, S_next)
    assert m.boot_cov is not None and log['bootstrap_block_lengths'] == m.boot_lengths
    assert max(m.boot_lengths) > 5  # the drift persists: long blocks
    mean, cov = m.predict_dist(S[:50])
    assert cov.shape == (50, 3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)
    # the persistent drift is seen: wider than the independent-residual covariance
    indep = make_method(name, seed=0)
    indep.fit(S, S_next)
    indep.boot_cov = None
    _, cov0 = indep.predict_dist(S[:50])
    assert np.mean(cov[:, 2, 2]) > np.mean(cov0[:, 2, 2])
    # saved and reloaded: the same distribution
    path = tmp_path / name
    model_io.save_model(path, m, {'dt': 0.1})
    back, _ = model_io.load_model(path)
    assert back.boot_lengths == m.boot_lengths
    mean2, cov2 = back.predict_dist(S[:50])
    np.testing.assert_allclose(mean2, mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cov2, cov, rtol=1e-9, atol=1e-18)
    # a bad covariance or block-length list is refused with a clear error
    cfg, tensors = m.get_state()
    cls = type(m)
    with pytest.raises(MethodError, match='boot_cov'):
        cls.from_state(cfg, dict(tensors, boot_cov=-np.abs(tensors['boot_cov'])))
    with pytest.raises(MethodError, match='boot_block_lengths'):
        cls.from_state(dict(cfg, boot_block_lengths=[1, 2]), tensors)
    # a model saved before: no tensor, the independent-residual covariance
    old = {k: v for k, v in tensors.items() if k != 'boot_cov'}
    assert cls.from_state(cfg, old).boot_cov is None
    # learning on online: the covariance of the fitted coefficients no longer applies
    back.observe(S[0], S_next[0])
    assert back.boot_cov is None and back.has_uncertainty


def test_rls_bootstrap_covariance_survives_a_rescale():
    S, S_next = _persistent_error_data(n=1500)
    m = make_method('rls', seed=0)
    m.fit(S, S_next)
    x = S[100:110]
    _, before = m.predict_dist(x)
    m._rescale_to(m.scaler.scale * np.array([2.0, 3.0, 1.5, 4.0]))
    _, after = m.predict_dist(x)
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-18)


def test_ensemble_members_learn_from_block_resamples(tmp_path):
    from ship_ident import model_io
    from ship_ident.learning.uncertainty import Ensemble, pilot_block_length

    S, S_next = _persistent_error_data(n=1500)
    assert pilot_block_length(S, S_next) > 5  # the pilot's error persists: long blocks
    rng = np.random.default_rng(6)
    W = rng.uniform(-1.0, 1.0, (1500, 4))
    W_next = np.column_stack([0.9 * W[:, :3] + 0.01 * rng.standard_normal((1500, 3)), W[:, 3]])
    assert pilot_block_length(W, W_next) <= 3  # white residuals: the ordinary bootstrap
    assert pilot_block_length(S[:5], S_next[:5]) == 1  # too few for a pilot
    e = Ensemble('mlp', k=2, max_steps=20, width=8, seed=2)
    log = e.fit(S, S_next)
    assert log['ensemble']['block_length'] == e.block_length > 5
    model_io.save_model(tmp_path / 'ens', e, {'dt': 0.1})
    back, _ = model_io.load_model(tmp_path / 'ens')
    assert back.block_length == e.block_length


def test_ensemble_center_and_without_one(tmp_path):
    from ship_ident.learning.uncertainty import Ensemble

    S, S_next = _persistent_error_data(n=1200)
    e = Ensemble('mlp', k=2, max_steps=20, width=8, seed=3)
    log = e.fit(S, S_next)
    assert e.center is not None and log['center'] is not None
    cfg, tensors = e.get_state()
    assert any(k.startswith('center.') for k in tensors) and cfg['center']
    back = Ensemble.from_state(cfg, tensors)
    np.testing.assert_allclose(back.predict(S[:20]), e.center.predict(S[:20]), rtol=1e-9)
    # a directory saved before the center: the members' mean
    old_cfg = {k: v for k, v in cfg.items() if k != 'center'}
    old = Ensemble.from_state(old_cfg, {k: v for k, v in tensors.items() if 'center.' not in k})
    assert old.center is None
    Z = np.stack([m.predict(S[:20]) for m in old.members])
    np.testing.assert_allclose(old.predict(S[:20]), Z.mean(axis=0), rtol=1e-9)
    with pytest.raises(MethodError, match='center'):
        Ensemble.from_state(dict(cfg, center=[1, 2]), tensors)
    with pytest.raises(MethodError, match='unexpected'):
        Ensemble.from_state(old_cfg, tensors)  # center tensors without a center
    # center=False: no extra model
    f = Ensemble('mlp', k=2, max_steps=20, width=8, seed=3, center=False)
    f.fit(S, S_next)
    assert f.center is None


def test_long_run_variance_ratio():
    from ship_ident.learning.block_bootstrap import long_run_variance_ratio

    rng = np.random.default_rng(3)
    assert 0.7 < long_run_variance_ratio(rng.standard_normal(4000)) < 1.4
    x = np.zeros(4000)
    w = rng.standard_normal(4000)
    for k in range(1, x.size):
        x[k] = 0.8 * x[k - 1] + w[k]
    assert 5.0 < long_run_variance_ratio(x) < 14.0  # (1 + 0.8) / (1 - 0.8) = 9
    assert long_run_variance_ratio(w[1:] - w[:-1]) < 0.3  # an alternating series: about 0
    assert long_run_variance_ratio(np.ones(50)) == 1.0
    with pytest.raises(bb.BlockBootstrapError):
        long_run_variance_ratio(np.ones(5))
