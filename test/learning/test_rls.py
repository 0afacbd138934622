"""
Recursive least squares (method ``rls``).

Recursive least squares (method ``rls``): recovery of a known polynomial system, exact rescaling,
persistence, and the Mariner zigzag stream target (window skill ~0.99 within 60 s of data).
"""

import numpy as np
import pytest

from ship_ident.learning.base import MethodError, make_method, method_names
from ship_ident.learning.rls import N_FEATURES, RLS, poly3_features

SCALE = np.array([8.0, 0.5, 0.01, 0.35])  # typical Mariner magnitudes (m/s, m/s, rad/s, rad)


def _system(seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(N_FEATURES, 3)) * 0.01

    def f(S):
        return S[:, :3] + (poly3_features(S / SCALE) @ theta) * SCALE[:3]

    return f


def test_registered_and_features_match_poly3():
    assert 'rls' in method_names()
    from ship_ident.learning.baselines import poly_features

    x = np.random.default_rng(1).uniform(-1, 1, size=(20, 4))
    a, b = poly3_features(x), poly_features(x, 3)
    assert a.shape == b.shape == (20, 35)
    # the same monomials (up to column order): match each column of one to a column of the other
    for j in range(35):
        assert np.min(np.max(np.abs(b - a[:, [j]]), axis=0)) < 1e-12


def test_recovers_a_known_polynomial_system():
    f = _system()
    rng = np.random.default_rng(2)
    S = rng.uniform(-1, 1, size=(1500, 4)) * SCALE
    Sn = np.concatenate([f(S), S[:, 3:]], axis=1)
    m = make_method('rls', forgetting=1.0)
    for s, sn in zip(S, Sn):
        m.observe(s, sn)
    T = rng.uniform(-1, 1, size=(300, 4)) * SCALE
    err = np.abs(m.predict(T) - f(T)) / SCALE[:3]
    assert err.max() < 3e-5  # of the scale; the increments themselves are ~1e-2 of it


def test_scale_growth_is_exact():
    """
    Rescale exactly when the data grow.

    Data that grow after the first scale fit: rescaled estimate == one fitted with the final scale.
    """
    f = _system(3)
    rng = np.random.default_rng(4)
    small = rng.uniform(-0.1, 0.1, size=(100, 4)) * SCALE
    large = rng.uniform(-1, 1, size=(400, 4)) * SCALE
    S = np.concatenate([small, large])
    Sn = np.concatenate([f(S), S[:, 3:]], axis=1)
    m = RLS(forgetting=1.0, min_samples=50)
    for s, sn in zip(S, Sn):
        m.observe(s, sn)
    assert m.n_rescales >= 1
    T = rng.uniform(-1, 1, size=(200, 4)) * SCALE
    assert np.max(np.abs(m.predict(T) - f(T)) / SCALE[:3]) < 1e-5


def test_not_ready_before_min_samples_and_bad_input():
    m = RLS(min_samples=5)
    for _ in range(4):
        m.observe(np.array([5.0, 0.1, 0.01, 0.1]), np.array([5.0, 0.1, 0.01, 0.1]))
    assert not m.ready
    with pytest.raises(MethodError):
        m.predict(np.zeros(4))
    with pytest.raises(MethodError):
        m.observe(np.array([np.nan, 0, 0, 0]), np.zeros(4))
    with pytest.raises(MethodError):
        RLS(forgetting=0.5)
    with pytest.raises(MethodError):
        RLS(no_such=1)


def test_state_round_trip_and_refusals():
    f = _system(5)
    S = np.random.default_rng(6).uniform(-1, 1, size=(300, 4)) * SCALE
    Sn = np.concatenate([f(S), S[:, 3:]], axis=1)
    m = RLS()
    m.fit(S, Sn)
    cfg, tensors = m.get_state()
    m2 = RLS.from_state(cfg, tensors)
    np.testing.assert_array_equal(m2.predict(S[:50]), m.predict(S[:50]))
    # learning goes on identically after the round trip
    for s, sn in zip(S[:20], Sn[:20]):
        m.observe(s, sn)
        m2.observe(s, sn)
    np.testing.assert_allclose(m2.theta, m.theta, rtol=0, atol=1e-12)
    with pytest.raises(MethodError):
        RLS.from_state(cfg, {'theta': tensors['theta'][:5], 'P': tensors['P']})
    with pytest.raises(MethodError):
        RLS.from_state(cfg, {'theta': tensors['theta']})
    with pytest.raises(MethodError):
        RLS.from_state({**cfg, 'method': 'poly3'}, tensors)
    bad = dict(tensors, P=np.full_like(tensors['P'], np.nan))
    with pytest.raises(MethodError):
        RLS.from_state(cfg, bad)


def test_mariner_zigzag_stream_window_skill_within_60_s():
    """
    Reach a window skill of about 0.99 on the Mariner zigzag stream within 60 s.

    On the Mariner 20/20 zigzag stream (10 Hz) RLS reaches a window skill of about 0.99
    against persistence within 60 s of data. Measured here over the window of the last 20 s.
    """
    from ship_ident.maneuvers import simulate
    from ship_ident.online import OnlineConfig, OnlineIdentifier

    tr = simulate('mariner', 'zigzag', 20.0, rate_hz=10.0, duration_s=120.0)
    ident = OnlineIdentifier(
        OnlineConfig(dt=0.1, warmup_samples=50, method='rls', agent='', diagnostics_window=200)
    )
    skill = {}
    for i in range(len(tr)):
        ident.on_rudder(tr.delta[i])
        ident.on_state(tr.t[i] + 1.0, tr.u[i], tr.v[i], tr.r[i])  # stamps > 0
        if i in (300, 600, 900, 1200):
            skill[i // 10] = ident.window_metrics()['rls']['skill']
    print(
        'rls window skill at 30/60/90/120 s of data:', {k: round(v, 4) for k, v in skill.items()}
    )
    assert skill[60] >= 0.985
    assert min(skill.values()) >= 0.95


def _narrow_speed_stream(n=3000, seed=0):
    """Return a zigzag-like stream whose speed stays within 2 % (white noise on the increments)."""
    rng = np.random.default_rng(seed)
    S = np.zeros((n + 1, 4))
    S[0, 0] = 1.0
    for t in range(n):
        u, v, r, _ = S[t]
        d = 0.3 * np.sign(np.sin(2 * np.pi * t / 400.0))
        S[t, 3] = d
        S[t + 1, :3] = [
            u + 0.02 * (1.0 - u) - 0.05 * r * r + 1e-4 * rng.standard_normal(),
            v + 0.05 * (-v + 0.3 * r) + 1e-4 * rng.standard_normal(),
            r + 0.05 * (-r + 0.2 * d) + 1e-4 * rng.standard_normal(),
        ]
    S[n, 3] = S[n - 1, 3]
    return S[:-1], S[1:]


def test_offline_covariance_keeps_the_prior_part_outside_the_training_range(monkeypatch):
    # RLS's estimate is the posterior mean under its prior P0; the block bootstrap sees only its
    # sampling spread. Outside the training range (a faster ship than the cubic saw: the speed
    # terms are then held near the prior's mean by every resample alike) the parameter variance
    # must still be the posterior's, as the online formula sigma^2 phi' P phi has it; inside it,
    # the prior's part is negligible
    import ship_ident.learning.rls as rls_mod

    S, S_next = _narrow_speed_stream()
    m = make_method('rls', seed=0)
    m.fit(S, S_next)
    sc = m.scaler.scale
    w = m.forgetting ** np.arange(S.shape[0] - 1, -1, -1, dtype=float)
    Phi = poly3_features(S / sc)
    post = np.linalg.inv((Phi * w[:, None]).T @ Phi + np.eye(N_FEATURES) / m.p0)
    sig2 = np.diag(m.noise_covariance())
    inside = S[::50]
    outside = inside.copy()
    outside[:, 0] *= 1.25  # 25 % faster than any training state

    def param_var(model, X):
        phi = poly3_features(X / sc)
        return np.einsum('ni,dij,nj->nd', phi, model.boot_cov, phi)

    def posterior_var(X):
        phi = poly3_features(X / sc)
        return np.einsum('ni,ij,nj->n', phi, post, phi)[:, None] * sig2[None]

    ratio_out = np.median(param_var(m, outside) / posterior_var(outside), axis=0)
    assert np.all(ratio_out > 0.5) and np.all(ratio_out < 3.0), ratio_out
    # without the prior's part the bootstrap alone is too sure there (about half) ...
    monkeypatch.setattr(rls_mod, 'prior_bias_covariance', lambda A, lam, s2: 0.0)
    boot_only = make_method('rls', seed=0)
    boot_only.fit(S, S_next)
    ratio_boot = np.median(param_var(boot_only, outside) / posterior_var(outside), axis=0)
    assert np.all(ratio_boot < 0.45), ratio_boot
    widened_out = np.median(param_var(m, outside) / param_var(boot_only, outside), axis=0)
    # ... while inside the training range the prior's part adds less
    widened_in = np.median(param_var(m, inside) / param_var(boot_only, inside), axis=0)
    assert np.all(widened_out > 1.7) and np.all(widened_in < 1.5), (widened_out, widened_in)


def test_prior_bias_covariance_limits():
    from ship_ident.learning.rls import prior_bias_covariance

    # no data: the prior itself, sigma^2 p0 I; well-determined directions: ~ lam / a^2
    B = prior_bias_covariance(np.zeros((3, 3)), 1e-4, np.array([2.0, 1.0, 0.5]))
    np.testing.assert_allclose(B[0], 2.0e4 * np.eye(3))
    np.testing.assert_allclose(B[2], 0.5e4 * np.eye(3))
    B = prior_bias_covariance(1e3 * np.eye(2), 1e-4, np.ones(3))
    np.testing.assert_allclose(B[1], 1e-4 / (1e3 + 1e-4) ** 2 * np.eye(2))
