"""
Test the predictive distributions.

Coverage on synthetic data with a known noise level, ensembles, recalibration, persistence of
what the uncertainty needs, sampled free-run bands.
"""

import json

import numpy as np
import pytest

from ship_ident.data import Trajectory
from ship_ident.learning.base import MethodError, make_method
from ship_ident.learning.uncertainty import (
    Ensemble,
    CoverageWindow,
    ResidualCovariance,
    build,
    conformal_quantile,
    fit_variance_scale,
    z_value,
)
from ship_ident.model_io import load_model, save_model

SIGMA = np.array([0.02, 0.01, 0.005])  # known noise std of the next [u, v, r]
A = np.array([[0.95, 0.02, 0.0, 0.05], [0.01, 0.9, 0.05, 0.1], [0.0, 0.03, 0.92, 0.2]])


def linear_data(n, seed, lo=-1.0, hi=1.0):
    """Sample a linear system (an exact arx / poly3 / rls model) with Gaussian noise SIGMA."""
    rng = np.random.default_rng(seed)
    S = rng.uniform(lo, hi, (n, 4))
    Y = S @ A.T + SIGMA * rng.standard_normal((n, 3))
    Sn = np.column_stack([Y, S[:, 3]])
    return S, Sn


def cover(method, S, Sn):
    mean, cov = method.predict_dist(S)
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    return np.mean(np.abs(Sn[:, :3] - mean) <= z_value(0.95) * sd, axis=0), sd.mean(axis=0)


@pytest.mark.parametrize('name', ['arx', 'poly3', 'rls'])
def test_least_squares_cover_95_percent_of_fresh_data(name):
    m = make_method(name)
    m.fit(*linear_data(4000, 0))
    assert m.has_uncertainty
    c, sd = cover(m, *linear_data(6000, 1))
    assert np.all((c > 0.935) & (c < 0.965)), c
    np.testing.assert_allclose(sd, SIGMA, rtol=0.08)
    # one state: the same numbers as in a batch; the mean is predict's
    S, _ = linear_data(3, 2)
    mean1, cov1 = m.predict_dist(S[0])
    meanb, covb = m.predict_dist(S)
    np.testing.assert_allclose(mean1, meanb[0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(cov1, covb[0], rtol=1e-10)
    np.testing.assert_allclose(meanb, m.predict(S), rtol=1e-12, atol=1e-15)
    assert cov1.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov1) > 0)


def test_least_squares_variance_grows_away_from_the_data():
    m = make_method('poly3')
    m.fit(*linear_data(3000, 0, lo=-0.5, hi=0.5))
    _, cov_in = m.predict_dist(np.array([0.1, 0.1, 0.1, 0.1]))
    _, cov_out = m.predict_dist(np.array([1.5, 1.5, 1.5, 1.5]) * m.scaler.scale)
    # the textbook ratio sigma^2 (1 + phi' P phi) out / in is 3.26 here; the bootstrap's estimate
    # of it is a sample of N_BOOT fits (2.99-3.56 per DOF at seed 0)
    assert np.all(np.diag(cov_out) > 2.5 * np.diag(cov_in))


def test_online_least_squares_and_rls_have_covariance():
    S, Sn = linear_data(2000, 3)
    for name in ('poly3', 'rls'):
        m = make_method(name)
        for s, sn in zip(S, Sn):
            m.observe(s, sn)
        m.update()
        c, _ = cover(m, *linear_data(4000, 4))
        assert np.all((c > 0.92) & (c < 0.975)), (name, c)


def test_persistence_covariance_is_that_of_the_increments():
    S, Sn = linear_data(2000, 5)
    m = make_method('persistence')
    m.fit(S, Sn)
    d = Sn[:, :3] - S[:, :3]
    mean, cov = m.predict_dist(S[:4])
    np.testing.assert_allclose(cov[0], d.T @ d / len(d))
    np.testing.assert_array_equal(mean, S[:4, :3])


def test_method_without_uncertainty_says_so():
    m = make_method('per-ddpg')
    assert not m.has_uncertainty
    with pytest.raises(MethodError, match='no predictive distribution'):
        m.predict_dist(np.zeros(4))


@pytest.fixture(scope='module')
def mlp_ensemble():
    S, Sn = linear_data(3000, 6)
    e = Ensemble('mlp', k=3, max_steps=600, width=32, seed=1)
    e.fit(S, Sn)
    return e


def test_ensemble_mean_spread_and_noise(mlp_ensemble):
    e = mlp_ensemble
    S, Sn = linear_data(4000, 7)
    Z = e.member_predictions(S)
    assert Z.shape == (3, 4000, 3)
    loop = np.stack([m.predict(S) for m in e.members])
    np.testing.assert_allclose(Z, loop, rtol=1e-9, atol=1e-12)  # the stacked forward pass
    mean, cov = e.predict_dist(S)
    # the point prediction is the center's (a model of all the transitions), the spread the
    # resampled members' about their own mean
    assert e.center is not None and e.center.seed not in [m.seed for m in e.members]
    np.testing.assert_allclose(mean, e.center.predict(S), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(e.predict(S), mean, rtol=1e-12, atol=1e-15)
    zbar = loop.mean(axis=0)
    spread = np.einsum('kni,knj->nij', Z - zbar, Z - zbar) / 2
    np.testing.assert_allclose(cov, spread + e.noise_cov, rtol=1e-9, atol=1e-15)
    m1, c1 = e.predict_dist(S[0])  # the single-state fast path
    np.testing.assert_allclose(m1, mean[0], rtol=1e-12)
    np.testing.assert_allclose(c1, cov[0], rtol=1e-9, atol=1e-15)
    c, _ = cover(e, S, Sn)
    assert np.all((c > 0.88) & (c < 0.995)), c
    # out of the training range the members disagree: the epistemic spread grows
    _, cov_far = e.predict_dist(np.full(4, 3.0))
    _, cov_near = e.predict_dist(np.full(4, 0.2))
    assert np.trace(cov_far - e.noise_cov) > 10 * np.trace(cov_near - e.noise_cov)


def test_ensemble_members_differ_by_seed_and_resample(mlp_ensemble):
    seeds = [m.seed for m in mlp_ensemble.members]
    assert seeds[0] == 1 and len(set(seeds)) == 3
    assert build('poly3').name == 'poly3' and not isinstance(build('poly3'), Ensemble)
    assert isinstance(build('mlp', params={'max_steps': 5}), Ensemble) and build('mlp').k == 5
    assert not isinstance(build('mlp', ensemble=0), Ensemble)
    with pytest.raises(MethodError):
        Ensemble('mlp', k=0)


def test_ensemble_saves_and_loads(tmp_path, mlp_ensemble):
    e = mlp_ensemble
    e.var_scale = np.array([1.5, 0.8, 2.0])
    try:
        save_model(tmp_path / 'ens', e, {'dt': 0.1})
        m, meta = load_model(tmp_path / 'ens')
    finally:
        e.var_scale = None
    assert isinstance(m, Ensemble) and m.k == 3 and meta['method'] == 'mlp'
    assert meta['uncertainty']['available'] and meta['uncertainty']['calibration']['scale'] == [
        1.5,
        0.8,
        2.0,
    ]
    S, _ = linear_data(50, 8)
    e.var_scale = np.array([1.5, 0.8, 2.0])
    try:
        for a, b in zip(m.predict_dist(S), e.predict_dist(S)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    finally:
        e.var_scale = None
    text = (tmp_path / 'ens' / 'metadata.json').read_text()
    assert 'member2.' in text and json.loads(text)['config']['ensemble']['k'] == 3


@pytest.mark.parametrize('activation', ['relu', 'tanh'])
def test_ensemble_of_per_ddpg_stacked_equals_its_members(activation):
    S, Sn = linear_data(1500, 9)
    e = Ensemble(
        'per-ddpg',
        k=2,
        seed=3,
        learning_starts=64,
        batch_size=64,
        actor_activation=activation,
        max_epochs=10,  # ~200 updates a member: the cap ends the fit, not the (loaded) clock
    )
    e.fit(S, Sn, budget_s=60.0)  # equality of two ways to evaluate, not skill
    Z = e.member_predictions(S[:100])
    assert e._stack is not None and e._stack.act.__name__ == f'_{activation}'  # the stacked path
    assert e._stack.base is not None  # the members' least-squares bases (base_terms default)
    loop = np.stack([m.predict(S[:100]) for m in e.members])
    np.testing.assert_allclose(Z, loop, rtol=1e-9, atol=1e-12)
    one = np.stack([m.predict(S[7]) for m in e.members])  # a single state: the scalar path
    np.testing.assert_allclose(e.member_predictions(S[7:8])[:, 0], one, rtol=1e-9, atol=1e-12)
    # one state: the fused pass (_OneState), the members' hidden layers in float32, the center's
    # in float64: the mean is the center's prediction, the covariance the batch path's
    for x in (S[0], S[11], np.array([3.0, -2.0, 1.5, 0.9])):  # the last far out of the data
        m1, c1 = e.predict_dist(x)
        mb, cb = e.predict_dist(x[None])
        np.testing.assert_allclose(m1, mb[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(m1, e.predict(x), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(c1, cb[0], rtol=1e-4, atol=1e-15)
    assert e._one is not None
    e.var_scale = np.array([4.0, 1.0, 0.25])  # a new scale is folded in again
    c4 = e.predict_dist(S[0])[1]
    e.var_scale = None
    d = np.array([2.0, 1.0, 0.5])
    np.testing.assert_allclose(c4, e.predict_dist(S[0])[1] * np.outer(d, d), rtol=1e-12)


def test_old_model_directory_loads_without_uncertainty(tmp_path):
    m = make_method('poly3')
    m.fit(*linear_data(500, 10))
    m.C = None  # a model saved before the residual sums were kept
    save_model(tmp_path / 'old', m, {'dt': 0.1})
    meta_p = tmp_path / 'old' / 'metadata.json'
    meta = json.loads(meta_p.read_text())
    del meta['uncertainty']
    meta_p.write_text(json.dumps(meta))
    m2, _ = load_model(tmp_path / 'old')
    assert not m2.has_uncertainty
    np.testing.assert_array_equal(m2.predict(np.ones(4)), m.predict(np.ones(4)))
    with pytest.raises(MethodError):
        m2.predict_dist(np.ones(4))


def test_variance_scale_recovers_a_wrong_spread():
    m = make_method('arx')
    m.fit(*linear_data(3000, 11))
    S, Sn = linear_data(3000, 12)
    m._sigma = None
    m._ls_parts()
    m._sigma = m._sigma / 4.0  # a model that claims half the true std
    rec = fit_variance_scale(m, S, Sn[:, :3])
    np.testing.assert_allclose(rec['scale'], 4.0, rtol=0.12)
    assert all(c < 0.75 for c in rec['raw_coverage'])
    m.var_scale = np.asarray(rec['scale'])
    c, _ = cover(m, *linear_data(4000, 13))
    assert np.all((c > 0.93) & (c < 0.97)), c
    # too wide a spread: the two-sided scale narrows it, the default (widen only) keeps it
    m._sigma = m._sigma * 16.0  # now twice the true std (_sigma holds variances)
    m.var_scale = None
    two = fit_variance_scale(m, S, Sn[:, :3], widen_only=False)
    np.testing.assert_allclose(two['scale'], 0.25, rtol=0.12)
    wide = fit_variance_scale(m, S, Sn[:, :3])
    assert wide['widen_only'] and wide['scale'] == [1.0, 1.0, 1.0]
    np.testing.assert_allclose(wide['conformal_scale'], two['scale'])
    assert all(c > 0.99 for c in wide['raw_coverage'])


def test_conformal_quantile():
    a = np.arange(1, 20, dtype=float)  # n = 19: the ceil(20 * 0.95) = 19th smallest
    assert conformal_quantile(a, 0.95) == 19.0
    assert conformal_quantile(a[:5], 0.95) == float('inf')


def test_online_trackers():
    rng = np.random.default_rng(0)
    rc = ResidualCovariance(n=500, min_count=30)
    cw = CoverageWindow(size=1000)
    for _ in range(3000):
        e = SIGMA * rng.standard_normal(3)
        cov = rc.cov()
        if cov is not None:
            cw.add(e, np.zeros(3), np.diag(cov))
        rc.add(e)
    np.testing.assert_allclose(np.sqrt(np.diag(rc.cov())), SIGMA, rtol=0.15)
    s = cw.summary()
    assert s['n'] == 1000 and 0.92 < s['coverage_95_mean'] < 0.975


def _trajectory(n=1500, seed=0):
    """Simulate a time series of the linear system with a random rudder, as a Trajectory."""
    rng = np.random.default_rng(seed)
    X = np.zeros((n, 4))
    X[:, 3] = np.repeat(rng.uniform(-1, 1, n // 50 + 1), 50)[:n]
    for k in range(n - 1):
        X[k + 1, :3] = A @ X[k] + SIGMA * rng.standard_normal(3)
    t = np.arange(n) * 0.1
    psi = np.cumsum(X[:, 2]) * 0.1
    return Trajectory(
        t,
        X[:, 0] + 5.0,
        X[:, 1],
        X[:, 2],
        psi,
        np.cumsum(np.cos(psi)),
        np.cumsum(np.sin(psi)),
        X[:, 3],
        source='synthetic',
    )


def test_ensemble_split_of_the_std_into_noise_and_spread(mlp_ensemble):
    from ship_ident.uncertainty_eval import ensemble_split

    e = mlp_ensemble
    e.var_scale = np.array([1.5, 1.0, 2.0])
    try:
        near = np.full((50, 4), 0.2)
        far = np.full((50, 4), 3.0)
        _, c_near = e.predict_dist(near)
        _, c_far = e.predict_dist(far)
        scale = np.ones(3)
        a, b = ensemble_split(e, c_near, scale), ensemble_split(e, c_far, scale)
        noise = np.sqrt(np.diag(e.noise_cov) * e.var_scale)
        for d, key in enumerate('uvr'):
            # the calibrated noise part, the same for every state; the spread what is left of the
            # variance, and it grows away from the training data
            assert a['mean_noise_std'][key] == pytest.approx(noise[d])
            assert b['mean_noise_std'][key] == pytest.approx(noise[d])
            assert a['mean_noise_std'][key] ** 2 + a['mean_epistemic_std'][key] ** 2 == (
                pytest.approx(c_near[0, d, d], rel=1e-9)
            )
        assert b['mean_epistemic_std']['mean'] > 3 * a['mean_epistemic_std']['mean']
    finally:
        e.var_scale = None


def test_free_run_band_covers_a_correct_model():
    from ship_ident.data import transitions
    from ship_ident.uncertainty_eval import free_run_summary, sample_free_run, uncertainty_summary

    # the exact structure: x(t+1) = A x(t) around u = 5, i.e. arx on the shifted state
    train = _trajectory(3000, 1)
    m = make_method('arx')
    m.fit(*transitions([train]))
    test = _trajectory(600, 2)
    runs = sample_free_run(m, test, 0.0, n_samples=60, seed=0)
    assert runs['u'].shape == (60, 600) and runs['n_diverged'] == 0
    fr = free_run_summary(m, [test], 0.0, n_samples=100)
    assert 0.85 <= fr['coverage_95']['mean'] <= 1.0, fr
    u = uncertainty_summary(m, [test], 0.0, n_samples=40)
    assert u['available'] and 0.93 < u['one_step']['coverage_95']['mean'] < 0.97
    assert 'mean_epistemic_std' not in u['one_step']  # an ensemble's split only
    assert set(u['one_step']['reliability']) == {'0.5', '0.8', '0.9', '0.95', '0.99'}
    assert (
        u['one_step']['nll'] is not None and u['free_run']['coverage_95']['position'] is not None
    )


def test_horizon_band_coverage_of_a_correct_model():
    from ship_ident.data import transitions
    from ship_ident.uncertainty_eval import horizon_summary

    m = make_method('arx')
    m.fit(*transitions([_trajectory(3000, 3)]))
    h = horizon_summary(m, [_trajectory(800, 4)], (1, 10, 40), n_samples=100, max_starts=100)
    assert set(h) == {'1', '10', '40'}
    for k in h:
        assert h[k]['n_starts'] == 100
        assert 0.88 <= h[k]['coverage_95']['mean'] <= 1.0, (k, h[k])


def test_noise_root_of_non_finite_covariances_is_zero_not_an_error():
    """
    Check that a non-finite sampled covariance gets a zero noise root, not an error.

    A sampled rollout whose covariance overflowed (it left the model's range) must not make the
    evaluation fail (numpy's eigh raises on NaN/inf).
    """
    from ship_ident.uncertainty_eval import _noise_chol

    cov = np.stack([np.eye(3) * 4.0, np.full((3, 3), np.nan), np.eye(3) * np.inf])
    L = _noise_chol(cov)
    assert np.allclose(L[0] @ L[0].T, cov[0]) and np.all(L[1:] == 0.0)


def test_rollout_scale_keeps_a_correct_band_and_widens_a_biased_one():
    """
    Check the multi-step recalibration (``fit_rollout_scale``) on synthetic data.

    A correct model's free-run band already covers about 95 %: its factors stay near 1. A model
    whose rudder gain is wrong is calibrated one step ahead (its one-step error is mostly the
    noise) but its free-run band is far too narrow (15 % coverage); the factors fitted on one
    held-out run widen it so that a run it never saw is covered about 80 % of the time.
    """
    from ship_ident.data import transitions
    from ship_ident.learning.uncertainty import calibrate
    from ship_ident.uncertainty_eval import fit_rollout_scale, free_run_summary

    m = make_method('arx')
    m.fit(*transitions([_trajectory(3000, 5)]))
    rec = fit_rollout_scale(m, [_trajectory(600, 6)], n_samples=60)
    assert rec['rollout_n_steps'] == 599
    assert np.all(np.asarray(rec['rollout_scale']) <= 1.6), rec
    global A
    a_true = A
    try:
        A = a_true.copy()
        A[:, 3] *= 0.6  # the model learns a rudder 40 % weaker than the one of the test runs
        biased = make_method('arx')
        biased.fit(*transitions([_trajectory(3000, 7)]))
    finally:
        A = a_true
    held, fresh = _trajectory(900, 8), _trajectory(900, 9)
    rec = calibrate(biased, [held])
    assert 'rollout_rho' not in rec and biased.rollout_rho is None  # analytic: white draws
    c = np.asarray(rec['rollout_scale'])
    np.testing.assert_array_equal(biased.rollout_scale, c)
    assert np.all(c >= 1.0) and np.max(c) > 1.5, rec
    assert min(rec['rollout_coverage']) >= 0.93, rec
    for raw_d, fin_d in zip(rec['rollout_raw_coverage'], rec['rollout_coverage']):
        assert raw_d >= 0.95 or fin_d >= 0.95, rec  # a DOF that needed a factor got enough
    widened = free_run_summary(biased, [fresh], n_samples=60)['coverage_95']['mean']
    biased.rollout_scale = None
    raw = free_run_summary(biased, [fresh], n_samples=60)['coverage_95']['mean']
    assert raw < 0.3 and widened >= 0.75, (raw, widened, rec)


def test_rollout_scale_search_keeps_every_dof_covered_when_they_are_coupled():
    """
    ``search_rollout_scale`` on a coverage whose DOFs depend on each other's factors.

    v's and r's coverage grow with both factors (as wider draws of v spread the runs' r). A
    bisection of each DOF on its own keeps factors that covered only beside the other's wider
    one (on this coverage it returned [1, 1.001, 10], r covered 0.52); the search must return
    factors at which every DOF that needed one covers, leave a covered DOF at 1, and stop at
    ``max_scale`` when nothing reaches the level.
    """
    from ship_ident.uncertainty_eval import search_rollout_scale

    calls = []

    def cover(c):
        calls.append(np.array(c, dtype=float))
        lc = np.log(np.asarray(c, dtype=float))
        v = 0.60 + 0.10 * lc[1] + 0.30 * lc[2]
        r = 0.40 + 0.40 * lc[1] + 0.05 * lc[2]
        return np.clip(np.array([0.99, v, r]), 0.0, 1.0)

    raw = cover(np.ones(3))
    c, cov = search_rollout_scale(cover, raw, 0.95, 100.0, 12)
    assert c[0] == 1.0 and np.all(c >= 1.0)
    np.testing.assert_array_equal(cov, cover(c))
    assert np.all(cov[1:] >= 0.95), (c, cov)
    # not wider than it needs: 5 % less of the last DOF's factor no longer covers
    assert np.any(cover(c * np.array([1.0, 1.0, 0.95]))[1:] < 0.95)
    assert all(np.all(k >= 1.0) and np.all(k <= 100.0) for k in calls)
    # coupled indeed: v's factor alone covers r
    assert cover(np.array([1.0, np.exp(0.55 / 0.40), 1.0]))[2] >= 0.95
    # nothing reaches the level: max_scale, said by its coverage
    c, cov = search_rollout_scale(lambda c: np.array([0.99, 0.5, 0.5]), raw, 0.95, 100.0, 12)
    np.testing.assert_array_equal(c, [1.0, 100.0, 100.0])
    assert np.all(cov[1:] < 0.95)
    # nothing needs a factor
    c, cov = search_rollout_scale(cover, np.array([0.96, 0.97, 0.99]), 0.95, 100.0, 12)
    np.testing.assert_array_equal(c, np.ones(3))


def test_noise_draws_of_a_run_are_ar1_with_the_one_step_variance(mlp_ensemble):
    """An ensemble run's standard-normal draws: unit variance, lag-1 autocorrelation rho."""
    from ship_ident.uncertainty_eval import _Draws

    rho = np.array([0.0, 0.6, 0.95])
    d = _Draws(mlp_ensemble, 399, np.random.default_rng(0), rollout_rho=rho)
    assert d.J == 399
    E = np.stack([d._noise(399) for _ in range(400)])  # (steps, runs, 3)
    np.testing.assert_allclose(E.var(axis=(0, 1)), 1.0, rtol=0.08)
    lag1 = [np.mean(E[1:, :, i] * E[:-1, :, i]) / np.mean(E[:, :, i] ** 2) for i in range(3)]
    np.testing.assert_allclose(lag1, rho, atol=0.03)
    d.reset()
    assert abs(np.mean(d._noise(399)[:, 2] * E[-1, :, 2])) < 0.15  # a new run does not follow
    # an analytic method draws its whole covariance: white (fit_noise_persistence)
    m = make_method('arx')
    m.fit(*linear_data(2000, 0))
    np.testing.assert_array_equal(_Draws(m, 50, np.random.default_rng(0), rollout_rho=rho).rho, 0)


def test_ensemble_noise_persistence_widens_the_band_of_a_persistent_error():
    """
    Check the held-out noise persistence of an ensemble (``calibrate``, ensembles only).

    Its members learn a rudder 40 % weaker than the real one: the one-step error persists while
    the rudder is held. The held-out errors give ρ > 0.5, and the AR(1) noise draws cover more of
    runs never seen than white draws with the same calibration.
    """
    from ship_ident.data import transitions
    from ship_ident.learning.uncertainty import calibrate
    from ship_ident.uncertainty_eval import free_run_summary

    global A
    a_true = A
    try:
        A = a_true.copy()
        A[:, 3] *= 0.6
        e = Ensemble('mlp', k=3, max_steps=600, width=32, seed=2)
        e.fit(*transitions([_trajectory(3000, 7)]))
    finally:
        A = a_true
    rec = calibrate(e, [_trajectory(900, 8)])
    rho = np.asarray(rec['rollout_rho'])
    np.testing.assert_array_equal(e.rollout_rho, rho)
    assert np.max(rho) > 0.5 and np.all((rho >= 0.0) & (rho < 1.0)), rec
    fresh = [_trajectory(900, s) for s in (9, 11)]

    def band(persistence):
        e.rollout_rho = persistence
        return np.mean(
            [free_run_summary(e, [f], n_samples=60)['coverage_95']['mean'] for f in fresh]
        )

    persistent, white = band(rho), band(None)
    assert persistent > white + 0.05, (persistent, white, rec)


@pytest.mark.parametrize(
    'rho', [[0.0, 0.5, 1.0], [0.0, -0.1, 0.5], [0.1, float('nan'), 0.2], ['a', 'b', 'c'], {}]
)
def test_bad_rollout_rho_is_refused(rho):
    from ship_ident.learning.uncertainty import apply_uncertainty_state

    m = make_method('arx')
    with pytest.raises(MethodError, match='rollout rho'):
        apply_uncertainty_state(m, {'calibration': {'scale': [1, 1, 1], 'rollout_rho': rho}})
    apply_uncertainty_state(m, {'calibration': {'scale': [1, 1, 1]}})
    assert m.rollout_rho is None  # a record from before the persistence: white draws


def test_position_band_of_diverged_runs_is_outside_not_an_error():
    from ship_ident.uncertainty_eval import _position_m2

    rng = np.random.default_rng(0)
    P = rng.standard_normal((20, 3, 2))
    P[:, 1] *= 1e300  # overflows in the covariance
    P[3, 2] = np.inf
    m2, C = _position_m2(P, np.zeros((3, 2)))
    assert np.isfinite(m2[0]) and m2[0] < 10.0 and np.all(np.isinf(m2[1:]))
    assert np.all(np.isfinite(C[0]))
