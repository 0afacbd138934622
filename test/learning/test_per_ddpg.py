"""The PER-DDPG agent: configuration, MDP, improved target, learning, online API, persistence."""

import copy
import dataclasses
import json

import numpy as np
import pytest
import torch

from ship_ident.learning.base import MethodError, make_method, method_class, method_names
from ship_ident.learning.per_ddpg import FAITHFUL, OURS, PerDdpg


def linear_system(n=2000, seed=0):
    """
    Return a small ship-like linear system with a held random rudder.

    (S, S_next), shape (n-1, 4).
    """
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 4))
    x[0, 0] = 5.0
    d = 0.0
    for k in range(n - 1):
        if k % 60 == 0:
            d = rng.uniform(-0.3, 0.3)
        u, v, r, _ = x[k]
        x[k, 3] = d
        x[k + 1, :3] = [
            u - 0.01 * (u - 5.0) - 0.05 * d * d,
            0.95 * v + 0.02 * r + 0.03 * d,
            0.9 * r + 0.01 * v + 0.05 * d,
        ]
    x[-1, 3] = d
    return x[:-1], x[1:]


def rmse_norm(pred, target, scale):
    return float(np.sqrt(np.mean(((pred - target) / scale) ** 2, axis=0)).mean())


def test_registered_names():
    names = method_names()
    for n in ('per-ddpg', 'per-ddpg-faithful', 'ddpg'):
        assert n in names
    assert method_class('ddpg').defaults.per is False
    assert method_class('per-ddpg').defaults.per is True


def test_faithful_configuration_matches_the_paper():
    m = make_method('per-ddpg-faithful')
    hp = m.hp
    # Zhu et al. 2023, section 3.3
    assert (hp.hidden, hp.buffer_size, hp.batch_size, hp.tau) == (128, 1000, 128, 0.005)
    assert hp.actor_head == 'sigmoid_tanh' and hp.parameterisation == 'absolute'
    assert hp.interaction == 'episodes' and hp.fresh_actions is False
    # Lillicrap et al. 2015
    assert (hp.lr_actor, hp.lr_critic, hp.exploration, hp.ou_theta, hp.noise_sigma) == (
        1e-4,
        1e-3,
        'ou',
        0.15,
        0.2,
    )
    assert hp.lr_schedule == 'constant' and hp.noise_final_fraction == 1.0
    # Schaul et al. 2016, proportional variant
    assert hp.per and (hp.per_alpha, hp.per_beta0) == (0.6, 0.4)
    assert m.buffer is None
    # improved DDPG = the same without PER
    assert make_method('per-ddpg-faithful', per=False).hp.per is False
    ours = make_method('per-ddpg').hp
    assert (
        ours.parameterisation == 'scaled_residual'
        and ours.buffer_size == 1_000_000
        and ours.fresh_actions
    )


def test_reward_sign():
    g = np.array([0.1, -0.2, 0.3])
    assert PerDdpg.reward(g, g) == 0.0
    assert PerDdpg.reward(g + [0.1, 0.0, -0.2], g) == pytest.approx(-0.3)
    rng = np.random.default_rng(0)
    assert np.all(PerDdpg.reward(rng.normal(size=(100, 3)), rng.normal(size=(100, 3))) < 0)


def test_scaled_residual_codes_and_reward_units():
    S, Sn = linear_system(400)
    m = make_method('per-ddpg', seed=0, base_terms='none')
    m._fit_normalisation(S, Sn, online=False)
    s_n, sn_n = m.scaler.transform(S), m.scaler.transform(Sn[:, :3])
    g = m._target_code(s_n, sn_n)
    # sigma_delta is the RMS one-step change, so the target code has unit RMS per DOF
    assert np.allclose(np.sqrt(np.mean(g**2, axis=0)), 1.0)
    assert np.allclose(m._decode(s_n, g), sn_n)
    # reward of persistence (code 0) = -sum |s' - s| / sigma_delta
    assert np.allclose(
        m.reward(np.zeros_like(g), g), -np.sum(np.abs(sn_n - s_n[:, :3]) / m.sigma_delta, axis=1)
    )
    f = make_method('per-ddpg-faithful')
    f._fit_normalisation(S, Sn, online=False)
    assert np.allclose(f._target_code(s_n, sn_n), sn_n)  # absolute: the action is the next state


def _agent_with_buffer(name='per-ddpg-faithful', **hp):
    S, Sn = linear_system(600)
    m = make_method(name, seed=3, **hp)
    m._fit_normalisation(S, Sn, online=False)
    m._make_buffer()
    s_n = m.scaler.transform(S)
    g = m._target_code(s_n, m.scaler.transform(Sn[:, :3]))
    for i in range(300):
        m._store(s_n[i], g[i])
    return m


def test_improved_target_is_the_reward_without_bootstrapping():
    m = _agent_with_buffer()
    m2 = copy.deepcopy(m)
    # garbage in the target networks must not matter: y = r (Eq. 11)
    with torch.no_grad():
        for p in list(m2.target_critic.parameters()) + list(m2.target_actor.parameters()):
            p.fill_(1e3)
    rng = copy.deepcopy(m.rng)
    idx, w = copy.deepcopy(m.buffer).sample(m.hp.batch_size, rng)
    s = torch.as_tensor(m.buffer.data['s'][idx], dtype=torch.float32)
    a = torch.as_tensor(m.buffer.data['a'][idx], dtype=torch.float32)
    r = m.buffer.data['r'][idx, 0]
    # the stored reward is Eq. 8 of the stored action (normalised units)
    assert np.allclose(r, PerDdpg.reward(m.buffer.data['a'][idx], m.buffer.data['g'][idx]))
    with torch.no_grad():
        q = m.critic(s, a).numpy().astype(float)
    expected = float(np.mean(w * (r - q) ** 2))  # Eq. 17 with y = r
    loss, _ = m._learn()
    loss2, _ = m2._learn()
    assert loss == pytest.approx(expected, rel=1e-5)
    assert loss2 == loss
    for p, p2 in zip(m.critic.parameters(), m2.critic.parameters()):
        assert torch.equal(p, p2)
    # new priorities are |TD error| (+ eps) ** alpha of the updated slots
    td = np.abs(r - q)
    got = m.buffer.priorities()[idx]
    last = {int(i): k for k, i in enumerate(idx)}  # duplicates: the last write wins
    for i, k in last.items():
        assert m.buffer.priorities()[i] == pytest.approx(
            (td[k] + m.hp.per_eps) ** m.hp.per_alpha, rel=1e-4
        )
    assert got.shape == idx.shape


def test_fresh_actions_recompute_the_reward():
    m = _agent_with_buffer('per-ddpg')
    loss, mean_r = m._learn()
    assert mean_r < 0 and np.isfinite(loss)
    assert np.all(m.buffer.data['r'] == 0.0)  # nothing stored: rewards are recomputed per update


def test_predict_shapes_and_errors():
    S, Sn = linear_system(400)
    m = make_method('per-ddpg', seed=0)
    with pytest.raises(MethodError, match='before'):
        m.predict(S[0])
    m.fit(S, Sn, n_steps=3)
    assert m.predict(S[0]).shape == (3,)
    assert m.predict(S[:7]).shape == (7, 3)
    # the folded SI predictor equals normalise -> actor -> decode -> de-normalise
    ref = m._predict_normalised(S[:50] / m.scaler.scale) * m.scaler.scale[:3]
    assert np.allclose(m.predict(S[:50]), ref, rtol=1e-12, atol=1e-12)
    f = make_method('per-ddpg-faithful', seed=0)
    f.fit(S, Sn, n_steps=3)
    ref = f._predict_normalised(S[:50] / f.scaler.scale) * f.scaler.scale[:3]
    assert np.allclose(f.predict(S[:50]), ref, rtol=1e-12, atol=1e-12)
    # the untrained scaled-residual actor starts near persistence
    assert np.allclose(m.predict(S[:7]), S[:7, :3], atol=0.05 * np.abs(S[:, :3]).max(0))
    with pytest.raises(MethodError, match='shape'):
        m.predict(np.zeros(3))
    with pytest.raises(MethodError):
        m.fit(S[:, :3], Sn)
    with pytest.raises(MethodError, match='NaN'):
        m.fit(np.full((5, 4), np.nan), Sn[:5])
    with pytest.raises(MethodError, match='unknown hyperparameter'):
        make_method('per-ddpg', gamma=0.99)
    with pytest.raises(MethodError, match='parameterisation'):
        make_method('per-ddpg', parameterisation='bogus')


def test_learning_beats_persistence_on_a_linear_system():
    S, Sn = linear_system(2000)
    tr, va = slice(0, 1500), slice(1500, None)
    m = make_method('per-ddpg', seed=0)
    logs = []
    info = m.fit(S[tr], Sn[tr], n_steps=1500, callback=logs.append, val=(S[va], Sn[va]))
    scale = m.scaler.scale[:3]
    pers = rmse_norm(S[va, :3], Sn[va, :3], scale)
    model = rmse_norm(m.predict(S[va]), Sn[va, :3], scale)
    assert model < 0.7 * pers, (model, pers)
    assert info["steps"] == 1500 and logs and logs[-1]["step"] == 1500
    assert {
        'step',
        'wall_s',
        'critic_loss',
        'mean_reward',
        'train_cumulative_reward',
        'val_rmse',
    } <= set(logs[-1])
    assert logs[-1]['val_rmse'] == pytest.approx(model, rel=1e-6)
    assert logs[-1]['train_cumulative_reward'] > logs[0]['train_cumulative_reward']


def test_faithful_episodes_run_and_log():
    S, Sn = linear_system(400)
    m = make_method('per-ddpg-faithful', seed=0, per=False)
    logs = []
    m.fit(S, Sn, n_steps=150, callback=logs.append)
    assert (
        m.steps == 150 and m.buffer.n_added == 150 + 127
    )  # one update per interaction after a batch
    assert len(m.buffer) == 277
    assert m.predict(S[:2]).shape == (2, 3)


def test_deterministic_under_a_seed():
    S, Sn = linear_system(500)
    preds = []
    for _ in range(2):
        m = make_method('per-ddpg', seed=5)
        m.fit(S, Sn, n_steps=30)
        preds.append(m.predict(S))
    assert np.array_equal(preds[0], preds[1])
    m = make_method('per-ddpg', seed=6)
    m.fit(S, Sn, n_steps=30)
    assert not np.array_equal(preds[0], m.predict(S))


def test_epoch_cap_ends_a_long_fit_and_its_schedules():
    S, Sn = linear_system(401)
    m = make_method('per-ddpg', seed=0, max_epochs=2.0)
    logs = []
    info = m.fit(S, Sn, n_steps=100_000, callback=logs.append)
    n_train = S.shape[0] - info['held_out']
    assert info['steps'] == int(np.ceil(2.0 * n_train / m.hp.batch_size))
    # the schedules ran over the cap: the same as asking for that many updates without it
    ref, ref_logs = make_method('per-ddpg', seed=0, max_epochs=None), []
    ref_info = ref.fit(S, Sn, n_steps=info['steps'], callback=ref_logs.append)
    assert ref_info['steps'] == info['steps']
    assert logs[-1]['lr_actor'] == pytest.approx(ref_logs[-1]['lr_actor'], rel=1e-12)
    assert np.array_equal(m.predict(S), ref.predict(S))


def test_regression_term_is_in_the_actor_step():
    S, Sn = linear_system(500)
    preds = {}
    for alpha in (None, 0.1):
        m = make_method('per-ddpg', seed=5, bc_alpha=alpha, base_terms='none')  # the actor alone
        m.fit(S, Sn, n_steps=30)
        preds[alpha] = m.predict(S)
    assert not np.array_equal(preds[None], preds[0.1])
    assert FAITHFUL.bc_alpha is None and FAITHFUL.max_epochs is None


@pytest.mark.parametrize(
    'bad',
    [
        {'max_epochs': 0},
        {'max_epochs': float('nan')},
        {'bc_alpha': -1.0},
        {'bc_alpha': 'x'},
        {'actor_activation': 'sigmoid'},
    ],
)
def test_bad_cap_or_regression_weight_is_refused(bad):
    with pytest.raises(MethodError, match=next(iter(bad))):
        make_method('per-ddpg', **bad)


def test_online_warmup_freezes_the_scaler():
    S, Sn = linear_system(901)
    m = make_method('per-ddpg', seed=0, warmup=200)
    for i in range(199):
        m.observe(S[i], Sn[i])
    assert not m.ready and m.update(5)['updated'] == 0
    with pytest.raises(MethodError):
        m.predict(S[0])
    m.observe(S[199], Sn[199])
    scale = m.scaler.scale.copy()
    sd = m.sigma_delta.copy()
    # the warm-up scale is the MaxAbs of the first 200 transitions widened by the margin (or a
    # floor)
    assert np.allclose(scale, np.maximum(np.abs(S[:200]).max(0) * 1.5, m.hp.min_scale))
    assert len(m.buffer) == 200
    assert np.all(sd >= m.hp.online_sigma_delta_floor)
    stats = m.update(4)
    assert stats['updated'] == 4 and stats['steps'] == 4 and np.isfinite(stats['critic_loss'])
    assert {'critic_loss', 'mean_reward', 'lr_actor', 'lr_critic'} <= set(stats)
    assert m.ready
    for i in range(200, 900):
        m.observe(S[i], Sn[i])
    assert np.array_equal(m.scaler.scale, scale) and np.array_equal(m.sigma_delta, sd)
    assert len(m.buffer) == 900
    assert m.predict(S[0]).shape == (3,)
    with pytest.raises(MethodError):
        m.observe(S[0][:3], Sn[0])
    with pytest.raises(MethodError, match='NaN'):
        m.observe(np.full(4, np.nan), Sn[0])


def test_online_warmup_on_a_straight_course_stays_finite():
    # nothing changes during the warm-up: the scale and sigma_delta floors keep the codes bounded
    m = make_method('per-ddpg', seed=0, warmup=50)
    s = np.array([5.0, 0.0, 0.0, 0.0])
    for _ in range(200):
        m.observe(s, s)
    assert np.allclose(m.scaler.scale, [7.5, 0.01, 1e-3, 0.01])
    assert np.allclose(m.sigma_delta, m.hp.online_sigma_delta_floor)
    m.update(3)
    m.observe(np.array([5.0, 0.1, 0.002, 0.2]), np.array([4.99, 0.11, 0.0025, 0.2]))
    assert np.all(np.isfinite(m.predict(np.array([5.0, 0.1, 0.002, 0.2]))))


def test_online_faithful_stores_noisy_actions():
    S, Sn = linear_system(400)
    m = make_method('per-ddpg-faithful', seed=0, warmup=150)
    for i in range(300):
        m.observe(S[i], Sn[i])
    a = m.buffer.data['a'][:300]
    assert np.std(a) > 0.05  # OU exploration noise on the stored actions
    assert m.update(2)['updated'] == 2


@pytest.mark.parametrize('name', ['per-ddpg', 'per-ddpg-faithful', 'ddpg'])
def test_save_load_round_trip(name):
    S, Sn = linear_system(400)
    m = make_method(name, seed=1)
    m.fit(S, Sn, n_steps=20)
    config, tensors = m.get_state()
    import json

    config = json.loads(json.dumps(config))  # JSON-able
    assert config['method'] == name and config['steps'] == 20
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in tensors.values())
    assert {'actor.out.weight', 'target_actor.out.weight', 'critic.out.weight'} <= set(tensors)
    m2 = method_class(name).from_state(config, tensors)
    assert np.allclose(m2.predict(S), m.predict(S), rtol=1e-6, atol=1e-9)
    assert m2.ready and m2.hp == m.hp and m2.steps == 20


def test_tanh_actor_trains_saves_and_loads_without_torch_on_the_serving_side():
    S, Sn = linear_system(400)
    # (no base model: on this linear system it would leave the actor nothing to add)
    m = make_method('per-ddpg', seed=2, actor_activation='tanh', base_terms='none')
    m.fit(S, Sn, n_steps=20)
    assert isinstance(m.actor.body[1], torch.nn.Tanh)
    config, tensors = m.get_state()
    m2 = method_class('per-ddpg').from_state(json.loads(json.dumps(config)), tensors)
    assert m2.hp.actor_activation == 'tanh'
    np.testing.assert_allclose(m2.predict(S), m.predict(S), rtol=1e-6, atol=1e-9)
    assert m2._nets is None  # the loaded model predicted with the NumPy actor
    relu = make_method('per-ddpg', seed=2, base_terms='none')
    relu.fit(S, Sn, n_steps=20)
    assert not np.allclose(relu.predict(S), m.predict(S))
    # a model file from before the option (no actor_activation in its hyperparameters): ReLU
    old = json.loads(json.dumps(config))
    del old['hyperparameters']['actor_activation']
    assert method_class('per-ddpg').from_state(old, tensors).hp.actor_activation == 'relu'


def test_from_state_refuses_mismatches():
    S, Sn = linear_system(300)
    m = make_method('per-ddpg', seed=1)
    m.fit(S, Sn, n_steps=2)
    config, tensors = m.get_state()
    cls = method_class('per-ddpg')
    bad = dict(tensors)
    bad['actor.out.weight'] = np.zeros((3, 64), np.float32)
    with pytest.raises(MethodError, match=r'actor.out.weight.*shape \(3, 64\)'):
        cls.from_state(config, bad)
    bad = dict(tensors)
    del bad['critic.out.bias']
    with pytest.raises(MethodError, match='missing'):
        cls.from_state(config, bad)
    with pytest.raises(MethodError, match='not'):
        method_class('ddpg').from_state(config, tensors)
    with pytest.raises(MethodError, match='sigma_delta'):
        cls.from_state(dict(config, sigma_delta=[1.0, -1.0, 1.0]), tensors)
    with pytest.raises(MethodError, match='hyperparameter'):
        cls.from_state(
            dict(config, hyperparameters=dict(config['hyperparameters'], hidden=64, bogus=1)),
            tensors,
        )
    with pytest.raises(MethodError, match='shape'):
        cls.from_state(
            dict(config, hyperparameters=dict(config['hyperparameters'], hidden=64)), tensors
        )
    with pytest.raises(MethodError, match='format version'):
        cls.from_state(dict(config, format_version=99), tensors)
    with pytest.raises(MethodError):
        cls.from_state(dict(config, scaler={'kind': 'maxabs', 'scale': [1, 2]}), tensors)


def test_hyperparameters_are_one_dataclass_with_sources():
    fields = {f.name for f in dataclasses.fields(FAITHFUL)}
    assert {
        'buffer_size',
        'batch_size',
        'tau',
        'per_alpha',
        'per_beta0',
        'per_eps',
        'lr_actor',
        'lr_critic',
        'ou_theta',
        'noise_sigma',
    } <= fields
    assert OURS.per and OURS.predict_with in ('online', 'target')


def _quadratic_system(n=1500, seed=3, noise=0.0):
    """Increments made of the base model's own terms (a known W) plus a term it lacks (r^3)."""
    from ship_ident.learning.per_ddpg import base_features

    rng = np.random.default_rng(seed)
    x = np.zeros((n, 4))
    x[0, 0] = 1.0
    W = np.zeros((10, 3))
    W[0, 0], W[9, 0], W[7, 0] = -0.01, 0.01, -0.002  # u: relaxes to 1, slows with the rudder
    W[1, 1], W[2, 1], W[4, 1] = -0.05, 0.01, -0.02
    W[2, 2], W[3, 2], W[8, 2], W[6, 2] = -0.05, -0.01, 0.004, 0.003
    d = 0.0
    for k in range(n - 1):
        if k % 80 == 0:
            d = rng.uniform(-0.6, 0.6)
        x[k, 3] = d
        inc = base_features(x[k]) @ W
        inc[2] += 0.02 * x[k, 2] ** 3
        x[k + 1, :3] = x[k, :3] + inc + noise * rng.normal(size=3) * [1e-4, 1e-4, 1e-4]
    x[-1, 3] = d
    return x[:-1], x[1:], W


def test_base_model_is_least_squares_and_the_actor_learns_the_rest():
    """
    base_terms 'quadratic': the ridge fit of the increment on the base terms, then the actor.

    On a system built from those terms (plus one they lack), the fitted base is the ridge least
    squares solution on the training part, the target codes are the remainder in units of its
    RMS, decode inverts them, and predict() (SI, the folded fast path) equals the normalised path.
    """
    from ship_ident.learning.per_ddpg import BASE_RIDGE, base_features

    S, Sn, _ = _quadratic_system()
    m = make_method('per-ddpg', seed=0, holdout_fraction=0.0, shrink=False, select_steps=0)
    assert m.hp.base_terms == 'quadratic' and FAITHFUL.base_terms == 'none'
    m._fit_normalisation(S, Sn, online=False)
    s_n, sn_n = m.scaler.transform(S), m.scaler.transform(Sn[:, :3])
    F = base_features(s_n)
    ref = np.linalg.solve(F.T @ F + BASE_RIDGE * len(F) * np.eye(10), F.T @ (sn_n - s_n[:, :3]))
    np.testing.assert_allclose(m.base_W, ref, rtol=1e-5, atol=1e-7)
    g = m._target_code(s_n, sn_n)
    assert np.allclose(np.sqrt(np.mean(g**2, axis=0)), 1.0)
    assert np.allclose(m._decode(s_n, g), sn_n)
    rest = sn_n - s_n[:, :3] - F @ m.base_W
    assert np.allclose(m.sigma_delta, np.sqrt(np.mean(rest**2, axis=0)))
    m.fit(S, Sn, n_steps=300)
    np.testing.assert_allclose(
        m.predict(S), m._predict_normalised(m.scaler.transform(S)) * m._out_scale, rtol=1e-9
    )
    # the base explains most of the increments; with the actor the one-step error is smaller
    e_base = np.sqrt(np.mean((sn_n - s_n[:, :3] - F @ m.base_W) ** 2))
    e_pers = np.sqrt(np.mean((sn_n - s_n[:, :3]) ** 2))
    assert e_base < 0.3 * e_pers
    with pytest.raises(MethodError, match='residual parameterisation'):
        make_method('per-ddpg', parameterisation='absolute', actor_head='sigmoid_tanh')
    with pytest.raises(MethodError, match='base_terms must be one of'):
        make_method('per-ddpg', base_terms='cubic')


def test_online_base_is_refitted_on_the_whole_stream():
    """
    Online the base is ridge least squares on every transition since the warm-up.

    Fitted at the warm-up, refitted every base_refit_every transitions on the summed normal
    equations (ridge base_online_ridge per transition); the buffer keeps the codes without the
    base and the learning step takes the current base off them; the worker's state carries it.
    """
    from ship_ident.learning.per_ddpg import base_features

    S, Sn, _ = _quadratic_system()
    on = make_method('per-ddpg', seed=0, warmup=200, base_refit_every=100)

    def ridge(n):
        s_n, sn_n = on.scaler.transform(S[:n]), on.scaler.transform(Sn[:n, :3])
        F = base_features(s_n)
        A = F.T @ F + on.hp.base_online_ridge * n * np.eye(10)
        return np.linalg.solve(A, F.T @ (sn_n - s_n[:, :3]))

    for i in range(199):
        on.observe(S[i], Sn[i])
    assert on.base_W is None
    on.observe(S[199], Sn[199])
    np.testing.assert_allclose(on.base_W, ridge(200), rtol=1e-5, atol=1e-7)
    for i in range(200, 1050):
        on.observe(S[i], Sn[i])
    np.testing.assert_allclose(on.base_W, ridge(1000), rtol=1e-5, atol=1e-7)  # the last refit
    # its inputs clipped to the range of the states it was fitted on
    x = on.scaler.transform(S[:1000])
    np.testing.assert_allclose(on.base_lo, x.min(0), rtol=1e-6)
    np.testing.assert_allclose(on.base_hi, x.max(0), rtol=1e-6)
    far = np.array([[x[:, 0].mean(), 0.0, 0.0, 40.0 * x[:, 3].max()]])
    edge = far.copy()
    edge[0, 3] = on.base_hi[3]
    np.testing.assert_allclose(on._base(far), on._base(edge))
    s_n = on.buffer.data['s'][:1050]
    sn_n = on.scaler.transform(Sn[:1050, :3])
    raw = on.buffer.data['g'][:1050]
    np.testing.assert_allclose(raw, on._target_code(s_n, sn_n, base=False), rtol=1e-9)
    np.testing.assert_allclose(raw - on._base_code(s_n), on._target_code(s_n, sn_n), atol=1e-9)
    F = base_features(s_n)
    e_base = np.sqrt(np.mean((sn_n - s_n[:, :3] - F @ on.base_W) ** 2))
    e_pers = np.sqrt(np.mean((sn_n - s_n[:, :3]) ** 2))
    assert e_base < 0.3 * e_pers
    on.update(3)  # what the identifier's training worker hands back: the base in it
    c, t = on.get_state()
    assert c['base'] is True and c['base_clip'] is True and t['base.W'].shape == (10, 3)
    assert t['base.lo'].shape == t['base.hi'].shape == (4,)
    cfg = json.loads(json.dumps(c))
    back = method_class('per-ddpg').from_state(cfg, t)
    np.testing.assert_array_equal(back.base_W, on.base_W)
    np.testing.assert_array_equal(back.base_lo, on.base_lo)
    wide = np.vstack([S[:50], far * on.scaler.scale])  # the SI path clips as the normalised one
    np.testing.assert_allclose(back.predict(wide), on.predict(wide), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        on.predict(wide), on._predict_normalised(on.scaler.transform(wide)) * on._out_scale,
        rtol=1e-6, atol=1e-9,
    )
    from ship_ident.learning.uncertainty import _stack_members

    assert _stack_members([on, back]) is None  # the batched stack has no clip: members predict
    for bad_cfg, bad_t, words in (
        (dict(cfg, base_clip='yes'), t, 'base_clip'),
        (dict(cfg, base_clip=True, base=False), t, 'base_clip'),
        (cfg, {k: v for k, v in t.items() if k != 'base.hi'}, 'base.hi'),
        (cfg, dict(t, **{'base.lo': t['base.hi'] + 1}), 'lo <= hi'),
        (cfg, dict(t, **{'base.lo': np.full(3, 0.0, np.float32)}), 'base.lo'),
        (cfg, dict(t, **{'base.hi': np.full(4, np.inf, np.float32)}), 'base.hi'),
        (dict(cfg, base_clip=False), t, 'unexpected tensor'),
    ):
        with pytest.raises(MethodError, match=words):
            method_class('per-ddpg').from_state(bad_cfg, bad_t)
    # a resumed model keeps its base: the buffer's codes are taken less it
    back.observe(S[1050], Sn[1050])
    np.testing.assert_array_equal(back.base_W, on.base_W)
    assert not back._raw_buffer
    # off: base_refit_every 0, no base terms, or the faithful agent
    for hp in ({'base_refit_every': 0}, {'base_terms': 'none'}):
        off = make_method('per-ddpg', seed=0, warmup=200, **hp)
        for i in range(300):
            off.observe(S[i], Sn[i])
        assert off.base_W is None and not off._raw_buffer
    # with forgetting: the transitions after the warm-up weighted rho^age (the warm-up's as one)
    rho = 0.99
    fo = make_method('per-ddpg', seed=0, warmup=200, base_refit_every=100, base_forgetting=rho)
    for i in range(700):
        fo.observe(S[i], Sn[i])
    s_n, sn_n = fo.scaler.transform(S[:700]), fo.scaler.transform(Sn[:700, :3])
    w = np.concatenate([np.full(200, rho**500), rho ** np.arange(499, -1, -1)])
    F = base_features(s_n)
    A = F.T @ (w[:, None] * F) + fo.hp.base_online_ridge * w.sum() * np.eye(10)
    ref = np.linalg.solve(A, F.T @ (w[:, None] * (sn_n - s_n[:, :3])))
    np.testing.assert_allclose(fo.base_W, ref, rtol=1e-4, atol=1e-7)
    for bad in (
        {'base_refit_every': -1},
        {'base_refit_every': 2.5},
        {'base_online_ridge': 0.0},
        {'base_forgetting': 0.2},
        {'base_forgetting': 1.5},
    ):
        with pytest.raises(MethodError, match=next(iter(bad))):
            make_method('per-ddpg', **bad)


def test_base_model_saved_and_reloaded_and_old_files_load_without_it():
    S, Sn, _ = _quadratic_system(600, seed=4, noise=1.0)
    m = make_method('per-ddpg', seed=1)
    m.fit(S, Sn, n_steps=40)
    assert m.base_W is not None
    config, tensors = m.get_state()
    assert tensors['base.W'].shape == (10, 3) and tensors['base.W'].dtype == np.float32
    cfg = json.loads(json.dumps(config))
    m2 = method_class('per-ddpg').from_state(cfg, tensors)
    np.testing.assert_array_equal(m2.base_W, m.base_W)
    np.testing.assert_allclose(m2.predict(S), m.predict(S), rtol=1e-6, atol=1e-9)
    assert m2._nets is None
    # a model file from before the base model: no base_terms, no base.W; it loads without one
    ref = make_method('per-ddpg', seed=1, base_terms='none')
    ref.fit(S, Sn, n_steps=40)
    old_cfg, old_t = ref.get_state()
    old_cfg = json.loads(json.dumps(old_cfg))
    del old_cfg['hyperparameters']['base_terms']
    old = method_class('per-ddpg').from_state(old_cfg, old_t)
    assert old.hp.base_terms == 'none' and old.base_W is None
    np.testing.assert_allclose(old.predict(S), ref.predict(S), rtol=1e-6, atol=1e-9)
    # a broken base is refused with a clear error
    with pytest.raises(MethodError, match='unexpected tensor'):
        method_class('per-ddpg').from_state(dict(cfg, base=False), tensors)
    with pytest.raises(MethodError, match='config base must be true or false'):
        method_class('per-ddpg').from_state(dict(cfg, base='yes'), tensors)
    for bad in (
        {k: v for k, v in tensors.items() if k != 'base.W'},
        dict(tensors, **{'base.W': np.zeros((9, 3), np.float32)}),
        dict(tensors, **{'base.W': np.full((10, 3), np.nan, np.float32)}),
    ):
        with pytest.raises(MethodError, match='base'):
            method_class('per-ddpg').from_state(cfg, bad)
