"""
Baselines every result of ship_ident is compared with.

They sit behind the :class:`~ship_ident.learning.base.Method` interface.

All of them learn from transitions ``(S, S_next)`` (SI units, state ``[u, v, r, delta]``), fit the
MaxAbs scaler of Eq. 21 (Zhu et al. 2023) on the training states ``S``, work internally in those
normalised units, and predict the next ``[u, v, r]`` in SI units.

=============  ==================================================================================
name           model
=============  ==================================================================================
persistence    ``s(t+1) = s(t)``: no parameters. Every table reports it; skill is measured
               against it.
arx            linear least squares of the normalised next state on ``[u, v, r, delta, 1]`` (ARX of
               order 1, Ljung 1999, ch. 4.2), solved from accumulated normal equations.
poly3          least squares of the normalised increment ``s(t+1) - s(t)`` on all 35 monomials of
               the normalised ``u, v, r, delta`` up to degree 3: the regression form of a
               third-order Abkowitz (1964) model (Zhu et al. 2023, Eq. 4; the Mariner model of
               Fossen 2011 is itself such a polynomial), ridge-regularised.
mlp            supervised MLP (2 hidden layers of 128, the actor's width, Zhu et al. 2023 sec.
               3.3), MSE on the increment in units of its training standard deviation (residual
               head), Adam (Kingma & Ba 2015) with cosine learning-rate decay (Loshchilov & Hutter
               2017).
lstm           LSTM in the style of Jiang et al. (2022), the paper's comparison: the last
               ``context_length`` normalised states in, the next ``[u, v, r]`` out (here as a
               residual on the last state by default; ``residual=False`` predicts the state
               itself).
=============  ==================================================================================

``arx`` and ``poly3`` also learn online: ``observe`` accumulates the normal equations (the first
``warmup`` transitions are buffered to fit the scaler), ``update`` solves them.

The neural baselines predict with a NumPy forward pass of the trained weights (no torch at
prediction time, a few microseconds per state); torch is imported only by ``fit``.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ship_ident.learning.base import Method, MethodError, register
from ship_ident.learning.holdout import segments as contiguous_segments  # used and re-exported
from ship_ident.learning.scaler import MaxAbsScaler, ScalerError

N_STATE = 4
N_OUT = 3


# ---------------------------------------------------------------------------------------------
# helpers shared by the methods (and by the RLS of learning/rls.py)
# ---------------------------------------------------------------------------------------------
def check_transitions(S, S_next) -> Tuple[np.ndarray, np.ndarray]:
    """Validate a transition set: two finite (M, 4) float arrays with M ≥ 1."""
    S = np.asarray(S, dtype=float)
    S_next = np.asarray(S_next, dtype=float)
    if S.ndim != 2 or S.shape[1] != N_STATE:
        raise MethodError(f'S must have shape (M, {N_STATE}), got {S.shape}')
    if S_next.ndim != 2 or S_next.shape[1] < N_OUT or S_next.shape[0] != S.shape[0]:
        raise MethodError(f'S_next must have shape ({S.shape[0]}, {N_STATE}), got {S_next.shape}')
    if S.shape[0] == 0:
        raise MethodError('no transitions to learn from')
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(S_next[:, :N_OUT]))):
        raise MethodError('transitions contain NaN or infinite values')
    return S, S_next[:, :N_OUT]


def _monomial_exponents(n_vars: int, degree: int) -> List[Tuple[int, ...]]:
    """Index tuples of all monomials up to ``degree``: (), (0,), (1,), ..., (0, 0), (0, 1), ..."""
    out: List[Tuple[int, ...]] = [()]
    for d in range(1, degree + 1):
        out.extend(itertools.combinations_with_replacement(range(n_vars), d))
    return out


_MONOMIALS: Dict[Tuple[int, int], list] = {}


def _monomial_plan(n_vars: int, degree: int):
    """Per degree d ≥ 1: (parent column indices within degree d-1, variable indices)."""
    mons = _monomial_exponents(n_vars, degree)
    plan = []
    prev = [()]
    for d in range(1, degree + 1):
        cur = [m for m in mons if len(m) == d]
        plan.append((np.array([prev.index(m[:-1]) for m in cur]), np.array([m[-1] for m in cur])))
        prev = cur
    return plan


def poly_feature_names(
    names: Sequence[str] = ('u', 'v', 'r', 'delta'), degree: int = 3
) -> List[str]:
    """Readable names of :func:`poly_features`' columns, e.g. ``1, u, v, ..., u*u*r``."""
    return [
        '1' if not m else '*'.join(names[i] for i in m)
        for m in _monomial_exponents(len(names), degree)
    ]


def poly_features(X_norm, degree: int = 3) -> np.ndarray:
    """
    All monomials of the columns of ``X_norm`` up to ``degree``, constant first.

    ``X_norm`` is (4,) or (N, 4) (normalised ``u, v, r, delta``); the result is (35,) or (N, 35)
    for degree 3 (C(4+3, 3) = 35 terms), ordered as :func:`poly_feature_names`. Used by ``poly3``
    and by the online RLS identifier.
    """
    X = np.asarray(X_norm, dtype=float)
    single = X.ndim == 1
    X2 = X.reshape(1, -1) if single else X
    key = (X2.shape[1], int(degree))
    plan = _MONOMIALS.get(key)
    if plan is None:
        plan = _MONOMIALS[key] = _monomial_plan(*key)
    blocks = [np.ones((X2.shape[0], 1))]
    prev = blocks[0]
    for parents, var in plan:  # degree by degree, reusing the lower-degree products
        prev = prev[:, parents] * X2[:, var]
        blocks.append(prev)
    cols = np.concatenate(blocks, axis=1)
    return cols[0] if single else cols


def _fit_scaler(S: np.ndarray) -> MaxAbsScaler:
    try:
        return MaxAbsScaler().fit(S)
    except ScalerError as exc:
        raise MethodError(str(exc)) from None


def _scaler_from_config(config: dict) -> MaxAbsScaler:
    try:
        sc = MaxAbsScaler.from_dict(config.get('scaler'))
    except ScalerError as exc:
        raise MethodError(str(exc)) from None
    if sc.fitted and sc.scale.size != N_STATE:
        raise MethodError(f'scaler has {sc.scale.size} columns, expected {N_STATE}')
    return sc


def _as_states(s, context_length: int = 1) -> Tuple[np.ndarray, bool]:
    """(batch array, was_single) for a state (4,) / batch (N, 4), or windows (L, 4) / (N, L, 4)."""
    s = np.asarray(s, dtype=float)
    if context_length == 1:
        if s.shape == (N_STATE,):
            return s.reshape(1, N_STATE), True
        if s.ndim == 2 and s.shape[1] == N_STATE:
            return s, False
        raise MethodError(f'expected a state (4,) or a batch (N, 4), got shape {s.shape}')
    L = context_length
    if s.shape == (L, N_STATE):
        return s.reshape(1, L, N_STATE), True
    if s.ndim == 3 and s.shape[1:] == (L, N_STATE):
        return s, False
    raise MethodError(
        f'this method takes windows of the last {L} states: shape ({L}, 4) or (N, {L}, 4), '
        f'got {s.shape}'
    )


def _check_tensors(tensors: Dict[str, np.ndarray], expected: Dict[str, Tuple[int, ...]]):
    for name, shape in expected.items():
        if name not in tensors:
            raise MethodError(f'tensor {name!r} is missing')
        got = tuple(np.asarray(tensors[name]).shape)
        if got != tuple(shape):
            raise MethodError(f'tensor {name!r} has shape {got}, expected {tuple(shape)}')
        if not np.all(np.isfinite(tensors[name])):
            raise MethodError(f'tensor {name!r} holds NaN or infinite values')
    extra = set(tensors) - set(expected)
    if extra:
        raise MethodError(f'unexpected tensor(s) {", ".join(sorted(extra))}')


def _with_defaults(name: str, defaults: dict, hyperparameters: dict) -> dict:
    """``defaults`` updated with ``hyperparameters``; MethodError naming any unknown one."""
    unknown = set(hyperparameters) - set(defaults)
    if unknown:
        raise MethodError(
            f'{name}: unknown hyperparameter(s) {", ".join(sorted(unknown))}; '
            f'known: {", ".join(sorted(defaults))}'
        )
    return dict(defaults, **hyperparameters)


def _hp(config: dict, key: str, default, kind):
    try:
        return kind(config.get(key, default))
    except (TypeError, ValueError):
        raise MethodError(
            f'hyperparameter {key}={config.get(key)!r} is not a valid {kind.__name__}'
        ) from None


def windows(states: np.ndarray, L: int) -> np.ndarray:
    """Return the (N, L, k) windows ending at each row of ``states`` (N, k), padded with row 0."""
    states = np.asarray(states, dtype=float)
    n = states.shape[0]
    idx = np.arange(n)[:, None] + np.arange(-L + 1, 1)[None, :]
    return states[np.clip(idx, 0, None)]


# ---------------------------------------------------------------------------------------------
# persistence
# ---------------------------------------------------------------------------------------------
@register
class Persistence(Method):
    """``s(t+1) = s(t)``. Fits only the scaler (so that its metrics can be normalised)."""

    name = 'persistence'

    def __init__(self, seed: int = 0, **hyperparameters):
        super().__init__(seed=seed)
        if hyperparameters:
            raise MethodError(
                f'persistence takes no hyperparameters, got {", ".join(hyperparameters)}'
            )

    def fit(self, S, S_next, budget_s=None, callback=None):
        S, Y = check_transitions(S, S_next)
        self.scaler = _fit_scaler(S)
        d = Y - S[:, :N_OUT]
        # predictive covariance: that of the training increments (s(t+1) - s(t) about 0:
        # persistence predicts no change, so its error is the increment itself)
        self.inc_cov = d.T @ d / max(1, d.shape[0])
        return {'n_transitions': int(S.shape[0])}

    inc_cov: Optional[np.ndarray] = None

    @property
    def has_uncertainty(self):
        return self.inc_cov is not None

    def _predict_dist(self, s):
        if self.inc_cov is None:
            raise MethodError(
                'persistence: no increment covariance (fit it, or a model saved before it existed)'
            )
        mean = self.predict(s)
        cov = np.broadcast_to(self.inc_cov, mean.shape[:-1] + (N_OUT, N_OUT)).copy()
        return mean, cov

    def observe(self, s, s_next):
        s = np.asarray(s, dtype=float).reshape(1, N_STATE)
        if not np.all(np.isfinite(s)):
            raise MethodError('state contains NaN or infinite values')
        m = np.abs(s[0])
        if self.scaler.fitted:
            self.scaler.scale = np.maximum(self.scaler.scale, m)
        else:
            self.scaler.scale = np.where(m > 0, m, 1.0)

    @property
    def ready(self):
        return True

    def predict(self, s):
        x, single = _as_states(s)
        out = x[:, :N_OUT].copy()
        return out[0] if single else out

    def get_state(self):
        tensors = {} if self.inc_cov is None else {'inc_cov': self.inc_cov.copy()}
        return {'scaler': self.scaler.to_dict()}, tensors

    @classmethod
    def from_state(cls, config, tensors):
        _check_tensors(tensors, {'inc_cov': (N_OUT, N_OUT)} if 'inc_cov' in tensors else {})
        m = cls()
        m.scaler = _scaler_from_config(config)
        if 'inc_cov' in tensors:
            m.inc_cov = np.array(tensors['inc_cov'], dtype=float)
        return m


# ---------------------------------------------------------------------------------------------
# linear-in-the-parameters least squares: arx and poly3
# ---------------------------------------------------------------------------------------------
class _LeastSquares(Method):
    """
    Least squares ``y = Φ(x_norm) θ`` from accumulated normal equations ``A = ΦᵀΦ``, ``B = ΦᵀY``.

    ``fit`` and ``observe`` + ``update`` give the same solution. Ridge: ``(A/M + λ I') θ = B/M``
    with ``I'`` the identity without the constant term, i.e. λ is relative to the mean square of
    the (normalised, so O(1)) features.
    """

    increment: bool = False
    defaults = {'ridge': 0.0, 'warmup': 100}
    # Offline fit on measured data (learning/holdout.py): the ridge is chosen among RIDGES (and
    # ``ridge``) by the held-out score of the latest ``holdout_fraction`` of each run (one step and
    # ``select_steps`` rolled out), the increment shrunk toward persistence by the held-out factor,
    # then the chosen ridge is refitted on all the data; predictions are bounded to ``bound`` times
    # the training MaxAbs range (a polynomial outside its data explodes; no state ever gets there).
    # ``bootstrap``: fit the block-bootstrap parameter covariance after ``fit`` (False: the
    # independent-residual one; a pilot fit that only needs residuals)
    ROBUST = {
        'holdout_fraction': 0.15,
        'select_steps': 50,
        'shrink': True,
        'bound': 2.0,
        'bootstrap': True,
    }
    RIDGES = (1e-9, 1e-7, 1e-5, 1e-3, 1e-2, 1e-1)

    def __init__(self, seed: int = 0, **hyperparameters):
        super().__init__(seed=seed)
        hp = _with_defaults(self.name, dict(self.defaults, **self.ROBUST), hyperparameters)
        self.ridge = _hp(hp, 'ridge', 0.0, float)
        self.warmup = _hp(hp, 'warmup', 100, int)
        self.holdout_fraction = _hp(hp, 'holdout_fraction', 0.0, float)
        self.select_steps = _hp(hp, 'select_steps', 0, int)
        self.use_shrink = bool(hp['shrink'])
        self.bound = _hp(hp, 'bound', 0.0, float)
        self.use_bootstrap = bool(hp['bootstrap'])
        if (
            not (0.0 <= self.holdout_fraction < 0.9)
            or self.select_steps < 0
            or not self.bound >= 0
        ):
            raise MethodError(
                f'{self.name}: holdout_fraction must be in [0, 0.9), select_steps >= 0, bound >= 0'
            )
        self.shrink = np.ones(N_OUT)
        if not (self.ridge >= 0 and math.isfinite(self.ridge)):
            raise MethodError(f'{self.name}: ridge must be ≥ 0, got {self.ridge}')
        if self.warmup < 1:
            raise MethodError(f'{self.name}: warmup must be ≥ 1, got {self.warmup}')
        p = self.n_features
        self.A = np.zeros((p, p))
        self.B = np.zeros((p, N_OUT))
        self.C: Optional[np.ndarray] = np.zeros(
            (N_OUT, N_OUT)
        )  # sum of T T' (residual covariance)
        self.count = 0
        self._Pinv: Optional[np.ndarray] = None  # (A + M ridge I')^-1 and the residual covariance
        self._sigma: Optional[np.ndarray] = None
        self.theta: Optional[np.ndarray] = None
        # block-bootstrap parameter covariance of every output (normalised units; fitted by
        # ``fit``, None for a model learnt online or saved before it) and its block lengths
        self.boot_cov: Optional[np.ndarray] = None
        self.boot_lengths: Optional[List[int]] = None
        self._pending: List[Tuple[np.ndarray, np.ndarray]] = []

    # subclasses: feature map of normalised states
    n_features: int = 0

    def features(self, Xn: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _targets(self, S, Y):
        sc = self.scaler.scale[:N_OUT]
        return (Y - S[:, :N_OUT]) / sc if self.increment else Y / sc

    def _accumulate(self, S, Y):
        Phi = self.features(self.scaler.transform(S))
        T = self._targets(S, Y)
        self.A += Phi.T @ Phi
        self.B += Phi.T @ T
        if self.C is not None:
            self.C += T.T @ T
        self.count += S.shape[0]

    def _solve(self):
        if self.count == 0:
            return
        p = self.n_features
        reg = np.full(p, self.ridge)
        reg[0] = 0.0  # the constant term is not penalised
        A = self.A / self.count + np.diag(reg)
        B = self.B / self.count
        try:
            self.theta = np.linalg.solve(A, B)
        except np.linalg.LinAlgError:
            self.theta = np.linalg.lstsq(A, B, rcond=None)[0]
        self._Pinv = self._sigma = None

    # Predictive covariance of least squares (e.g. Ljung 1999, sec. 7.4 and 9.2; Montgomery, Peck &
    # Vining, *Introduction to Linear Regression Analysis*, sec. 3.5): for a new regressor phi,
    # Cov[y - theta' phi] = Sigma (1 + phi' (Phi' Phi + M ridge I')^-1 phi), with the residual
    # covariance Sigma = (T' T - B' theta - theta' B + theta' A theta) / (M - p) from the sums.
    # That parameter covariance takes the residuals as independent; after ``fit`` the
    # moving-block bootstrap's (learning/block_bootstrap.py) replaces it: Cov = Sigma +
    # diag_d(phi' C_d phi), C_d the bootstrap covariance of output d's coefficients.
    @property
    def has_uncertainty(self):
        return self.ready and self.C is not None and self.count > self.n_features

    def _ls_parts(self):
        if self._Pinv is None:
            p, M = self.n_features, self.count
            reg = np.full(p, self.ridge * M)
            reg[0] = 0.0
            Areg = self.A + np.diag(reg)
            try:
                Pinv = np.linalg.inv(Areg)
            except np.linalg.LinAlgError:
                Pinv = np.linalg.pinv(Areg)
            th = self.theta
            rss = self.C - self.B.T @ th - th.T @ self.B + th.T @ self.A @ th
            rss = 0.5 * (rss + rss.T)
            sig = rss / max(1, M - p)
            # never a negative variance from round-off
            w, V = np.linalg.eigh(sig)
            sig = (V * np.maximum(w, 1e-30)) @ V.T
            self._Pinv, self._sigma = 0.5 * (Pinv + Pinv.T), sig
        return self._Pinv, self._sigma

    def _predict_dist(self, s):
        if not self.has_uncertainty:
            raise MethodError(
                f'{self.name}: no predictive covariance (not fitted, too few samples, '
                'or a model saved before it was kept)'
            )
        x, single = _as_states(s)
        Pinv, sig = self._ls_parts()
        Phi = self.features(x / self.scaler.scale)
        y = Phi @ self.theta * self.scaler.scale[:N_OUT]
        if self.increment:
            y = y + x[:, :N_OUT]
        sc = self.scaler.scale[:N_OUT]
        if self.boot_cov is not None:
            from ship_ident.learning.block_bootstrap import predictive_covariance

            cov = predictive_covariance(sig, Phi, self.boot_cov, sc)
        else:
            lev = np.einsum('ij,jk,ik->i', Phi, Pinv, Phi)
            cov = (1.0 + lev)[:, None, None] * (sig * np.outer(sc, sc))[None]
        return (y[0], cov[0]) if single else (y, cov)

    def _fit_boot(self, Phi, Tn):
        """Fit :attr:`boot_cov` on the features and targets (in time order) it was fitted on."""
        from ship_ident.learning.block_bootstrap import BlockBootstrapError, parameter_covariance

        self.boot_cov = self.boot_lengths = None
        if self.C is None or self.theta is None or not self.use_bootstrap:
            return
        reg = np.full(self.n_features, self.ridge)
        reg[0] = 0.0
        try:
            cov, lengths = parameter_covariance(Phi, Tn, self.theta, reg, seed=self.seed)
        except BlockBootstrapError:
            return  # too few transitions: the independent-residual covariance
        self.boot_cov, self.boot_lengths = cov, [int(v) for v in lengths]

    def fit(self, S, S_next, budget_s=None, callback=None):
        from ship_ident.learning import holdout

        S, Y = check_transitions(S, S_next)
        self.scaler = _fit_scaler(S)
        self.shrink = np.ones(N_OUT)
        keep, held = holdout.split(S, Y, self.holdout_fraction)
        default = chosen = self.ridge
        scores = {}
        if held.any():
            self._restart(S[keep], Y[keep])
            for ridge in sorted({self.ridge, *self.RIDGES}):
                self.ridge = ridge
                self._solve()
                scores[ridge] = holdout.rollout_score(
                    self.predict, S[held], Y[held], self.scaler.scale, self.select_steps
                )['score']
            chosen = min(scores, key=scores.get)
            if scores[chosen] > scores[default] - holdout.MIN_GAIN:
                chosen = default  # the default unless another ridge clearly wins
            self.ridge = chosen
            self._solve()
            if self.use_shrink:
                self.shrink = holdout.shrink_factors(S[held], Y[held], self.predict(S[held]))
        self._restart(S, Y)
        self._solve()
        Phi, Tn = self.features(self.scaler.transform(S)), self._targets(S, Y)
        self._fit_boot(Phi, Tn)
        resid = Phi @ self.theta - Tn
        log = {
            'n_transitions': int(S.shape[0]),
            'train_rmse_target': [float(v) for v in np.sqrt(np.mean(resid**2, axis=0))],
            'condition_number': float(np.linalg.cond(self.A / self.count)),
            'ridge': chosen,
            'held_out': int(held.sum()),
            'holdout_scores': {f'{k:g}': v for k, v in scores.items()},
            'shrink': [float(x) for x in self.shrink],
            'bootstrap_block_lengths': self.boot_lengths,
        }
        if callback is not None:
            callback(dict(log, step=1))
        return log

    def _restart(self, S, Y):
        self.A[:] = 0.0
        self.B[:] = 0.0
        self.C = np.zeros((N_OUT, N_OUT))
        self.count = 0
        self._pending = []
        self._accumulate(S, Y)

    def observe(self, s, s_next):
        s = np.asarray(s, dtype=float).reshape(N_STATE)
        y = np.asarray(s_next, dtype=float).reshape(-1)[:N_OUT]
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(y))):
            raise MethodError('transition contains NaN or infinite values')
        # learning on after an offline fit: the bootstrap covariance was of the fitted
        # coefficients; the independent-residual one takes over
        self.boot_cov = self.boot_lengths = None
        if not self.scaler.fitted:
            self._pending.append((s, y))
            if len(self._pending) < self.warmup:
                return
            S = np.array([p[0] for p in self._pending])
            Y = np.array([p[1] for p in self._pending])
            self._pending = []
            self.scaler = _fit_scaler(S)
            self._accumulate(S, Y)
            return
        self._accumulate(s.reshape(1, -1), y.reshape(1, -1))

    def update(self, n_steps=1):
        self._solve()
        return {'n_transitions': self.count}

    @property
    def ready(self):
        return self.theta is not None and self.scaler.fitted

    def predict(self, s):
        if not self.ready:
            raise MethodError(f'{self.name}: predict called before the model was fitted')
        x, single = _as_states(s)
        sc = self.scaler.scale[:N_OUT]
        y = self.features(x / self.scaler.scale) @ self.theta * sc
        if self.increment:
            y = y + x[:, :N_OUT]
        if np.any(self.shrink != 1.0):
            y = x[:, :N_OUT] + self.shrink * (y - x[:, :N_OUT])
        if self.bound > 0:
            y = np.clip(y, -self.bound * sc, self.bound * sc)
        return y[0] if single else y

    def get_state(self):
        config = {
            'ridge': self.ridge,
            'warmup': self.warmup,
            'count': self.count,
            'scaler': self.scaler.to_dict(),
            'holdout_fraction': self.holdout_fraction,
            'select_steps': self.select_steps,
            'shrink': [float(x) for x in self.shrink],
            'bound': self.bound,
        }
        tensors = {'A': self.A.copy(), 'B': self.B.copy()}
        if self.C is not None:
            tensors['C'] = self.C.copy()
        if self.boot_cov is not None:
            tensors['boot_cov'] = self.boot_cov.copy()
            config['boot_block_lengths'] = list(self.boot_lengths)
        if self.theta is not None:
            tensors['theta'] = self.theta.copy()
        return config, tensors

    @classmethod
    def from_state(cls, config, tensors):
        if not isinstance(config, dict):
            raise MethodError(f'{cls.name}: config is not a mapping')
        m = cls(
            ridge=_hp(config, 'ridge', cls.defaults['ridge'], float),
            warmup=_hp(config, 'warmup', cls.defaults['warmup'], int),
            holdout_fraction=_hp(config, 'holdout_fraction', 0.0, float),
            select_steps=_hp(config, 'select_steps', 0, int),
            bound=_hp(config, 'bound', 0.0, float),
        )  # older models: no bound, no shrinkage
        m.scaler = _scaler_from_config(config)
        lam = np.asarray(config.get('shrink', [1.0] * N_OUT), dtype=float)
        if lam.shape != (N_OUT,) or not np.all((lam >= 0) & (lam <= 1)):
            raise MethodError(f'{cls.name}: shrink must be 3 numbers in [0, 1]')
        m.shrink = lam
        p = m.n_features
        expected = {'A': (p, p), 'B': (p, N_OUT)}
        if 'theta' in tensors:
            expected['theta'] = (p, N_OUT)
        if 'C' in tensors:
            expected['C'] = (N_OUT, N_OUT)
        if 'boot_cov' in tensors:
            expected['boot_cov'] = (N_OUT, p, p)
        _check_tensors(tensors, expected)
        from ship_ident.learning.block_bootstrap import load_state

        m.boot_cov, m.boot_lengths = load_state(cls.name, config, tensors, p)
        m.A = np.array(tensors['A'], dtype=float)
        m.B = np.array(tensors['B'], dtype=float)
        # a model saved before the residual sums were kept loads without uncertainty
        m.C = np.array(tensors['C'], dtype=float) if 'C' in tensors else None
        m.count = _hp(config, 'count', 0, int)
        m.theta = np.array(tensors['theta'], dtype=float) if 'theta' in tensors else None
        return m


@register
class ARX(_LeastSquares):
    """
    Linear ARX: ``s_norm(t+1) = Θᵀ [u, v, r, delta, 1]_norm``.

    Least squares, no ridge by default.
    """

    name = 'arx'
    increment = False
    n_features = 5
    defaults = {'ridge': 0.0, 'warmup': 100}
    ROBUST = dict(_LeastSquares.ROBUST, bound=0.0)  # linear: extrapolates without exploding

    def features(self, Xn):
        Xn = np.asarray(Xn, dtype=float)
        # constant first, as in poly_features (the unpenalised column)
        return np.concatenate([np.ones(Xn.shape[:-1] + (1,)), Xn], axis=-1)


@register
class Poly3(_LeastSquares):
    """
    Third-order polynomial (Abkowitz-type) model of the normalised increment, 35 terms.

    Ridge λ = 1e-9 relative to the O(1) mean square of the normalised features: enough to keep the
    normal equations solvable when a maneuver does not excite every monomial (in a zigzag u ≈ 1,
    so 1, u, u², u³ are nearly collinear; condition numbers reach 1e10–1e12), small enough to
    recover an exactly polynomial system to ~1e-7 (see test/learning/test_baselines.py).
    """

    name = 'poly3'
    increment = True
    n_features = 35
    defaults = {'ridge': 1e-9, 'warmup': 100}

    def features(self, Xn):
        return poly_features(Xn, 3)


# ---------------------------------------------------------------------------------------------
# neural baselines (torch for training, NumPy for prediction)
# ---------------------------------------------------------------------------------------------
def _activation_np(name):
    if name == 'tanh':
        return np.tanh
    if name == 'relu':
        return lambda z: np.maximum(z, 0.0)
    if name == 'silu':
        return lambda z: z / (1.0 + np.exp(-z))
    raise MethodError(f'unknown activation {name!r} (tanh, relu, silu)')


def _increment_sigma(S, Y, scale):
    d = (Y - S[:, :N_OUT]) / scale[:N_OUT]
    sd = np.std(d, axis=0)
    return np.where(sd > 1e-12, sd, 1.0)


class _Trainer:
    """Mini-batch Adam with cosine decay driven by max(step/max_steps, elapsed/budget_s)."""

    def __init__(self, params, lr, max_steps, budget_s):
        import torch

        self.torch = torch
        self.opt = torch.optim.Adam(params, lr=lr)
        self.lr0 = lr
        self.max_steps = max(1, int(max_steps))
        self.budget_s = None if budget_s is None else max(0.0, float(budget_s))
        self.t0 = time.perf_counter()
        self.step = 0

    def progress(self):
        p = self.step / self.max_steps
        if self.budget_s is not None:
            p = max(
                p, (time.perf_counter() - self.t0) / self.budget_s if self.budget_s > 0 else 1.0
            )
        return min(1.0, p)

    def set_lr(self):
        lr = 0.5 * self.lr0 * (1.0 + math.cos(math.pi * self.progress()))
        for g in self.opt.param_groups:
            g['lr'] = lr
        return lr


class _NeuralBase(Method):
    defaults: dict = {}

    def __init__(self, seed: int = 0, **hyperparameters):
        super().__init__(seed=seed)
        self.hp = _with_defaults(self.name, self.defaults, hyperparameters)
        self.weights: Dict[str, np.ndarray] = {}
        self.sigma = None  # per-DOF std of the normalised increment (residual units)

    @property
    def ready(self):
        return bool(self.weights) and self.scaler.fitted

    def fit(self, S, S_next, budget_s=None, callback=None):
        """Train with torch on one thread (the machine is shared; the networks are small)."""
        import torch

        old = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._fit(S, S_next, budget_s=budget_s, callback=callback)
        finally:
            torch.set_num_threads(old)

    def _hp_int(self, k, lo=1):
        v = _hp(self.hp, k, self.defaults[k], int)
        if v < lo:
            raise MethodError(f'{self.name}: {k} must be ≥ {lo}, got {v}')
        return v

    def _hp_float(self, k, lo=0.0):
        v = _hp(self.hp, k, self.defaults[k], float)
        if not (math.isfinite(v) and v > lo):
            raise MethodError(f'{self.name}: {k} must be > {lo}, got {v}')
        return v

    def _loop_hp(self):
        """
        Return the training loop's hyperparameters, checked.

        (lr, batch_size, max_steps, log_every).
        """
        return (
            self._hp_float('lr'),
            self._hp_int('batch_size'),
            self._hp_int('max_steps'),
            self._hp_int('log_every'),
        )

    def _train(self, modules, params, forward, X, T, loop_hp, budget_s, callback):
        """
        Fit ``forward(X[idx]) ≈ T[idx]`` by mini-batch MSE; returns the training log.

        The loop shared by the neural baselines: batches drawn with a generator seeded with
        ``self.seed``, Adam with cosine decay (:class:`_Trainer`), the loss logged at step 1 and
        every ``log_every`` steps; ``callback`` gets each logged point after the weights are
        exported (``self._export(modules)``), and the final weights are exported at the end.
        ``loop_hp`` is :meth:`_loop_hp`.
        """
        import torch

        lr, bs, max_steps, log_every = loop_hp
        gen = torch.Generator().manual_seed(self.seed)
        tr = _Trainer(params, lr, max_steps, budget_s)
        M = X.shape[0]
        log = {'steps': 0, 'loss': []}
        while tr.progress() < 1.0:
            lr_now = tr.set_lr()
            idx = torch.randint(0, M, (min(bs, M),), generator=gen)
            loss = torch.mean((forward(X[idx]) - T[idx]) ** 2)
            tr.opt.zero_grad()
            loss.backward()
            tr.opt.step()
            tr.step += 1
            if tr.step % log_every == 0 or tr.step == 1:
                loss_v = loss.item()
                log['loss'].append([tr.step, loss_v])
                if callback is not None:
                    self._export(modules)
                    callback(
                        {
                            'step': tr.step,
                            'elapsed_s': time.perf_counter() - tr.t0,
                            'loss': loss_v,
                            'lr': lr_now,
                        }
                    )
        self._export(modules)
        log['steps'] = tr.step
        log['wall_s'] = time.perf_counter() - tr.t0
        return log

    def _check_ready(self):
        if not self.ready:
            raise MethodError(f'{self.name}: predict called before the model was fitted')

    def get_state(self):
        config = dict(self.hp, scaler=self.scaler.to_dict(), seed=self.seed)
        tensors = {k: v.copy() for k, v in self.weights.items()}
        if self.sigma is not None:
            tensors['sigma'] = np.asarray(self.sigma, dtype=float).copy()
        return config, tensors

    @classmethod
    def from_state(cls, config, tensors):
        if not isinstance(config, dict):
            raise MethodError(f'{cls.name}: config is not a mapping')
        hp = {k: config[k] for k in cls.defaults if k in config}
        m = cls(seed=_hp(config, 'seed', 0, int), **hp)
        m.scaler = _scaler_from_config(config)
        _check_tensors(tensors, m._tensor_shapes())
        m.sigma = np.array(tensors['sigma'], dtype=float)
        m.weights = {k: np.array(v, dtype=float) for k, v in tensors.items() if k != 'sigma'}
        return m


@register
class MLP(_NeuralBase):
    """
    Supervised MLP on the increment (residual head): the supervised ceiling of the agent's network.

    Input: normalised state (4); hidden: ``layers`` × ``width`` (2 × 128, the actor's FC width of
    Zhu et al. 2023, sec. 3.3); output: ``Δs_norm / σΔ`` (3). Loss: MSE. Adam, lr 1e-3 (Kingma &
    Ba 2015) decayed by a cosine to 0 (Loshchilov & Hutter 2017) over ``max_steps`` or
    ``budget_s``, whichever ends first; batch 256.
    """

    name = 'mlp'
    defaults = {
        'width': 128,
        'layers': 2,
        'activation': 'tanh',
        'lr': 1e-3,
        'batch_size': 256,
        'max_steps': 20000,
        'log_every': 500,
    }

    def _forward_np(self, xn):
        act = _activation_np(self.hp['activation'])
        h = xn
        n = self._hp_int('layers')
        for i in range(n):
            h = act(h @ self.weights[f'W{i}'].T + self.weights[f'b{i}'])
        return h @ self.weights[f'W{n}'].T + self.weights[f'b{n}']

    def _fit(self, S, S_next, budget_s=None, callback=None):
        import torch

        S, Y = check_transitions(S, S_next)
        width, layers = self._hp_int('width'), self._hp_int('layers')
        loop_hp = self._loop_hp()
        _activation_np(self.hp['activation'])
        self.scaler = _fit_scaler(S)
        self.sigma = _increment_sigma(S, Y, self.scaler.scale)
        X = torch.as_tensor(S / self.scaler.scale, dtype=torch.float32)
        T = torch.as_tensor(
            (Y - S[:, :N_OUT]) / self.scaler.scale[:N_OUT] / self.sigma, dtype=torch.float32
        )
        torch.manual_seed(self.seed)
        act = {'tanh': torch.nn.Tanh, 'relu': torch.nn.ReLU, 'silu': torch.nn.SiLU}[
            self.hp['activation']
        ]
        mods, d = [], N_STATE
        for _ in range(layers):
            mods += [torch.nn.Linear(d, width), act()]
            d = width
        mods.append(torch.nn.Linear(d, N_OUT))
        net = torch.nn.Sequential(*mods)
        return self._train(net, net.parameters(), net, X, T, loop_hp, budget_s, callback)

    def _export(self, net):
        lin = [m for m in net if hasattr(m, 'weight')]
        self.weights = {}
        for i, m in enumerate(lin):
            self.weights[f'W{i}'] = m.weight.detach().numpy().astype(np.float64).copy()
            self.weights[f'b{i}'] = m.bias.detach().numpy().astype(np.float64).copy()

    def predict(self, s):
        self._check_ready()
        x, single = _as_states(s)
        sc = self.scaler.scale
        y = x[:, :N_OUT] + self._forward_np(x / sc) * (self.sigma * sc[:N_OUT])
        return y[0] if single else y

    def _tensor_shapes(self):
        width, layers = self._hp_int('width'), self._hp_int('layers')
        _activation_np(self.hp['activation'])
        expected = {'sigma': (N_OUT,)}
        d = N_STATE
        for i in range(layers):
            expected[f'W{i}'] = (width, d)
            expected[f'b{i}'] = (width,)
            d = width
        expected[f'W{layers}'] = (N_OUT, d)
        expected[f'b{layers}'] = (N_OUT,)
        return expected


@register
class LSTM(_NeuralBase):
    """
    LSTM baseline in the style of Jiang et al. (2022), the comparison of Zhu et al. (2023).

    Input: the last ``context_length`` normalised states [u, v, r, delta] (10 by default);
    one LSTM layer of ``hidden`` units (64) and a linear head to the next [u, v, r]. With
    ``residual=True`` (default) the head predicts the increment over the last state in units of
    its training standard deviation (as ``mlp``), otherwise the normalised next state itself (the
    plain form of Jiang et al.). MSE loss, Adam lr 1e-3 with cosine decay, batch 128.

    ``fit`` rebuilds the histories from the transition array (rows where ``S[i+1] == S_next[i]``
    belong to one time series, :func:`contiguous_segments`); the first windows of a series are
    padded with its first state, as a live predictor would be at start-up.
    """

    name = 'lstm'
    defaults = {
        'context_length': 10,
        'hidden': 64,
        'residual': True,
        'lr': 1e-3,
        'batch_size': 128,
        'max_steps': 6000,
        'log_every': 250,
    }

    def __init__(self, seed: int = 0, **hyperparameters):
        super().__init__(seed=seed, **hyperparameters)
        self.context_length = self._hp_int('context_length')
        self.hp['residual'] = bool(self.hp['residual'])

    def _fit(self, S, S_next, budget_s=None, callback=None):
        import torch

        S, Y = check_transitions(S, S_next)
        L, H = self.context_length, self._hp_int('hidden')
        loop_hp = self._loop_hp()
        residual = self.hp['residual']
        self.scaler = _fit_scaler(S)
        sc = self.scaler.scale
        self.sigma = _increment_sigma(S, Y, sc) if residual else np.ones(N_OUT)
        Xw = np.concatenate([windows(S[a:b], L) for a, b in contiguous_segments(S, Y)]) / sc
        if residual:
            Tn = (Y - S[:, :N_OUT]) / sc[:N_OUT] / self.sigma
        else:
            Tn = Y / sc[:N_OUT]
        X = torch.as_tensor(Xw, dtype=torch.float32)
        T = torch.as_tensor(Tn, dtype=torch.float32)
        torch.manual_seed(self.seed)
        lstm = torch.nn.LSTM(N_STATE, H, batch_first=True)
        head = torch.nn.Linear(H, N_OUT)
        params = list(lstm.parameters()) + list(head.parameters())

        def forward(xb):
            out, _ = lstm(xb)
            return head(out[:, -1])

        return self._train((lstm, head), params, forward, X, T, loop_hp, budget_s, callback)

    def _export(self, modules):
        lstm, head = modules

        def g(t):
            return t.detach().numpy().astype(np.float64).copy()

        self.weights = {
            'W_ih': g(lstm.weight_ih_l0),
            'W_hh': g(lstm.weight_hh_l0),
            'b': g(lstm.bias_ih_l0) + g(lstm.bias_hh_l0),
            'W_out': g(head.weight),
            'b_out': g(head.bias),
        }

    def _forward_np(self, xw):
        """
        Run the NumPy LSTM over (N, L, 4); return (N, 3).

        Gate order i, f, g, o as torch.nn.LSTM.
        """
        W_ih, W_hh, b = self.weights['W_ih'], self.weights['W_hh'], self.weights['b']
        H = W_hh.shape[1]
        N = xw.shape[0]
        h = np.zeros((N, H))
        c = np.zeros((N, H))
        gx = xw @ W_ih.T + b  # (N, L, 4H)
        for k in range(xw.shape[1]):
            z = gx[:, k] + h @ W_hh.T
            i = 1.0 / (1.0 + np.exp(-z[:, :H]))
            f = 1.0 / (1.0 + np.exp(-z[:, H: 2 * H]))
            gg = np.tanh(z[:, 2 * H: 3 * H])
            o = 1.0 / (1.0 + np.exp(-z[:, 3 * H:]))
            c = f * c + i * gg
            h = o * np.tanh(c)
        return h @ self.weights['W_out'].T + self.weights['b_out']

    def predict(self, s):
        self._check_ready()
        x, single = _as_states(s, self.context_length)
        sc = self.scaler.scale
        out = self._forward_np(x / sc)
        if self.hp['residual']:
            y = x[:, -1, :N_OUT] + out * (self.sigma * sc[:N_OUT])
        else:
            y = out * sc[:N_OUT]
        return y[0] if single else y

    def _tensor_shapes(self):
        H = self._hp_int('hidden')
        return {
            'W_ih': (4 * H, N_STATE),
            'W_hh': (4 * H, H),
            'b': (4 * H,),
            'W_out': (N_OUT, H),
            'b_out': (N_OUT,),
            'sigma': (N_OUT,),
        }
