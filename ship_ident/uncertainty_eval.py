"""
How far a model's predictive distribution can be trusted: coverage, NLL, multi-step bands.

:func:`uncertainty_summary` is what ``ship-ident evaluate`` reports under ``uncertainty``:

* ``one_step.coverage_95.{u,v,r,mean}``: the share of samples whose measured next value lies in
  the predicted central 95 % interval ``mean ± 1.96 std``;
* ``one_step.nll``: the mean Gaussian negative log-likelihood of the measured next [u, v, r] under
  N(mean, cov), in the model's MaxAbs units (per sample, the 3-D density; ``nll_per_dof`` the 1-D
  ones);
* ``one_step.mean_std.{u,v,r}``: the mean predicted std (MaxAbs units); for an ensemble also
  ``mean_noise_std`` and ``mean_epistemic_std`` (:func:`ensemble_split`: the members' residual
  noise, the same everywhere, and their spread, which grows away from the training data);
* ``one_step.reliability``: observed coverage of the central 50/80/90/95/99 % intervals;
* ``free_run``: a 95 % band of u, v, r and of the position by trajectory sampling
  (:func:`sample_free_run`): ``n_samples`` runs from the first evaluated sample fed the measured
  rudder; run j follows one ensemble member (J / K runs each; a trajectory keeps its member, as in
  the "TS-inf" sampling of Chua et al. 2018) and draws the noise part of the covariance at every
  step (for analytic methods the whole predictive covariance). Band: the 2.5 and 97.5 % percentiles
  of the runs. An ensemble's noise draws of a run are an AR(1) series per DOF
  (:func:`fit_noise_persistence`: the one-step error of a real model persists, so white draws make
  a band too narrow); white for analytic methods and models without that record.
  ``coverage_95.{u,v,r,mean}`` the share of time steps inside it,
  ``coverage_95.position`` the share inside the 95 % ellipse of the runs' positions (Mahalanobis
  distance² ≤ 5.991, chi² with 2 degrees of freedom);
* ``horizons``: the same band coverage at each horizon of :func:`ship_ident.evaluation.evaluate`
  (seconds, keyed as its ``horizons``), from 50 measured start states per trajectory
  (:func:`horizon_summary`).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

from ship_ident.data import Trajectory
from ship_ident.evaluation import DOFS, _num, _start_index, model_inputs, one_step_pairs, per_dof
from ship_ident.learning.uncertainty import Ensemble, z_value

LEVELS = (0.5, 0.8, 0.9, 0.95, 0.99)
CHI2_2_95 = 5.991464547107979  # chi² quantile, 2 dof, 0.95 (= -2 ln 0.05)


def one_step_dist(method, traj: Trajectory, from_fraction: float = 0.0) -> dict:
    """
    Return the per-sample one-step predictive distributions.

    ``index, t, next (M, 3), mean (M, 3), cov (M, 3, 3)``.
    """
    idx = one_step_pairs(traj, from_fraction)
    st = traj.states()
    if idx.size == 0:
        return {
            'index': idx,
            't': np.zeros(0),
            'next': np.zeros((0, 3)),
            'mean': np.zeros((0, 3)),
            'cov': np.zeros((0, 3, 3)),
        }
    mean, cov = method.predict_dist(model_inputs(method, st, idx))
    return {
        'index': idx,
        't': traj.t[idx],
        'next': st[idx + 1, :3],
        'mean': np.asarray(mean, dtype=float).reshape(-1, 3),
        'cov': np.asarray(cov, dtype=float).reshape(-1, 3, 3),
    }


def gaussian_nll(y: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Per-sample negative log-density of y under N(mean, cov) (any dimension d)."""
    d = y.shape[-1]
    e = (y - mean)[..., None]
    L = np.linalg.cholesky(cov + 1e-18 * np.eye(d))
    sol = np.linalg.solve(L, e)[..., 0]
    maha = np.sum(sol**2, axis=-1)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return 0.5 * (maha + logdet + d * math.log(2.0 * math.pi))


def coverage(y, mean, std, level: float = 0.95) -> np.ndarray:
    """Share of rows inside the central ``level`` interval, per column."""
    return np.mean(
        np.abs(np.asarray(y) - np.asarray(mean)) <= z_value(level) * np.asarray(std), axis=0
    )


def one_step_summary(Y: np.ndarray, M: np.ndarray, C: np.ndarray, scale: np.ndarray) -> dict:
    """Coverage, NLL, mean std and the reliability curve in the MaxAbs units ``scale`` (3,)."""
    Yn, Mn = Y / scale, M / scale
    Cn = C / np.outer(scale, scale)[None]
    sd = np.sqrt(np.maximum(np.diagonal(Cn, axis1=-2, axis2=-1), 0.0))
    with np.errstate(divide='ignore', invalid='ignore'):
        nll1 = 0.5 * (((Yn - Mn) / sd) ** 2 + 2.0 * np.log(sd) + math.log(2.0 * math.pi))
    return {
        'coverage_95': per_dof(coverage(Yn, Mn, sd, 0.95)),
        'nll': _num(np.mean(gaussian_nll(Yn, Mn, Cn))),
        'nll_per_dof': per_dof(np.mean(nll1, axis=0)),
        'mean_std': per_dof(np.mean(sd, axis=0)),
        'reliability': {f'{lv:g}': per_dof(coverage(Yn, Mn, sd, lv)) for lv in LEVELS},
    }


def _noise_chol(cov: np.ndarray) -> np.ndarray:
    """
    Return a square root ``L`` (``L L^T = cov``) of each covariance of a stack.

    A covariance that is not finite (a sampled rollout that left the model's range) gets no noise
    (zeros): the rollout is already counted as diverged by its state, and the decomposition must
    not fail on it.
    """
    cov = np.asarray(cov, dtype=float)
    bad = ~np.all(np.isfinite(cov) & (np.abs(cov) < 1e300), axis=(-2, -1))
    c = np.where(bad[..., None, None], 0.0, cov)
    w, V = np.linalg.eigh(0.5 * (c + np.swapaxes(c, -1, -2)))
    return V * np.sqrt(np.maximum(w, 0.0))[..., None, :]


class _Draws:
    """
    One sampled step of ``J`` runs, shared by the free run, the horizons and the path band.

    With an ensemble of K > 1 run j follows member j // (J / K) and draws the members' noise
    covariance; otherwise each run draws the method's whole predictive covariance. Both are
    calibrated (``var_scale``) and, over several steps, widened by the method's ``rollout_scale``
    (per-DOF std factors fitted on held-out free runs, :func:`fit_rollout_scale`; 1 without one).
    ``J`` is rounded down to a multiple of K (at least K).
    """

    def __init__(self, method, n_samples: int, rng, rollout_scale=None, rollout_rho=None):
        self.method, self.rng = method, rng
        self.ens = method if isinstance(method, Ensemble) and method.k > 1 else None
        J = int(n_samples)
        if self.ens is not None:
            J = max(self.ens.k, J - J % self.ens.k)
        self.J = J
        c = getattr(method, 'rollout_scale', None) if rollout_scale is None else rollout_scale
        self.c = np.ones(3) if c is None else np.asarray(c, dtype=float)
        rho = getattr(method, 'rollout_rho', None) if rollout_rho is None else rollout_rho
        # the noise part of an ensemble's runs persists (AR(1)); an analytic method's draw is its
        # whole predictive covariance, whose parameter part made persistent drives the least
        # squares out of their data (fit_noise_persistence): white
        if rho is None or self.ens is None:
            rho = np.zeros(3)
        self.rho = np.asarray(rho, dtype=float)
        self.innov = np.sqrt(1.0 - self.rho**2)
        self.eps = None  # each run's standard-normal noise of the last step
        self.noise_L = None
        if self.ens is not None:
            self.noise_L = _noise_chol(self.ens.noise_covariance() * np.outer(self.c, self.c))

    def reset(self) -> None:
        """Start new runs: the next step's noise does not follow the last one's."""
        self.eps = None

    def _noise(self, n: int) -> np.ndarray:
        # AR(1) per DOF, unit variance: eps_k = rho eps_{k-1} + sqrt(1 - rho²) w_k (stationary
        # from the first step, which draws the one-step distribution)
        w = self.rng.standard_normal((n, 3))
        if self.eps is None or self.eps.shape[0] != n:
            self.eps = w
        else:
            self.eps = self.rho * self.eps + self.innov * w
        return self.eps

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Sample the next [u, v, r] (N, 3) of inputs ``x`` (N, 4); N a multiple of J."""
        n = x.shape[0]
        # a sampled run that left the model's range overflows: it is counted as diverged by its
        # state (free run) or falls outside the band (horizons), without a warning per step
        with np.errstate(over='ignore', invalid='ignore'):
            if self.ens is not None:
                mean = self.ens.own_member_predictions(x.reshape(self.ens.k, -1, 4)).reshape(n, 3)
                return mean + self._noise(n) @ self.noise_L.T
            mean, cov = self.method.predict_dist(x)
            z = np.einsum('jab,jb->ja', _noise_chol(cov), self._noise(n))
            return mean + z * self.c


def sample_free_run(
    method,
    traj: Trajectory,
    from_fraction: float = 0.0,
    n_samples: int = 50,
    seed: int = 0,
    divergence_factor: float = 100.0,
    rollout_scale=None,
    rollout_rho=None,
) -> dict:
    """
    Sample ``n_samples`` free runs (see the module docstring).

    Returns arrays (n_samples, steps) of ``u, v, r, psi, x, y`` and the index range. Memoryless
    methods only (``context_length`` 1). ``rollout_scale``: per-DOF std factors of the noise
    draws instead of the method's own; ``rollout_rho``: their per-DOF AR(1) coefficients instead
    of the method's own (see :class:`_Draws`).
    """
    if int(getattr(method, 'context_length', 1) or 1) != 1:
        raise ValueError('sampled free runs need a memoryless method (context_length 1)')
    n = len(traj)
    i0 = _start_index(n, from_fraction)
    st = traj.states()
    steps = n - i0
    draw = _Draws(method, n_samples, np.random.default_rng(seed), rollout_scale, rollout_rho)
    J = draw.J
    S = np.zeros((J, steps, 3))
    S[:, 0] = st[i0, :3]
    limit = divergence_factor * np.asarray(method.scaler.scale[:3], dtype=float)
    alive = np.ones(J, dtype=bool)
    x = np.empty((J, 4))
    for k in range(steps - 1):
        x[:, :3] = S[:, k]
        x[:, 3] = st[i0 + k, 3]
        y = draw(x)
        bad = ~np.all(np.isfinite(y), axis=1) | np.any(np.abs(y) > limit, axis=1)
        alive &= ~bad
        y[bad] = S[bad, k]  # a diverged run is held and reported, never fed NaN
        S[:, k + 1] = y
    t = traj.t[i0:]
    dt = np.diff(t)
    psi = np.zeros((J, steps))
    xs = np.zeros((J, steps))
    ys = np.zeros((J, steps))
    psi[:, 0], xs[:, 0], ys[:, 0] = traj.psi[i0], traj.x[i0], traj.y[i0]
    for k in range(steps - 1):
        u, v, r = S[:, k, 0], S[:, k, 1], S[:, k, 2]
        c, s_ = np.cos(psi[:, k]), np.sin(psi[:, k])
        psi[:, k + 1] = psi[:, k] + r * dt[k]
        xs[:, k + 1] = xs[:, k] + (u * c - v * s_) * dt[k]
        ys[:, k + 1] = ys[:, k] + (u * s_ + v * c) * dt[k]
    return {
        'start_index': i0,
        't': t,
        'u': S[:, :, 0],
        'v': S[:, :, 1],
        'r': S[:, :, 2],
        'psi': psi,
        'x': xs,
        'y': ys,
        'n_diverged': int(np.count_nonzero(~alive)),
    }


def sampled_path(
    method, s0: np.ndarray, pose0, dt: float, horizon: int, n_samples: int = 32, seed: int = 0
) -> dict:
    """
    Return the position band of a predicted path.

    ``n_samples`` sampled runs of ``horizon`` steps from state ``s0`` [u, v, r, delta] (rudder
    held) and NED pose ``pose0`` (x, y, psi), sampled as :func:`sample_free_run`; positions by
    Eq. 2. Returns ``mean`` (H, 2) and ``cov`` (H, 2, 2) of the NED position at steps 1..H.
    """
    draw = _Draws(method, n_samples, np.random.default_rng(seed))
    J = draw.J
    s = np.tile(np.asarray(s0, dtype=float), (J, 1))
    x = np.full(J, float(pose0[0]))
    y = np.full(J, float(pose0[1]))
    psi = np.full(J, float(pose0[2]))
    P = np.empty((horizon, J, 2))
    for k in range(horizon):
        u, v, r = s[:, 0], s[:, 1], s[:, 2]
        c, sn = np.cos(psi), np.sin(psi)
        x = x + (u * c - v * sn) * dt
        y = y + (u * sn + v * c) * dt
        psi = psi + r * dt
        P[k, :, 0], P[k, :, 1] = x, y
        s[:, :3] = draw(s)
    mu = P.mean(axis=1)
    D = P - mu[:, None, :]
    cov = np.einsum('hja,hjb->hab', D, D) / max(1, J - 1)
    return {'mean': mu, 'cov': cov}


def _position_m2(P: np.ndarray, truth: np.ndarray):
    """
    Return the squared Mahalanobis distance of ``truth`` (T, 2) from runs' positions ``P``.

    ``P`` (J, T, 2): J sampled runs. Also returns the runs' covariances (T, 2, 2). Where the runs
    left every finite range (a diverged run overflows) the distance is inf: outside the band,
    never a singular matrix.
    """
    with np.errstate(over='ignore', invalid='ignore'):
        mu = P.mean(axis=0)
        D = P - mu
        C = np.einsum('jta,jtb->tab', D, D) / max(1, P.shape[0] - 1)
        tr = np.trace(C, axis1=-2, axis2=-1)
        C = C + (1e-9 + 1e-12 * np.where(np.isfinite(tr), tr, 0.0))[:, None, None] * np.eye(2)
        e = truth - mu
        # finite: positive definite (the ridge above bounds its condition number by 1e12)
        ok = np.all(np.isfinite(C), axis=(-2, -1)) & np.all(np.isfinite(e), axis=-1)
        Ci = np.linalg.inv(np.where(ok[:, None, None], C, np.eye(2)))
        e = np.where(ok[:, None], e, 0.0)
        m2 = np.einsum('ta,tab,tb->t', e, Ci, e)
    return np.where(ok, m2, np.inf), C


def band_coverage(runs: dict, traj: Trajectory) -> dict:
    """Share of time steps (after the first) where the measurement lies in the runs' 95 % band."""
    i0 = runs['start_index']
    truth = {'u': traj.u[i0:], 'v': traj.v[i0:], 'r': traj.r[i0:]}
    cov, width = [], []
    for name in DOFS:
        lo, hi = np.percentile(runs[name][:, 1:], [2.5, 97.5], axis=0)
        y = truth[name][1:]
        cov.append(np.mean((y >= lo) & (y <= hi)))
        width.append(np.mean(hi - lo))
    P = np.stack([runs['x'][:, 1:], runs['y'][:, 1:]], axis=-1)  # (J, T, 2)
    m2, C = _position_m2(P, np.stack([traj.x[i0 + 1:], traj.y[i0 + 1:]], axis=-1))
    return {
        'coverage': np.array(cov),
        'position_coverage': float(np.mean(m2 <= CHI2_2_95)),
        'band_width': np.array(width),
        'position_2sigma_m_end': (
            float(2.0 * math.sqrt(max(np.linalg.eigvalsh(C[-1])[-1], 0.0)))
            if np.all(np.isfinite(C[-1]))
            else math.inf
        ),
    }


def free_run_summary(
    method,
    trajs: Sequence[Trajectory],
    from_fraction: float = 0.0,
    n_samples: int = 50,
    seed: int = 0,
) -> Optional[dict]:
    """Free-run band coverage over all trajectories (steps-weighted); None for sequence models."""
    if int(getattr(method, 'context_length', 1) or 1) != 1:
        return None
    covs, pos, ws, per_file, widths = [], [], [], [], []
    scale = np.asarray(method.scaler.scale[:3], dtype=float)
    for i, tr in enumerate(trajs):
        if len(tr) - _start_index(len(tr), from_fraction) < 3:
            continue
        runs = sample_free_run(method, tr, from_fraction, n_samples, seed=seed + i)
        b = band_coverage(runs, tr)
        w = runs['t'].size - 1
        covs.append(b['coverage'] * w)
        pos.append(b['position_coverage'] * w)
        widths.append(b['band_width'] / scale * w)
        ws.append(w)
        per_file.append(
            {
                'file': tr.source,
                'coverage_95': per_dof(b['coverage']),
                'position_coverage_95': _num(b['position_coverage']),
                'position_2sigma_m_end': _num(b['position_2sigma_m_end']),
                'n_diverged': runs['n_diverged'],
            }
        )
    if not ws:
        return None
    sampling = 'predictive-covariance draws'
    if isinstance(method, Ensemble):
        rho = getattr(method, 'rollout_rho', None)
        sampling = 'members x noise draws' + (
            '' if rho is None else f' (AR(1) per DOF, rho {", ".join(f"{v:.3f}" for v in rho)})'
        )
    W = float(sum(ws))
    c = per_dof(np.sum(covs, axis=0) / W)
    c['position'] = _num(sum(pos) / W)
    return {
        'coverage_95': c,
        'mean_band_width_95': per_dof(np.sum(widths, axis=0) / W),
        'n_samples': int(n_samples),
        'sampling': sampling,
        'per_file': per_file,
    }


def horizon_summary(
    method,
    trajs: Sequence[Trajectory],
    horizons: Sequence[int],
    from_fraction: float = 0.0,
    n_samples: int = 50,
    max_starts: int = 200,
    seed: int = 0,
) -> Optional[dict]:
    """
    Return the 95 % band coverage ``h`` steps ahead, from measured states.

    From up to ``max_starts`` evenly spaced start samples, ``n_samples`` sampled runs each (as
    :func:`sample_free_run`, fed the measured rudder) of ``max(horizons)`` steps; at each horizon h
    the share of starts whose measured u, v, r (and position, 95 % ellipse) h steps later lie in
    the runs' band. Returns ``{str(h): {'coverage_95': {u, v, r, mean, position}, 'n_starts'}}``;
    None for sequence models.
    """
    if int(getattr(method, 'context_length', 1) or 1) != 1 or not horizons:
        return None
    H = int(max(horizons))
    draw = _Draws(method, n_samples, np.random.default_rng(seed))
    J = draw.J
    hits = {int(h): [] for h in horizons}
    for tr in trajs:
        n = len(tr)
        i0 = _start_index(n, from_fraction)
        gaps = np.diff(tr.t)
        ok_gap = gaps <= 1.5 * np.median(gaps)
        cand = [i for i in range(i0, n - H) if np.all(ok_gap[i: i + H])]
        if not cand:
            continue
        starts = np.asarray(cand)[
            np.unique(np.linspace(0, len(cand) - 1, min(max_starts, len(cand))).astype(int))
        ]
        st = tr.states()
        B = starts.size
        draw.reset()
        # runs ordered (member, start, draw) so that member k predicts its own block
        S = np.repeat(st[starts, :3][None], J, axis=0).reshape(J, B, 3)  # (J, B, 3)
        x = np.empty((J, B, 4))
        px = np.repeat(tr.x[starts][None], J, axis=0)
        py = np.repeat(tr.y[starts][None], J, axis=0)
        ps = np.repeat(tr.psi[starts][None], J, axis=0)
        for k in range(H):
            idx = starts + k
            dtk = tr.t[idx + 1] - tr.t[idx]
            u, v, r = S[..., 0], S[..., 1], S[..., 2]
            with np.errstate(over='ignore', invalid='ignore'):  # diverged runs: outside the band
                c, sn = np.cos(ps), np.sin(ps)
                px, py = px + (u * c - v * sn) * dtk, py + (u * sn + v * c) * dtk
                ps = ps + r * dtk
            x[..., :3] = S
            x[..., 3] = st[idx, 3]
            S = draw(x.reshape(J * B, 4)).reshape(J, B, 3)
            h = k + 1
            if h in hits:
                truth = st[starts + h, :3]
                lo, hi = np.percentile(S, [2.5, 97.5], axis=0)
                inside = (truth >= lo) & (truth <= hi)  # (B, 3)
                P = np.stack([px, py], axis=-1)  # (J, B, 2)
                m2, _ = _position_m2(P, np.stack([tr.x[starts + h], tr.y[starts + h]], axis=-1))
                hits[h].append(np.column_stack([inside, m2 <= CHI2_2_95]))
    out = {}
    for h, parts in hits.items():
        if not parts:
            continue
        a = np.concatenate(parts).astype(float)
        c = per_dof(a[:, :3].mean(axis=0))
        c['position'] = _num(a[:, 3].mean())
        out[str(h)] = {'coverage_95': c, 'n_starts': int(a.shape[0])}
    return out or None


def fit_noise_persistence(method, X: Sequence[np.ndarray], Y: Sequence[np.ndarray]) -> dict:
    """
    Fit the AR(1) coefficients of a sampled run's noise draws from held-out one-step errors.

    A real model's one-step error is not white: where the model is wrong it stays wrong while the
    ship is in that part of the state space (on the KVLCC2 model tests the error of r has a lag-1
    autocorrelation of 0.99), and a run that draws white noise at every step spreads far less than
    the real error grows. Per DOF, the draws are made an AR(1) series with the one-step variance
    and the long-run variance (the spectral density at frequency zero, which sets how far summed
    errors wander) of the held-out errors ``y − mean``: with the ratio ``R`` of the two (the
    flat-top estimate of Politis & White 2004, :func:`long_run_variance_ratio`), ``ρ = (R − 1) /
    (R + 1)``, cut to [0, 0.999] (an alternating error is drawn white: never a narrower band).
    ``X``, ``Y``: model inputs and measured next [u, v, r] of each held-out trajectory, in time
    order; a trajectory too short for the estimate (< 8 pairs) is left out. Returns the record
    (``rollout_rho``, ``rollout_lrv_ratio``, ``rollout_rho_n``); ρ 0 without data.

    Ensembles only (:class:`_Draws`): their runs follow one member each, so the parameter part of
    the uncertainty already persists through a run and the draws are the residual noise alone. An
    analytic method draws its whole predictive covariance at every step; made persistent, its
    parameter part drives the runs out of the data, where the cubic least squares diverge
    (KVLCC2 test, `rls`: 29-49 of 50 runs per file instead of 4-46, the 10 s band coverage 0.35
    instead of 0.67).
    """
    from ship_ident.learning.block_bootstrap import long_run_variance_ratio

    E = []
    for x, y in zip(X, Y):
        if len(x) >= 8:
            mean = np.asarray(method.predict(x), dtype=float)
            E.append(np.asarray(y, dtype=float)[:, :3] - mean)
    ratio = np.ones(3)
    if E:
        w = np.array([e.shape[0] for e in E], dtype=float)
        per_run = np.array([[long_run_variance_ratio(e[:, d]) for d in range(3)] for e in E])
        ratio = np.average(per_run, axis=0, weights=w)
    rho = np.clip((ratio - 1.0) / (ratio + 1.0), 0.0, 0.999)
    return {
        'rollout_rho': [float(v) for v in rho],
        'rollout_lrv_ratio': [float(v) for v in ratio],
        'rollout_rho_rule': 'AR(1) with the held-out one-step error\'s long-run variance '
        '(flat-top, Politis & White 2004), rho = (R - 1) / (R + 1) in [0, 0.999]',
        'rollout_rho_n': int(sum(e.shape[0] for e in E)),
    }


def fit_rollout_scale(
    method,
    trajs: Sequence[Trajectory],
    level: float = 0.95,
    n_samples: int = 50,
    starts: Sequence[float] = (0.0,),
    seed: int = 0,
    max_scale: float = 100.0,
    iterations: int = 12,
) -> Optional[dict]:
    """
    Fit the per-DOF std factors that make the sampled free-run band cover ``level`` held-out.

    A one-step calibrated model still draws independent noise at every step of a rollout, while
    its real error over a rollout is autocorrelated (a bias that persists over a manoeuvre), so
    its multi-step band is too narrow. On the held-out ``trajs`` free runs are sampled from each
    ``starts`` fraction to the end (the measured rudder; by default from the first sample, as
    ``evaluate`` runs them: measured, more starts weigh the short early part of the band, which
    transfers worse to a longer run) and the factor ``c_d >= 1`` of each DOF's
    noise draws is found by bisection in log space (the same random draws at every step of the
    bisection) so that the share of time steps inside the 95 % band is ``level``; a DOF already
    covered keeps 1. The DOFs are coupled (wider draws of v spread the runs' r too), so the search
    is :func:`search_rollout_scale`, which keeps only factors it has seen cover every DOF that
    needs it. Returns the record (``rollout_scale``, ``rollout_raw_coverage``,
    ``rollout_coverage``, ``rollout_n_steps``, ``rollout_rule``) or None without a free run to fit
    on (sequence models, too little data).
    """
    if int(getattr(method, 'context_length', 1) or 1) != 1 or not method.has_uncertainty:
        return None
    runs = [
        (tr, f) for tr in trajs for f in starts if len(tr) - _start_index(len(tr), f) >= 20
    ]
    if not runs:
        return None

    def cover(c):
        tot, w = np.zeros(3), 0
        for i, (tr, f) in enumerate(runs):
            r = sample_free_run(method, tr, f, n_samples, seed=seed + i, rollout_scale=c)
            n = r['t'].size - 1
            tot += band_coverage(r, tr)['coverage'] * n
            w += n
        return tot / w, w

    raw, n_steps = cover(np.ones(3))
    c, final = search_rollout_scale(lambda c: cover(c)[0], raw, level, max_scale, iterations)
    return {
        'rollout_scale': [float(v) for v in c],
        'rollout_rule': f'bisection of the sampled free-run band to {level:.0%} coverage on the '
        f'held-out part, runs from {", ".join(f"{f:g}" for f in starts)} of it: one factor for '
        'the DOFs short of it, then each DOF\'s own, every DOF kept covered',
        'rollout_raw_coverage': [float(v) for v in raw],
        'rollout_coverage': [float(v) for v in final],
        'rollout_n_steps': int(n_steps),
    }


#: the bisection of :func:`search_rollout_scale` stops when the factor is known to this (log)
_LOG_TOL = 0.01


def search_rollout_scale(cover, raw, level: float, max_scale: float, iterations: int):
    """
    Return the per-DOF factors ``c >= 1`` and their coverage, for ``cover(c) -> coverage (3,)``.

    The DOFs short of ``level`` in ``raw`` (the coverage at ``c = 1``) need a factor. Widening the
    draws of one DOF widens the band of the others too (v and r are coupled through the
    dynamics), so one DOF's coverage depends on every factor, and a bisection of each DOF on its
    own (what this did before 2026-12-25) could keep a factor that covered only beside another
    DOF's wider one: on KVLCC2 the factors it returned covered r 0.53-0.94 of the held-out part
    it was fitted on. Here, in log space and with the same draws at every step (``cover`` is
    deterministic):

    1. one common factor ``s`` for the DOFs that need one, bisected in ``[1, max_scale]`` to the
       smallest seen at which *all* of them cover ``level`` (``max_scale`` if none does);
    2. then each of those DOFs in turn, its factor bisected in ``[1, s]`` with the others held,
       keeping only values at which all of them still cover.

    Every factor kept was seen to cover, so the returned coverage is at least ``level`` on every
    DOF that needed a factor (unless even ``max_scale`` did not reach it). At most ``iterations``
    bisection steps per stage, fewer once the factor is known to 1 % (``_LOG_TOL``).
    """
    raw = np.asarray(raw, dtype=float)
    todo = raw < level
    if not np.any(todo):
        return np.ones(3), raw

    def smallest(make, hi: float, best):
        # the smallest factor (log in [0, hi]) whose trial make(f) covers every DOF in todo;
        # best: (factors, coverage) already seen to cover at log hi
        lo = 0.0
        for _ in range(iterations):
            if hi - lo < _LOG_TOL:
                break
            mid = 0.5 * (lo + hi)
            trial = make(math.exp(mid))
            cov = cover(trial)
            if np.all(cov[todo] >= level):
                hi, best = mid, (trial, cov)
            else:
                lo = mid
        return best

    # 1. one common factor
    c = np.where(todo, float(max_scale), 1.0)
    best = (c, cover(c))
    if not np.all(best[1][todo] >= level):
        return best
    best = smallest(lambda f: np.where(todo, f, 1.0), math.log(float(max_scale)), best)
    # 2. each DOF's own, the others held
    for d in np.flatnonzero(todo):
        base = best[0]
        best = smallest(lambda f: np.where(np.arange(3) == d, f, base), math.log(base[d]), best)
    return best


def uncertainty_summary(
    method,
    trajs: Sequence[Trajectory],
    from_fraction: float = 0.0,
    do_free_run: bool = True,
    n_samples: int = 50,
    horizons: Optional[Sequence[int]] = None,
    horizons_s=None,
) -> dict:
    """Return the ``uncertainty`` section of :func:`ship_ident.evaluation.evaluate`."""
    if not getattr(method, 'has_uncertainty', False):
        return {
            'available': False,
            'reason': f'the {method.name} model has no predictive distribution (a model saved '
            'without one, or a method trained without an ensemble)',
        }
    scale = np.asarray(method.scaler.scale, dtype=float)[:3]
    parts = [one_step_dist(method, tr, from_fraction) for tr in trajs]
    Y = np.concatenate([p['next'] for p in parts])
    M = np.concatenate([p['mean'] for p in parts])
    C = np.concatenate([p['cov'] for p in parts])
    out = {
        'available': True,
        'units': 'normalised by the model\'s training MaxAbs scale (Eq. 21)',
        'calibrated': getattr(method, 'var_scale', None) is not None,
        'one_step': one_step_summary(Y, M, C, scale) if Y.shape[0] else None,
    }
    if out['one_step'] is not None and isinstance(method, Ensemble):
        out['one_step'].update(ensemble_split(method, C, scale))
    if do_free_run:
        out['free_run'] = free_run_summary(method, trajs, from_fraction, n_samples)
    if horizons:
        out['horizons'] = horizon_summary(method, trajs, horizons, from_fraction, n_samples)
    if horizons_s and trajs:
        # the horizons of evaluate() (seconds, keyed as there), 50 starts per trajectory
        from ship_ident.evaluation import horizon_key, parse_horizon

        dt = float(np.median(np.diff(trajs[0].t))) if len(trajs[0]) > 1 else 0.0
        if dt > 0:
            steps = {horizon_key(h): max(1, int(round(parse_horizon(h) / dt))) for h in horizons_s}
            hs = (
                horizon_summary(
                    method,
                    trajs,
                    sorted(set(steps.values())),
                    from_fraction,
                    n_samples,
                    max_starts=50,
                )
                or {}
            )
            out['horizons'] = {
                key: dict(hs[str(k)], steps=k) for key, k in steps.items() if str(k) in hs
            }
    return out


def ensemble_split(method: Ensemble, C: np.ndarray, scale: np.ndarray) -> dict:
    """
    Split an ensemble's mean predicted std into its noise and its epistemic part (MaxAbs units).

    ``C`` (N, 3, 3) its calibrated one-step covariances. The noise part is the (calibrated)
    members' residual covariance, the same for every state; the epistemic part the members'
    spread, ``C - noise`` per DOF: the part that grows on states unlike the training data.
    Returns ``mean_noise_std`` and ``mean_epistemic_std``, each ``{u, v, r, mean}``.
    """
    noise = np.diag(method.noise_covariance())
    total = np.diagonal(C, axis1=-2, axis2=-1)
    epi = np.sqrt(np.maximum(total - noise, 0.0)) / scale
    return {
        'mean_noise_std': per_dof(np.sqrt(np.maximum(noise, 0.0)) / scale),
        'mean_epistemic_std': per_dof(np.mean(epi, axis=0)),
    }


def prediction_std(method, traj: Trajectory, from_fraction: float = 0.0) -> Optional[np.ndarray]:
    """(M, 3) predicted 1-sigma of the one-step predictions (SI), or None without uncertainty."""
    if not getattr(method, 'has_uncertainty', False):
        return None
    p = one_step_dist(method, traj, from_fraction)
    return np.sqrt(np.maximum(np.diagonal(p['cov'], axis1=-2, axis2=-1), 0.0))


__all__ = [
    'uncertainty_summary',
    'one_step_dist',
    'sample_free_run',
    'band_coverage',
    'fit_rollout_scale',
    'search_rollout_scale',
    'fit_noise_persistence',
    'free_run_summary',
    'ensemble_split',
    'gaussian_nll',
    'coverage',
    'prediction_std',
    'LEVELS',
]
