"""
Predictive uncertainty of the next [u, v, r]: ensembles, held-out recalibration, online tracking.

Every method behind :class:`ship_ident.learning.base.Method` can give ``predict_dist(s) -> (mean,
cov)``; where the covariance comes from:

==========================  ===================================================================
method                      covariance of the next [u, v, r]
==========================  ===================================================================
``arx``, ``poly3``          least squares: ``Sigma + diag_d(phi' C_d phi)``, Sigma the residual
                            covariance, C_d the moving-block bootstrap covariance of output d's
                            coefficients (block_bootstrap.py: the residuals of a manoeuvre are
                            serially dependent); ``Sigma (1 + phi' (Phi' Phi + M ridge I')^-1
                            phi)`` for a model learnt online or saved before (baselines.py)
``rls``                     the same after an offline fit (C_d of the forgetting-weighted fit);
                            online ``Sigma (1 + phi' P phi)`` with RLS's own P and a
                            forgetting-weighted Sigma of the normalised a-priori errors (rls.py)
``persistence``             the covariance of the training increments
``per-ddpg`` (``ddpg``,     :class:`Ensemble`: K members of the method (default 5), each trained on
``per-ddpg-faithful``),     a moving-block bootstrap resample of the transitions (Künsch 1989)
``mlp``, ``lstm``           with its own seed and the full budget; the epistemic part is the
                            members' spread (Lakshminarayanan et al. 2017, "deep ensembles"), the
                            noise part the members' mean residual covariance on their training
                            data
==========================  ===================================================================

Recalibration (:func:`calibrate`): on held-out transitions (by default the last 20 % of every
training slice, in time order, which the model never saw), the per-DOF variance scale ``c_d =
(q_d / z_0.975)^2`` with ``q_d`` the split-conformal 95 % quantile of the normalised residual
``|y_d - mean_d| / std_d`` (Vovk et al. 2005; Lei et al. 2018, Angelopoulos & Bates 2021): the
calibrated central 95 % interval then covers 95 % of exchangeable held-out samples. It targets the
interval the users ask for (95 %) rather than the variance (which heavy tails and autocorrelated
model error inflate), and it keeps the Gaussian form for the covariance topics and the bands. By
default the scale only widens (``widen_only``: ``c_d >= 1``): the held-out part is the latest
stretch of the training run, and a quiet stretch would narrow an interval that other manoeuvres
then exceed (measured: KVLCC2 u, the USV bag's r; docs/uncertainty.md "Widen only").

Online (:class:`ResidualCovariance`, :class:`CoverageWindow`): the identifier node's agent learns
in a worker process and has no ensemble; its covariance is the exponentially weighted covariance of
its own recent one-step errors (each judged before its outcome was known), and every predictor's 95
% coverage and mean predicted std are kept over the diagnostics window.

Serving stays torch-free: an ensemble of ``per-ddpg`` or ``mlp`` members predicts with one stacked
NumPy forward pass of all K networks (``(K, in, out)`` weights, one matmul per layer); one state of
a ``per-ddpg`` ensemble with its center takes one fused pass (:class:`_OneState`).
"""

from __future__ import annotations

import math
import time
from collections import deque
from statistics import NormalDist
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ship_ident.learning.base import Method, MethodError, make_method, method_class
from ship_ident.learning.block_bootstrap import moving_block_indices
from ship_ident.learning.numpy_nets import ACTIVATION_FNS
from ship_ident.learning.per_ddpg import ACTION_DIM, N_BASE, base_features
from ship_ident.learning.scaler import MaxAbsScaler, ScalerError

N_OUT = 3
DEFAULT_K = 5
# methods that get their uncertainty from an ensemble (the others have an analytic one)
ENSEMBLE_METHODS = ('per-ddpg', 'per-ddpg-faithful', 'ddpg', 'mlp', 'lstm')
ENSEMBLE_FORMAT = 1
DEFAULT_CALIBRATION_FRACTION = 0.2


def z_value(level: float) -> float:
    """Half-width of the central ``level`` interval of N(0, 1) (1.95996 for 0.95)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f'level must be in (0, 1), got {level}')
    return NormalDist().inv_cdf(0.5 + 0.5 * level)


Z95 = z_value(0.95)


def default_ensemble_size(method: str) -> int:
    """
    Return the K of :class:`Ensemble` a method is trained with by default.

    0: the method's own analytic covariance.
    """
    return DEFAULT_K if method in ENSEMBLE_METHODS else 0


# ---------------------------------------------------------------------------------------------
# the ensemble
# ---------------------------------------------------------------------------------------------
class _Stack:
    """
    All members' forward passes as one batched NumPy computation (K, N, 3).

    Layers ``W[l]`` (K, in, out), ``b[l]`` (K, 1, out), an activation between layers, an optional
    sigmoid/tanh head, an output factor ``mul`` (K, 1, 3) or None and ``residual`` (add s[:3]);
    ``base`` None or the members' least-squares base models (per_ddpg ``base_terms``): their
    coefficients on the SI terms (K, N_BASE, 3), the scales folded in; added to the output.
    """

    def __init__(self, W, b, act, head, mul, residual, base=None, float32_weights=False):
        self.W, self.b, self.act, self.head, self.mul, self.residual = (
            W,
            b,
            act,
            head,
            mul,
            residual,
        )
        self.base = base
        # the hidden-to-hidden weights are float32 values (trained and saved so): see _OneState
        self.float32_weights = float32_weights

    def first(self, k: int) -> '_Stack':
        """Return the stack of the first ``k`` members (views of the same arrays)."""
        return _Stack(
            [w[:k] for w in self.W],
            [b[:k] for b in self.b],
            self.act,
            self.head,
            None if self.mul is None else self.mul[:k],
            self.residual,
            None if self.base is None else self.base[:k],
            self.float32_weights,
        )

    def __call__(self, x2: np.ndarray) -> np.ndarray:
        """
        Run every member on every row: x2 (N, 4) -> (K, N, 3).

        With x2 (K, n, 4), member k runs on its own rows x2[k] -> (K, n, 3).
        """
        h = x2
        n = len(self.W) - 1
        for i in range(n):
            h = np.matmul(h, self.W[i])
            h += self.b[i]
            h = self.act(h)
        z = np.matmul(h, self.W[n])
        z += self.b[n]
        if self.head == 'sigmoid_tanh':
            z[..., 0] *= 0.5
            np.tanh(z, out=z)
            z[..., 0] = 0.5 * (1.0 + z[..., 0])
        if self.mul is not None:
            z *= self.mul
        if self.base is not None:
            z += np.matmul(base_features(x2), self.base)
        if self.residual:
            z += x2[..., :N_OUT]
        return z


class _OneState:
    """
    The predictive distribution of one state from a stack of K members and the center (last).

    The single-state P-time of serving (``benchmarks/uncertainty.py --only ptime``), for the
    residual parameterisation with a linear head (the default ``per-ddpg``), in one fused pass:

    - the base's terms of the state (:func:`per_ddpg.base_features`: the state first, 1 last)
      times one matrix give every network's first layer and every output's part that is linear in
      the state (its least-squares base, the residual ``s[:3]`` and the last layer's bias);
    - the members' hidden-to-hidden layers run in float32, their weights' own precision (trained
      and saved as float32): six float64 128 × 128 layers are 0.8 MB, more than a core's L2 cache
      here (512 KB), and that layer was half the time. The center's run in float64, so the mean is
      the center's own ``predict`` to rounding; the covariance is the batch path's to about 1e-5
      relative (test/learning/test_uncertainty.py);
    - the variance scale is folded into the members' outputs and the noise part:
      ``diag(d) (Zᵀ M Z + N) diag(d) = (Z d)ᵀ M (Z d) + N'`` with M the centring over K - 1.
    """

    def __init__(self, st: _Stack, k: int, noise_cov: np.ndarray, var_scale):
        n = len(st.W) - 1
        h = st.W[0].shape[2]
        k1 = k + 1
        self.k, self.h, self.act = k, h, st.act
        self.d = np.ones(N_OUT) if var_scale is None else np.sqrt(np.asarray(var_scale, float))
        first = np.zeros((N_BASE, k1 * h))
        first[:4] = st.W[0].transpose(1, 0, 2).reshape(4, k1 * h)
        first[N_BASE - 1] = st.b[0].reshape(k1 * h)
        lin = np.zeros((N_BASE, k1, N_OUT))
        if st.base is not None:
            lin += st.base.transpose(1, 0, 2)
        lin[range(N_OUT), :, range(N_OUT)] += 1.0  # + s[:3]
        lin[N_BASE - 1] += st.b[n][:, 0]
        lin[:, :k] *= self.d  # the members' outputs, scaled
        self.A = np.concatenate([first, lin.reshape(N_BASE, k1 * N_OUT)], axis=1)
        self.mid32 = [
            (st.W[i][:k].astype(np.float32), st.b[i][:k].astype(np.float32)) for i in range(1, n)
        ]
        self.mid64 = [(st.W[i][k], st.b[i][k, 0]) for i in range(1, n)]
        dtype = np.float32 if self.mid32 else np.float64
        self.W_members = (st.W[n][:k] * self.d).astype(dtype)  # (k, h, 3)
        self.W_center = st.W[n][k]  # (h, 3)
        self.M = (np.eye(k) - 1.0 / k) / (k - 1)
        self.noise = noise_cov * np.outer(self.d, self.d)
        self.key = (noise_cov, var_scale)

    @staticmethod
    def fits(st: Optional[_Stack], k: int) -> bool:
        """Whether a stack with a center can take this path."""
        return (
            st is not None
            and k >= 2
            and st.float32_weights
            and st.mul is None
            and st.head in (None, 'linear')
            and st.residual
        )

    def __call__(self, x: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        k, h = self.k, self.h
        nh = (k + 1) * h
        o = base_features(x) @ self.A
        a = self.act(o[:nh])
        hm = a[: k * h].reshape(k, 1, h)
        hc = a[k * h:]
        if self.mid32:
            hm = hm.astype(np.float32)
        for (W, b), (Wc, bc) in zip(self.mid32, self.mid64):
            hm = np.matmul(hm, W)
            hm += b
            hm = self.act(hm)
            hc = hc @ Wc
            hc += bc
            hc = self.act(hc)
        zs = np.matmul(hm, self.W_members).reshape(k, N_OUT)  # the members, times d
        zs = zs + o[nh: nh + k * N_OUT].reshape(k, N_OUT)
        mean = hc @ self.W_center
        mean += o[nh + k * N_OUT:]
        cov = zs.T @ (self.M @ zs)
        cov += self.noise
        return mean, cov


def _stack_members(members: Sequence[Method]) -> Optional[_Stack]:
    """Return a :class:`_Stack` of per-ddpg-family or mlp members, or None (generic loop used)."""
    if not members:
        return None
    first = members[0]
    if all(hasattr(m, '_si_predictor') for m in members):  # the per-ddpg family
        if any(getattr(m, 'base_lo', None) is not None for m in members):
            return None  # an online base clips its inputs: each member's own predict
        acts = [m._si_predictor() for m in members]  # also folds each base into m._base_si_W
        heads = {a.head for a in acts}
        params = {m.hp.parameterisation for m in members}
        activations = {a.activation for a in acts}
        if (
            len(heads) != 1
            or len(params) != 1
            or len(activations) != 1
            or len({len(a.W) for a in acts}) != 1
        ):
            return None
        absolute = params == {'absolute'}
        W = [np.stack([a.W[i] for a in acts]) for i in range(len(acts[0].W))]
        b = [np.stack([a.b[i] for a in acts])[:, None, :] for i in range(len(acts[0].W))]
        mul = np.stack([m._out_scale for m in members])[:, None, :] if absolute else None
        act = ACTIVATION_FNS[activations.pop()]
        base = None
        if any(m._base_si_W is not None for m in members):
            base = np.stack(
                [
                    m._base_si_W if m._base_si_W is not None else np.zeros((N_BASE, ACTION_DIM))
                    for m in members
                ]
            )
        return _Stack(
            W, b, act, heads.pop(), mul, residual=not absolute, base=base, float32_weights=True
        )
    if all(getattr(m, 'name', '') == 'mlp' for m in members):
        from ship_ident.learning.baselines import _activation_np

        if (
            len({m.hp['activation'] for m in members}) != 1
            or len({m.hp['layers'] for m in members}) != 1
        ):
            return None
        act = _activation_np(first.hp['activation'])
        n = int(first.hp['layers'])
        W, b = [], []
        for i in range(n + 1):
            Wi, bi = [], []
            for m in members:
                w = m.weights[f'W{i}'].T.copy()
                bb = m.weights[f'b{i}'].copy()
                if i == 0:
                    w = w / m.scaler.scale[:, None]
                if i == n:
                    c = m.sigma * m.scaler.scale[:N_OUT]
                    w, bb = w * c[None, :], bb * c
                Wi.append(w)
                bi.append(bb)
            W.append(np.stack(Wi))
            b.append(np.stack(bi)[:, None, :])
        return _Stack(W, b, act, None, None, residual=True)
    return None


class Ensemble(Method):
    """
    K members of one method; mean = the center's, covariance = the members' spread + noise.

    ``bootstrap``: each member learns from a moving-block resample of the transitions (Künsch
    1989: whole blocks of consecutive transitions drawn with replacement, so that a member misses
    whole stretches of the manoeuvre, not single samples its neighbours stand in for), the block
    length chosen by :func:`pilot_block_length`; sequence models (``context_length`` > 1) need
    whole histories and differ by seed only. ``center`` (with resampled members): one more model
    of the method, fitted on all the transitions, gives the point prediction (``predict`` and the
    mean of ``predict_dist``): as the bootstrap estimates the variance of the full-data fit, and
    because block-resampled members each miss whole stretches, their mean predicts worse
    (measured, docs/uncertainty.md); without a center the mean is the members'. ``budget_s`` is
    each model's (T-time K (+ 1) times that of one model; measured: the mean of members trained on
    budget_s / K each predicts much worse than one model trained on budget_s,
    docs/uncertainty.md); ``split_budget=True`` splits it evenly instead. Without a budget every
    member uses the method's own default budget (divided by K when split), or its own stopping
    rule (``max_steps``) when it has none.
    """

    def __init__(
        self,
        base: str,
        k: int = DEFAULT_K,
        seed: int = 0,
        bootstrap: bool = True,
        split_budget: bool = False,
        center: bool = True,
        **hyperparameters,
    ):
        super().__init__(seed=seed)
        try:
            k = int(k)
        except (TypeError, ValueError):
            raise MethodError(f'ensemble size must be an integer, got {k!r}') from None
        if not 1 <= k <= 64:
            raise MethodError(f'ensemble size must be in [1, 64], got {k}')
        self.base = str(base)
        self.name = self.base
        self.k = k
        self.bootstrap = bool(bootstrap)
        self.split_budget = bool(split_budget)
        self.use_center = bool(center)
        self.center: Optional[Method] = None  # fitted on all transitions: the point prediction
        self.hyperparameters = dict(hyperparameters)
        self.members: List[Method] = [
            make_method(self.base, seed=self.member_seed(i), **hyperparameters) for i in range(k)
        ]
        self.context_length = int(getattr(self.members[0], 'context_length', 1) or 1)
        self.noise_cov: Optional[np.ndarray] = None  # SI (3, 3)
        self.block_length: Optional[int] = None  # of the members' resamples (fit)
        self._stack: Optional[_Stack] = None
        self._stack_c: Optional[_Stack] = None  # the members and the center (last)
        self._stack_built = False

    def member_seed(self, i: int) -> int:
        """
        Return the seed of member ``i``.

        Member 0 has the ensemble's seed (K = 1 is the plain method); the others are spread out.
        """
        return self.seed + 7919 * i

    # -- learning --------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return (
            all(m.ready for m in self.members)
            and (self.center is None or self.center.ready)
            and self.scaler.fitted
        )

    def _invalidate(self):
        self._stack = self._stack_c = None
        self._stack_built = False
        self._one, self._one_ok = None, False

    def fit(self, S, S_next, budget_s=None, callback=None):
        S = np.asarray(S, dtype=float)
        S_next = np.asarray(S_next, dtype=float)
        if (
            S.ndim != 2
            or S.shape[1] != 4
            or S_next.ndim != 2
            or S_next.shape[0] != S.shape[0]
            or S_next.shape[1] < N_OUT
        ):
            raise MethodError(
                f'{self.name}: transitions must be (M, 4) -> (M, 4), '
                f'got {S.shape} -> {S_next.shape}'
            )
        if S.shape[0] == 0 or not (
            np.all(np.isfinite(S)) and np.all(np.isfinite(S_next[:, :N_OUT]))
        ):
            raise MethodError(f'{self.name}: no transitions, or NaN / infinite values in them')
        try:
            self.scaler = MaxAbsScaler().fit(S)
        except ScalerError as exc:
            raise MethodError(str(exc)) from None
        M = S.shape[0]
        rng = np.random.default_rng(self.seed)
        per_budget = None
        resample = self.bootstrap and self.k > 1 and self.context_length == 1
        with_center = resample and self.use_center
        share = self.k + int(with_center) if self.split_budget else 1
        if budget_s is not None:
            per_budget = float(budget_s) / share
        else:
            own = getattr(getattr(self.members[0], 'hp', None), 'budget_s', None)
            if isinstance(own, (int, float)) and not isinstance(own, bool):
                per_budget = float(own) / share
        logs, second = [], np.zeros((N_OUT, N_OUT))
        t0 = time.perf_counter()
        self.block_length = pilot_block_length(S, S_next) if resample else None
        for i, m in enumerate(self.members):
            if resample:
                idx = np.sort(moving_block_indices(M, self.block_length, rng))  # time order
            else:
                idx = np.arange(M)
            logs.append(self._fit_model(m, S[idx], S_next[idx], per_budget, callback, i))
            e = self._member_predict(m, S, S_next)[idx] - S_next[idx, :N_OUT]
            second += e.T @ e / max(1, e.shape[0])
        self.noise_cov = second / self.k
        self.center, center_log = None, None
        if with_center:
            # the point prediction comes from a model of all the transitions, the spread from the
            # resampled members (as the bootstrap estimates the variance of the full-data fit)
            self.center = make_method(
                self.base, seed=self.member_seed(self.k), **self.hyperparameters
            )
            center_log = self._fit_model(self.center, S, S_next, per_budget, callback, 'center')
        self._invalidate()
        return {
            'center': center_log,
            'ensemble': {
                'k': self.k,
                'bootstrap': self.bootstrap,
                'block_length': self.block_length,
                'split_budget': self.split_budget,
                'member_budget_s': per_budget,
                'wall_s': time.perf_counter() - t0,
            },
            'members': logs,
        }

    def _fit_model(self, m: Method, S, S_next, budget, callback, label) -> dict:
        """Fit member ``label`` (an index) or the ``'center'``; return its log."""
        if hasattr(m, '_torch_nets'):
            m._torch_nets()  # import torch and build the networks outside the model's budget
        cb = None if callback is None else (lambda info: callback(dict(info, member=label)))
        log = m.fit(S, S_next, budget_s=budget, callback=cb)
        if not m.ready:
            what = 'center' if label == 'center' else f'member {label}'
            raise MethodError(
                f'{self.name}: ensemble {what} did not learn within its budget of {budget} s'
            )
        return log

    def _member_predict(self, m: Method, S: np.ndarray, S_next: np.ndarray) -> np.ndarray:
        """Return one member's one-step predictions of transitions (windows: sequence models)."""
        if self.context_length == 1:
            return np.asarray(m.predict(S), dtype=float)
        from ship_ident.learning.baselines import contiguous_segments, windows

        W = np.concatenate(
            [windows(S[a:b], self.context_length) for a, b in contiguous_segments(S, S_next)]
        )
        return np.asarray(m.predict(W), dtype=float)

    def observe(self, s, s_next):
        for m in self._models():
            m.observe(s, s_next)
        if not self.scaler.fitted and self.members[0].scaler.fitted:
            self.scaler = MaxAbsScaler(self.members[0].scaler.scale)

    def update(self, n_steps=1):
        stats = [m.update(n_steps) for m in self._models()]
        self._invalidate()
        return stats[0] if stats else {}

    def _models(self) -> List[Method]:
        """Return the members, then the center when there is one."""
        return self.members + ([self.center] if self.center is not None else [])

    # -- prediction ------------------------------------------------------------------------------
    def _build_stacks(self):
        if not self._stack_built:
            st = _stack_members(self._models()) if self.context_length == 1 else None
            if st is not None and self.center is not None:
                self._stack_c, self._stack = st, st.first(self.k)
            else:
                self._stack_c, self._stack = None, st
            self._one = None
            self._one_ok = self.center is not None and _OneState.fits(self._stack_c, self.k)
            self._stack_built = True

    def _all(self, s, with_center: bool = False) -> Tuple[np.ndarray, bool]:
        """
        Return (member predictions (K, N, 3), was_single).

        ``with_center``: (K + 1, N, 3), the center's last (when there is one).
        """
        s = np.asarray(s, dtype=float)
        single = s.ndim == (1 if self.context_length == 1 else 2)
        x2 = s[None] if single else s
        self._build_stacks()
        models = self._models() if with_center else self.members
        st = self._stack_c if with_center and self.center is not None else self._stack
        if st is not None:
            if x2.ndim != 2 or x2.shape[1] != 4:
                raise MethodError(
                    f'{self.name}: predict takes a state (4,) or a batch (N, 4), got {s.shape}'
                )
            return st(x2), single
        return (
            np.stack([np.asarray(m.predict(x2), dtype=float).reshape(-1, N_OUT) for m in models]),
            single,
        )

    def _mean_and_members(self, s):
        """(point prediction (N, 3), member predictions (K, N, 3), was_single)."""
        Z, single = self._all(s, with_center=True)
        if self.center is not None:
            return Z[-1], Z[:-1], single
        return Z.mean(axis=0), Z, single

    def own_member_predictions(self, X: np.ndarray) -> np.ndarray:
        """
        Return member k's predictions of its own states: X (K, n, 4) -> (K, n, 3).

        Used for trajectory sampling.
        """
        X = np.asarray(X, dtype=float)
        self._build_stacks()
        if self._stack is not None:
            return self._stack(X)
        return np.stack(
            [
                np.asarray(m.predict(X[k]), dtype=float).reshape(-1, N_OUT)
                for k, m in enumerate(self.members)
            ]
        )

    def member_predictions(self, s) -> np.ndarray:
        """Every member's prediction: (K, 3) for one state, (K, N, 3) for a batch."""
        Z, single = self._all(s)
        return Z[:, 0] if single else Z

    def predict(self, s):
        if not self.ready:
            raise MethodError(f'{self.name}: predict called before the ensemble was fitted')
        if self.center is not None:
            return self.center.predict(s)
        mean, _, single = self._mean_and_members(s)
        return mean[0] if single else mean

    @property
    def has_uncertainty(self) -> bool:
        return self.ready and self.noise_cov is not None

    def noise_covariance(self) -> np.ndarray:
        """Return the noise part of every prediction's covariance (SI, 3 × 3, calibrated)."""
        return self.calibrated(self.noise_cov)

    def predict_dist(self, s):
        """
        Predict as :meth:`Method.predict_dist`.

        One state of a ``per-ddpg`` ensemble with its center takes one fused pass
        (:class:`_OneState`: the single-state P-time of serving); anything else the batch path.
        """
        x = np.asarray(s, dtype=float)
        if x.shape == (4,):
            one = self._one_state()
            if one is not None:
                return one(x)
        return super().predict_dist(s)

    def _one_state(self) -> Optional[_OneState]:
        """Return the fused single-state pass for the current noise part and scale, or None."""
        one = self._one
        if one is not None and one.key[0] is self.noise_cov and one.key[1] is self.var_scale:
            return one
        self._build_stacks()
        if not self._one_ok or self.noise_cov is None:
            return None
        self._one = _OneState(self._stack_c, self.k, self.noise_cov, self.var_scale)
        return self._one

    _one: Optional[_OneState] = None
    _one_ok = False

    def _predict_dist(self, s):
        if not self.has_uncertainty:
            raise MethodError(f'{self.name}: the ensemble is not fitted')
        mean, Z, single = self._mean_and_members(s)  # (N, 3), (K, N, 3)
        cov = np.broadcast_to(self.noise_cov, mean.shape[:1] + (N_OUT, N_OUT)).copy()
        if self.k > 1:
            D = Z - Z.mean(axis=0)  # the members' spread about their own mean
            cov += np.matmul(D.transpose(1, 2, 0), D.transpose(1, 0, 2)) / (self.k - 1)
        return (mean[0], cov[0]) if single else (mean, cov)

    # -- persistence ------------------------------------------------------------------------------
    def get_state(self):
        if self.noise_cov is None or not self.scaler.fitted:
            raise MethodError(f'{self.name}: nothing to save before the ensemble was fitted')
        configs, tensors = [], {'noise_cov': np.asarray(self.noise_cov, dtype=float).copy()}
        for i, m in enumerate(self.members):
            c, t = m.get_state()
            configs.append(c)
            tensors.update({f'member{i}.{k}': np.asarray(v) for k, v in t.items()})
        center_cfg = None
        if self.center is not None:
            center_cfg, t = self.center.get_state()
            tensors.update({f'center.{k}': np.asarray(v) for k, v in t.items()})
        config = {
            'ensemble': {
                'format_version': ENSEMBLE_FORMAT,
                'base': self.base,
                'k': self.k,
                'bootstrap': self.bootstrap,
                'block_length': self.block_length,
                'split_budget': self.split_budget,
                'hyperparameters': self.hyperparameters,
            },
            'seed': self.seed,
            'scaler': self.scaler.to_dict(),
            'members': configs,
        }
        if center_cfg is not None:
            config['center'] = center_cfg
        return config, tensors

    @classmethod
    def from_state(cls, config: dict, tensors: Dict[str, np.ndarray]) -> 'Ensemble':
        if not isinstance(config, dict) or not isinstance(config.get('ensemble'), dict):
            raise MethodError('not an ensemble configuration')
        e = config['ensemble']
        if e.get('format_version') != ENSEMBLE_FORMAT:
            raise MethodError(
                f'ensemble format version {e.get("format_version")!r}, this version reads '
                f'{ENSEMBLE_FORMAT}'
            )
        base, k = e.get('base'), e.get('k')
        members_cfg = config.get('members')
        if (
            not isinstance(base, str)
            or not isinstance(k, int)
            or not isinstance(members_cfg, list)
            or len(members_cfg) != k
            or not 1 <= k <= 64
        ):
            raise MethodError(
                f'ensemble configuration is inconsistent (base {base!r}, k {k!r}, '
                f'{len(members_cfg) if isinstance(members_cfg, list) else "no"} members)'
            )
        member_cls = method_class(base)
        obj = cls.__new__(cls)
        Method.__init__(obj, seed=int(config.get('seed', 0)))
        obj.base, obj.name, obj.k = base, base, k
        obj.bootstrap = bool(e.get('bootstrap', True))
        bl = e.get('block_length')
        obj.block_length = bl if isinstance(bl, int) and bl >= 1 else None
        obj.split_budget = bool(e.get('split_budget', False))
        obj.hyperparameters = dict(e.get('hyperparameters') or {})
        center_cfg = config.get('center')
        if center_cfg is not None and not isinstance(center_cfg, dict):
            raise MethodError('ensemble: the center\'s configuration is not a JSON object')
        prefixes = {f'member{i}' for i in range(k)} | ({'center'} if center_cfg else set())
        known = {'noise_cov'} | {n for n in tensors if n.split('.', 1)[0] in prefixes}
        extra = sorted(set(tensors) - known)
        if extra:
            raise MethodError(f'ensemble: unexpected tensor(s) {", ".join(extra[:5])}')
        obj.members = []
        for i, c in enumerate(members_cfg):
            p = f'member{i}.'
            obj.members.append(
                member_cls.from_state(
                    c, {n[len(p):]: v for n, v in tensors.items() if n.startswith(p)}
                )
            )
        obj.center = None
        obj.use_center = center_cfg is not None
        if center_cfg is not None:
            obj.center = member_cls.from_state(
                center_cfg, {n[7:]: v for n, v in tensors.items() if n.startswith('center.')}
            )
        nc = np.asarray(tensors.get('noise_cov', np.full((N_OUT, N_OUT), np.nan)), dtype=float)
        if nc.shape != (N_OUT, N_OUT) or not np.all(np.isfinite(nc)):
            raise MethodError('ensemble: tensor noise_cov must be a finite (3, 3) array')
        obj.noise_cov = nc
        try:
            obj.scaler = MaxAbsScaler.from_dict(config.get('scaler'))
        except ScalerError as exc:
            raise MethodError(f'ensemble: {exc}') from None
        obj.context_length = int(getattr(obj.members[0], 'context_length', 1) or 1)
        obj._stack, obj._stack_c, obj._stack_built = None, None, False
        return obj


def pilot_block_length(S: np.ndarray, S_next: np.ndarray) -> int:
    """
    Return the moving-block length of an ensemble's resamples.

    Politis & White's (2004) automatic choice (:func:`block_bootstrap.block_length`) on the
    residuals of a cubic least-squares pilot (``poly3``, fitted in well under a second) of the same
    transitions, the longest of u, v, r: the time over which a model's error persists. 1 (the
    ordinary bootstrap) when the pilot cannot be fitted.
    """
    from ship_ident.learning.block_bootstrap import BlockBootstrapError, block_length

    try:
        pilot = make_method('poly3', shrink=False, holdout_fraction=0.0, bootstrap=False)
        pilot.fit(S, S_next)
        e = np.asarray(pilot.predict(S), dtype=float) - S_next[:, :N_OUT]
        return max(int(round(block_length(e[:, d]))) for d in range(N_OUT))
    except (MethodError, BlockBootstrapError, np.linalg.LinAlgError):
        return 1


def is_ensemble_config(config) -> bool:
    """Return True for a model configuration saved by :class:`Ensemble`."""
    return isinstance(config, dict) and isinstance(config.get('ensemble'), dict)


def build(
    method: str,
    seed: int = 0,
    params: Optional[dict] = None,
    ensemble: Optional[int] = None,
    split_budget: bool = False,
) -> Method:
    """
    Build the method to train: an :class:`Ensemble` of ``ensemble`` members.

    ``ensemble`` None: the method's default, :func:`default_ensemble_size`; 0: the plain method.
    """
    k = default_ensemble_size(method) if ensemble is None else int(ensemble)
    if k < 0:
        raise MethodError(f'ensemble size must be >= 0, got {k}')
    if k == 0:
        return make_method(method, seed=seed, **(params or {}))
    return Ensemble(method, k=k, seed=seed, split_budget=split_budget, **(params or {}))


# ---------------------------------------------------------------------------------------------
# recalibration on held-out data
# ---------------------------------------------------------------------------------------------
def split_for_calibration(slices, fraction: float):
    """
    Return (fit part, held-out part) of each trajectory slice.

    The last ``fraction`` of every slice is held out (in time order; no transition crosses the
    split).
    """
    if not 0.0 <= fraction < 1.0:
        raise MethodError(f'calibration fraction must be in [0, 1), got {fraction}')
    fit, cal = [], []
    for tr in slices:
        n = len(tr)
        k = int(round(n * (1.0 - fraction)))
        if fraction == 0.0 or k < 2 or n - k < 2:
            fit.append(tr)
            continue
        fit.append(tr.slice(0, k))
        cal.append(tr.slice(k, n))
    return fit, cal


def conformal_quantile(scores: np.ndarray, level: float = 0.95) -> float:
    """Split-conformal quantile: the ceil((n + 1) level)-th smallest score (inf if n too small)."""
    a = np.sort(np.asarray(scores, dtype=float))
    n = a.size
    j = int(math.ceil((n + 1) * level))
    return float(a[j - 1]) if 1 <= j <= n else float('inf')


def fit_variance_scale(
    method: Method, X: np.ndarray, Y: np.ndarray, level: float = 0.95, widen_only: bool = True
) -> dict:
    """
    Fit the per-DOF variance scale that makes the ``level`` interval cover ``level`` of (X, Y).

    ``X`` are the model inputs (states or windows), ``Y`` (N, 3) the measured next [u, v, r].
    Computed from the raw (uncalibrated) covariance; returns the calibration record.
    ``widen_only``: a DOF the raw covariance already covers keeps scale 1 (the split-conformal
    scale is recorded as ``conformal_scale``).
    """
    mean, cov = method._predict_dist(X)
    Y = np.asarray(Y, dtype=float)[:, :N_OUT]
    sd = np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 1e-300))
    z = np.abs(Y - mean) / sd
    q = np.array([conformal_quantile(z[:, d], level) for d in range(N_OUT)])
    if not np.all(np.isfinite(q)):
        raise MethodError(
            f'too few held-out samples ({Y.shape[0]}) to calibrate the {level:.0%} interval'
        )
    conformal = np.maximum((q / z_value(level)) ** 2, 1e-12)
    scale = np.maximum(conformal, 1.0) if widen_only else conformal
    raw_cov = np.mean(z <= z_value(level), axis=0)
    return {
        'kind': 'variance_scale',
        'rule': f'split-conformal {level:.0%} quantile of |residual| / std'
        + (', widen only' if widen_only else ''),
        'level': level,
        'scale': [float(v) for v in scale],
        'conformal_scale': [float(v) for v in conformal],
        'widen_only': bool(widen_only),
        'n': int(Y.shape[0]),
        'raw_coverage': [float(v) for v in raw_cov],
    }


def calibrate(
    method: Method, trajs, level: float = 0.95, rollout: bool = True, widen_only: bool = True
) -> Optional[dict]:
    """
    Fit and set ``method.var_scale`` on the held-out trajectories (``widen_only``: scales >= 1).

    ``rollout``: then also (an ensemble) ``method.rollout_rho``, the persistence of the noise
    draws of a sampled run (:func:`ship_ident.uncertainty_eval.fit_noise_persistence`), and
    ``method.rollout_scale``, the widening of the multi-step band
    (:func:`ship_ident.uncertainty_eval.fit_rollout_scale`, with those draws), on the same
    trajectories.

    Returns the record (None when the method has no covariance or there is nothing to calibrate
    on).
    """
    from ship_ident.evaluation import model_inputs, one_step_pairs

    if not trajs or not method.has_uncertainty:
        return None
    X, Y = [], []
    for tr in trajs:
        idx = one_step_pairs(tr, 0.0)
        if idx.size:
            st = tr.states()
            X.append(model_inputs(method, st, idx))
            Y.append(st[idx + 1, :N_OUT])
    if not X:
        return None
    rec = fit_variance_scale(method, np.concatenate(X), np.concatenate(Y), level, widen_only)
    method.var_scale = np.asarray(rec['scale'], dtype=float)
    if rollout:
        from ship_ident.uncertainty_eval import fit_noise_persistence, fit_rollout_scale

        if isinstance(method, Ensemble):
            rec.update(fit_noise_persistence(method, X, Y))
            method.rollout_rho = np.asarray(rec['rollout_rho'], dtype=float)
        ro = fit_rollout_scale(method, trajs, level)
        if ro is not None:
            rec.update(ro)
            method.rollout_scale = np.asarray(ro['rollout_scale'], dtype=float)
    return rec


def train_calibrated(
    train_slices,
    method: str,
    seed: int = 0,
    params: Optional[dict] = None,
    ensemble: Optional[int] = None,
    budget_s: Optional[float] = None,
    callback=None,
    calibration_fraction: Optional[float] = None,
    split_budget: bool = False,
    widen_only: bool = True,
):
    """
    Train ``method`` on trajectory slices and recalibrate its variance on held-out data.

    The last ``calibration_fraction`` (default 0.2) of every slice is held out; the model learns
    from the rest, the variance scale is fitted on the held-out part. A method that is cheap to
    refit (no ensemble: least squares, RLS, persistence) is then refitted on the whole slices and
    keeps the scale (a slightly conservative one: the refitted model saw more data), so that its
    point predictions are those of a model trained on everything. Returns ``(method, fit log,
    calibration record or None, (S, S_next) it was last fitted on)``.
    """
    from ship_ident.data import transitions

    frac = (
        DEFAULT_CALIBRATION_FRACTION
        if calibration_fraction is None
        else float(calibration_fraction)
    )
    fit_part, cal_part = split_for_calibration(train_slices, frac)
    S, S_next = transitions(fit_part)
    m = build(method, seed=seed, params=params, ensemble=ensemble, split_budget=split_budget)
    log = m.fit(S, S_next, budget_s=budget_s, callback=callback)
    rec = calibrate(m, cal_part, widen_only=widen_only)
    if rec is not None and not isinstance(m, Ensemble):
        S, S_next = transitions(train_slices)
        m = build(method, seed=seed, params=params, ensemble=ensemble)
        log = m.fit(S, S_next, budget_s=budget_s, callback=callback)
        apply_uncertainty_state(m, {'calibration': rec})  # the variance and rollout scales
        rec = dict(rec, refitted_on_all=True)
    m.calibration = rec
    return m, log, rec, (S, S_next)


def uncertainty_state(method: Method) -> dict:
    """Return what a model directory's metadata records about the uncertainty (model_io)."""
    out = {'available': bool(getattr(method, 'has_uncertainty', False)), 'format_version': 1}
    if isinstance(method, Ensemble):
        out['kind'] = f'ensemble of {method.k} (spread + members\' residual covariance)'
    elif out['available']:
        out['kind'] = 'analytic'
    vs = getattr(method, 'var_scale', None)
    if vs is not None:
        out['calibration'] = dict(
            getattr(method, 'calibration', None) or {'kind': 'variance_scale'},
            scale=[float(v) for v in vs],
        )
    return out


def _record_vector(cal, key: str, name: str, valid, what: str, required: bool = False):
    """
    Return the calibration record's 3-vector ``key``, checked by ``valid`` (None when absent).

    ``valid(a)`` tells which floats are acceptable; a value that is not 3 such numbers (or not
    numbers at all), or a ``required`` one that is absent, raises MethodError: "uncertainty
    ``name`` must be ``what``".
    """
    value = cal.get(key) if isinstance(cal, dict) else None
    if value is None and not required:
        return None
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        a = np.empty(0)
    if a.shape != (N_OUT,) or not np.all(valid(a)):
        raise MethodError(f'uncertainty {name} must be {what}, got {cal!r:.80}')
    return a


def apply_uncertainty_state(method: Method, state) -> None:
    """Set the calibration recorded by :func:`uncertainty_state` (a bad record is refused)."""
    if not isinstance(state, dict):
        return
    cal = state.get('calibration')
    if cal is None:
        return

    def positive(a):
        return np.isfinite(a) & (a > 0)

    sc = _record_vector(
        cal, 'scale', 'calibration scale', positive, '3 positive numbers', required=True
    )
    ro = _record_vector(cal, 'rollout_scale', 'rollout scale', positive, '3 positive numbers')
    rho = _record_vector(
        cal, 'rollout_rho', 'rollout rho', lambda a: (a >= 0) & (a < 1), '3 numbers in [0, 1)'
    )
    method.var_scale = sc
    method.rollout_scale = ro
    method.rollout_rho = rho
    method.calibration = dict(cal)


# ---------------------------------------------------------------------------------------------
# online: residual covariance and window coverage
# ---------------------------------------------------------------------------------------------
class ResidualCovariance:
    """Exponentially weighted covariance of one-step errors (memory ``n`` samples), SI units."""

    def __init__(self, n: int = 600, min_count: int = 30):
        self.lam = 1.0 - 1.0 / max(2, int(n))
        self.min_count = int(min_count)
        self.S = np.zeros((N_OUT, N_OUT))
        self.w = 0.0
        self.count = 0

    def add(self, err: np.ndarray) -> None:
        # called for every state and predictor: three floats, so plain Python checks (a NumPy
        # reduction per call cost more than the update itself)
        e = np.asarray(err, dtype=float).reshape(N_OUT)
        if not all(map(math.isfinite, e.tolist())):
            return
        self.S *= self.lam
        self.S += e[:, None] * e[None, :]
        self.w = self.lam * self.w + 1.0
        self.count += 1

    @property
    def ready(self) -> bool:
        return self.count >= self.min_count

    def cov(self) -> Optional[np.ndarray]:
        return self.S / self.w if self.ready else None


class CoverageWindow:
    """95 % interval coverage and mean predicted std over the last ``size`` judged predictions."""

    def __init__(self, size: int = 600, level: float = 0.95):
        self.z = z_value(level)
        self.level = level
        self._hit = deque(maxlen=int(size))
        self._std = deque(maxlen=int(size))

    def add(self, y: np.ndarray, mean: np.ndarray, var: np.ndarray) -> None:
        # called for every state and predictor: three floats each, so plain Python arithmetic
        # (the NumPy version's small-array calls cost ~4x more)
        yy = np.asarray(y, dtype=float).reshape(-1)[:N_OUT].tolist()
        mm = np.asarray(mean, dtype=float).reshape(N_OUT).tolist()
        vv = np.asarray(var, dtype=float).reshape(N_OUT).tolist()
        sd = [math.sqrt(max(x, 0.0)) if x == x else math.nan for x in vv]
        e = [abs(a - b) for a, b in zip(yy, mm)]
        if not all(map(math.isfinite, sd + e)):
            return
        z = self.z
        self._hit.append(tuple(ei <= z * si for ei, si in zip(e, sd)))
        self._std.append(tuple(sd))

    def __len__(self):
        return len(self._hit)

    def coverage(self) -> Optional[np.ndarray]:
        return np.mean(np.asarray(self._hit), axis=0) if self._hit else None

    def mean_std(self) -> Optional[np.ndarray]:
        return np.mean(np.asarray(self._std), axis=0) if self._std else None

    def summary(self) -> Optional[dict]:
        if not self._hit:
            return None
        c, s = self.coverage(), self.mean_std()
        return {
            'n': len(self._hit),
            'coverage_95': {k: float(v) for k, v in zip('uvr', c)},
            'coverage_95_mean': float(np.mean(c)),
            'mean_std': {k: float(v) for k, v in zip('uvr', s)},
        }
