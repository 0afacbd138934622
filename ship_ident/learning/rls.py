"""
Recursive least squares with a forgetting factor on cubic polynomial features (method ``rls``).

The classical online identifier a ship engineer tries first: the one-step increment
``s(t+1)[:3] - s(t)[:3]`` of the normalised ``[u, v, r]`` is modelled as a linear combination of
all monomials of the normalised ``[u, v, r, delta]`` up to degree 3 (35 features: the same set as
the ``poly3`` baseline, i.e. the regression form of an Abkowitz-type third-order Taylor expansion,
Abkowitz 1964; Fossen 2011, section 7.2), and the coefficients are estimated recursively.

Recursion (exponentially weighted RLS; Ljung 1999, section 11.2, Eqs. 11.63–11.65; Åström &
Wittenmark, *Adaptive Control*, 2nd ed., section 2.2)::

    k  = P phi / (lambda + phi' P phi)
    Theta <- Theta + k (y - Theta' phi)'
    P  <- (P - k phi' P) / lambda

with forgetting factor ``lambda`` (memory of about 1 / (1 - lambda) samples) and ``P0 = p0 * I``.
Covariance wind-up (Åström & Wittenmark, section 11.2): when the data stop exciting some directions
(a long straight run), dividing by lambda makes P grow without bound; here forgetting is suspended
while trace(P) exceeds ``max_trace`` (a bounded-trace safeguard).

Scaling: the MaxAbs scale of each input column is kept current (it grows, with a headroom factor,
when a larger value arrives). Because the model is linear in the features and each monomial scales
by the product of its columns' scales, a change of scale is applied *exactly* to Theta and P
(Theta_i <- Theta_i * c_i(s') / c_i(s) per output scale ratio, P <- D P D), so what was learned
stays valid. The first scale is fitted on the first ``min_samples`` transitions (buffered, then
learned), widened by ``headroom``: fitted on the very first sample of a ship going straight, the
sway and yaw scales would be ~1e-5 of their later values, and the exact rescalings that follow
(cubic monomials: factors up to 1e15) leave P too ill-conditioned for float64 — measured: a window
skill of -0.6 over the first minute of a zigzag, against 0.98 with this warm-up (docs/online.md).
"""

from __future__ import annotations

import itertools
import time
from typing import Callable, Dict, Optional, Tuple

import numpy as np

from ship_ident.learning.base import Method, MethodError, register
from ship_ident.learning.scaler import MaxAbsScaler

N_IN = 4
N_OUT = 3

# Hyperparameters: value and source.
DEFAULTS = {
    # lambda: 0.9995 = memory of ~2000 samples (200 s at 10 Hz), long enough to span a full
    # 20/20 zigzag period of the Mariner (~150 s, Fossen 2011 Fig. 13.13) so no maneuver is
    # forgotten.
    'forgetting': 0.9995,
    # P0 = p0 * I: a weak prior in normalised units (Ljung 1999, section 11.2: "large" P0).
    'p0': 1.0e4,
    # bounded-trace anti-wind-up: no forgetting while trace(P) > max_trace (= m * p0, the prior's
    # trace).
    'max_trace': 35 * 1.0e4,
    # headroom of the MaxAbs scale (first fit and growth), so that it is rescaled rarely; 2
    # measured best of 1.25/2/4 on the Mariner zigzag stream (docs/online.md).
    'headroom': 2.0,
    # transitions buffered to fit the first scale on; predict() works from then on (2 per
    # coefficient).
    'min_samples': 70,
    # predictions bounded to +-bound x the current scale (2x the largest |value| seen, with the
    # headroom): a cubic model outside its data explodes in a rollout; no observed state gets
    # there.
    'bound': 1.0,
    # an offline fit also fits the moving-block bootstrap covariance of the coefficients
    # (learning/block_bootstrap.py) for the predictive uncertainty
    'bootstrap': True,
}


def poly_index(n_vars: int = N_IN, degree: int = 3):
    """Index tuples of all monomials of ``n_vars`` variables up to ``degree`` (constant first)."""
    out = [()]
    for d in range(1, degree + 1):
        out.extend(itertools.combinations_with_replacement(range(n_vars), d))
    return out


_MONOMIALS = poly_index()
N_FEATURES = len(_MONOMIALS)  # 35
# exponent matrix (m, 4)
_EXP = np.zeros((N_FEATURES, N_IN), dtype=float)
for _i, _mono in enumerate(_MONOMIALS):
    for _j in _mono:
        _EXP[_i, _j] += 1
_I2 = np.array([m for m in _MONOMIALS if len(m) == 2])
_I3 = np.array([m for m in _MONOMIALS if len(m) == 3])


def poly3_features(x: np.ndarray) -> np.ndarray:
    """
    Return the monomials up to degree 3 of ``x`` (..., 4) -> (..., 35).

    1, x_i, x_i x_j, x_i x_j x_k (i<=j<=k).
    """
    x = np.asarray(x, dtype=float)
    one = np.ones(x.shape[:-1] + (1,))
    q = x[..., _I2[:, 0]] * x[..., _I2[:, 1]]
    c = x[..., _I3[:, 0]] * x[..., _I3[:, 1]] * x[..., _I3[:, 2]]
    return np.concatenate([one, x, q, c], axis=-1)


def _feature_scale(scale: np.ndarray) -> np.ndarray:
    """c_i(s) = prod_j s_j^e_ij: phi_i(x / s) = phi_i(x) / c_i(s)."""
    return np.prod(np.asarray(scale, dtype=float)[None, :] ** _EXP, axis=1)


def prior_bias_covariance(A: np.ndarray, lam: float, sigma2: np.ndarray) -> np.ndarray:
    """
    Return the covariance of the ridge estimate's bias under its prior, per output (q, m, m).

    RLS with ``P0 = p0 I`` is the posterior mean of the coefficients under the prior
    ``theta_d ~ N(0, sigma_d^2 p0 I)`` (Ljung 1999, section 11.2; Bishop 2006, section 3.3), and
    its posterior covariance ``sigma_d^2 (A + lam I)^-1`` (``A`` the weighted information matrix
    ``Phi' W Phi``, ``lam = 1 / p0``) is the sum of two parts: the estimate's sampling covariance
    ``sigma_d^2 M^-1 A M^-1`` (``M = A + lam I``), which the block bootstrap estimates robustly to
    serially dependent errors, and the covariance of its shrinkage bias ``-lam M^-1 theta`` under
    the prior, ``sigma_d^2 lam M^-2``. No resample shows the second: in the directions the data do
    not determine (a cubic in a narrow speed range) every resampled fit is held near the prior's
    mean alike, and a state outside the training range looks certain. In the determined
    directions it is negligible (``lam / a_i^2`` against ``1 / a_i`` per eigenvalue ``a_i``).
    ``sigma2`` (q,) the outputs' noise variances, normalised units.
    """
    m = A.shape[0]
    Minv = np.linalg.inv(0.5 * (A + A.T) + lam * np.eye(m))
    B = lam * (Minv @ Minv)
    B = 0.5 * (B + B.T)
    return np.asarray(sigma2, dtype=float)[:, None, None] * B[None]


@register
class RLS(Method):
    """Recursive least squares (forgetting factor) on cubic features, increment form."""

    name = 'rls'

    def __init__(
        self,
        seed: int = 0,
        forgetting: float = DEFAULTS['forgetting'],
        p0: float = DEFAULTS['p0'],
        max_trace: float = DEFAULTS['max_trace'],
        headroom: float = DEFAULTS['headroom'],
        min_samples: int = DEFAULTS['min_samples'],
        bound: float = DEFAULTS['bound'],
        bootstrap: bool = DEFAULTS['bootstrap'],
        **unknown,
    ):
        super().__init__(seed=seed)
        if unknown:
            raise MethodError(
                f'rls: unknown hyperparameter(s) {", ".join(sorted(unknown))}; '
                f'known: {", ".join(sorted(DEFAULTS))}'
            )
        try:
            self.forgetting = float(forgetting)
            self.p0 = float(p0)
            self.max_trace = float(max_trace)
            self.headroom = float(headroom)
            self.min_samples = int(min_samples)
            self.bound = float(bound)
            self.bootstrap = bool(bootstrap)
        except (TypeError, ValueError) as exc:
            raise MethodError(f'rls: bad hyperparameter value: {exc}') from None
        if not 0.9 <= self.forgetting <= 1.0:
            raise MethodError(f'rls: forgetting must be in [0.9, 1], got {self.forgetting}')
        if not (np.isfinite(self.p0) and self.p0 > 0):
            raise MethodError(f'rls: p0 must be > 0, got {self.p0}')
        if not (np.isfinite(self.max_trace) and self.max_trace > 0):
            raise MethodError(f'rls: max_trace must be > 0, got {self.max_trace}')
        if not (np.isfinite(self.bound) and self.bound >= 0):
            raise MethodError(f'rls: bound must be >= 0 (0 = none), got {self.bound}')
        if not 1.0 <= self.headroom <= 10.0:
            raise MethodError(f'rls: headroom must be in [1, 10], got {self.headroom}')
        if not 1 <= self.min_samples <= 100_000:
            raise MethodError(f'rls: min_samples must be in [1, 100000], got {self.min_samples}')
        self.theta = np.zeros((N_FEATURES, N_OUT))
        self.P = np.eye(N_FEATURES) * self.p0
        self.n_seen = 0
        self.n_rescales = 0
        # noise covariance of the normalised increment, forgetting-weighted: the sum of
        # e e' / (1 + phi' P phi) over the a-priori errors e, and the sum of the weights
        self.noise_S: Optional[np.ndarray] = np.zeros((N_OUT, N_OUT))
        self.noise_w = 0.0
        # block-bootstrap covariance of every output's coefficients (normalised units), fitted by
        # an offline ``fit`` (learning/block_bootstrap.py); None when learnt online only
        self.boot_cov: Optional[np.ndarray] = None
        self.boot_lengths: Optional[list] = None
        self._buffer = []  # the first transitions, until the scale is fitted on them

    def hyperparameters(self) -> dict:
        return {
            'forgetting': self.forgetting,
            'p0': self.p0,
            'max_trace': self.max_trace,
            'headroom': self.headroom,
            'min_samples': self.min_samples,
            'bound': self.bound,
            'bootstrap': self.bootstrap,
        }

    # -- scaling ------------------------------------------------------------------------------
    def _rescale_to(self, new_scale: np.ndarray) -> None:
        new_scale = np.asarray(new_scale, dtype=float)
        if self.scaler.scale is None:
            self.scaler = MaxAbsScaler(new_scale)
            return
        old = self.scaler.scale
        d = _feature_scale(new_scale) / _feature_scale(old)  # phi_new = phi_old / d ... see below
        # phi_i(x/s') = phi_i(x)/c_i(s') = phi_i(x/s) * c_i(s)/c_i(s');  with d_i = c_i(s')/c_i(s):
        # y_k/s'_k = sum_i theta'_ik phi_i(x/s') must equal (s_k/s'_k) sum_i theta_ik phi_i(x/s)
        # => theta'_ik = theta_ik * d_i * s_k / s'_k ; P' = D P D (P ~ inverse information of phi).
        out_ratio = old[:N_OUT] / new_scale[:N_OUT]
        self.theta = self.theta * d[:, None] * out_ratio[None, :]
        self.P = self.P * d[:, None] * d[None, :]
        if self.noise_S is not None:
            self.noise_S = self.noise_S * np.outer(out_ratio, out_ratio)
        if self.boot_cov is not None:  # theta'_:k = D theta_:k s_k / s'_k
            self.boot_cov = (
                self.boot_cov * np.outer(d, d)[None] * (out_ratio**2)[:, None, None]
            )
        self.scaler = MaxAbsScaler(new_scale)
        self.n_rescales += 1

    def _update_scale(self, x: np.ndarray) -> None:
        a = np.abs(x)
        if self.scaler.scale is None:
            s = np.where(a > 0, a * self.headroom, 1.0)
            self._rescale_to(s)
            return
        s = self.scaler.scale
        grow = a > s
        if np.any(grow):
            # a column stuck at the 'all zero' scale of 1 may be much larger than its data: fine
            new = s.copy()
            new[grow] = a[grow] * self.headroom
            self._rescale_to(new)

    # -- learning -----------------------------------------------------------------------------
    def _check_pair(self, s, s_next):
        s = np.asarray(s, dtype=float).reshape(-1)
        s_next = np.asarray(s_next, dtype=float).reshape(-1)
        if s.size != N_IN or s_next.size < N_OUT:
            raise MethodError(f'rls: expected states of 4 values, got {s.size} and {s_next.size}')
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(s_next[:N_OUT]))):
            raise MethodError('rls: NaN or infinite value in a transition')
        return s, s_next

    def observe(self, s: np.ndarray, s_next: np.ndarray) -> None:
        s, s_next = self._check_pair(s, s_next)
        if self.boot_cov is not None:
            # learning on (online) after an offline fit: the bootstrap covariance describes the
            # fitted coefficients, not the ones RLS now moves; its own P takes over
            self.boot_cov = self.boot_lengths = None
        if self.scaler.scale is None:
            self._buffer.append((s, s_next))
            if len(self._buffer) < self.min_samples:
                return
            X = np.array(
                [b[0] for b in self._buffer]
                + [np.concatenate([b[1][:N_OUT], b[0][N_OUT:]]) for b in self._buffer]
            )
            m = np.max(np.abs(X), axis=0)
            self.scaler = MaxAbsScaler(np.where(m > 0, m * self.headroom, 1.0))
            buf, self._buffer = self._buffer, []
            for a, b in buf:
                self._learn(a, b)
            return
        self._learn(s, s_next)

    def _learn(self, s: np.ndarray, s_next: np.ndarray) -> None:
        self._update_scale(s)
        self._update_scale(np.concatenate([s_next[:N_OUT], s[N_OUT:]]))
        sc = self.scaler.scale
        phi = poly3_features(s / sc)
        y = (s_next[:N_OUT] - s[:N_OUT]) / sc[:N_OUT]
        P = self.P
        Pphi = P @ phi
        denom = self.forgetting + phi @ Pphi
        k = Pphi / denom
        err = y - phi @ self.theta
        self.theta += np.outer(k, err)
        lam = self.forgetting if np.trace(P) < self.max_trace else 1.0
        if self.noise_S is not None and self.n_seen >= 2 * N_FEATURES:
            # the a-priori error has covariance Sigma (1 + phi' P phi) (P before this update)
            e = err / np.sqrt(1.0 + phi @ Pphi)
            self.noise_S *= self.forgetting
            self.noise_S += np.outer(e, e)
            self.noise_w = self.forgetting * self.noise_w + 1.0
        P -= np.outer(k, Pphi)
        if lam != 1.0:
            P /= lam
        self.n_seen += 1
        if self.n_seen % 256 == 0:
            # keep P symmetric against round-off
            self.P = 0.5 * (P + P.T)

    def update(self, n_steps: int = 1) -> dict:
        """RLS learns inside :meth:`observe`; there is nothing left to do."""
        return {'n_seen': self.n_seen}

    def fit(
        self,
        S: np.ndarray,
        S_next: np.ndarray,
        budget_s: Optional[float] = None,
        callback: Optional[Callable[[dict], None]] = None,
    ) -> dict:
        S = np.asarray(S, dtype=float)
        S_next = np.asarray(S_next, dtype=float)
        if (
            S.ndim != 2
            or S.shape[1] != N_IN
            or S_next.shape[0] != S.shape[0]
            or S_next.shape[1] < N_OUT
        ):
            raise MethodError(
                f'rls: fit expects (M, 4) and (M, 4) arrays, got {S.shape} and {S_next.shape}'
            )
        t0 = time.perf_counter()
        for i in range(S.shape[0]):
            self.observe(S[i], S_next[i])
        self._fit_boot(S, S_next)
        return {
            'method': self.name,
            'n_transitions': int(S.shape[0]),
            't_time_s': time.perf_counter() - t0,
            'bootstrap_block_lengths': self.boot_lengths,
        }

    def _fit_boot(self, S: np.ndarray, S_next: np.ndarray) -> None:
        """
        Fit :attr:`boot_cov` on the transitions of an offline ``fit``, in time order.

        The resampled fits are the forgetting-weighted least squares RLS solves (weights
        ``lambda^(n-1-t)``, the prior ``P0^-1`` as ridge) in the final scale. Their covariance is
        the estimate's sampling part only; the prior's part, which no resample shows, is added
        (:func:`prior_bias_covariance`).
        """
        from ship_ident.learning.block_bootstrap import BlockBootstrapError, parameter_covariance

        self.boot_cov = self.boot_lengths = None
        if not self.scaler.fitted or self.noise_S is None or not self.bootstrap:
            return
        sc = self.scaler.scale
        n = S.shape[0]
        w = self.forgetting ** np.arange(n - 1, -1, -1, dtype=float)
        Phi = poly3_features(S / sc)
        try:
            cov, lengths = parameter_covariance(
                Phi,
                (S_next[:, :N_OUT] - S[:, :N_OUT]) / sc[:N_OUT],
                self.theta,
                np.full(N_FEATURES, 1.0 / (self.p0 * float(w.sum()))),
                weights=w,
                seed=self.seed,
            )
        except BlockBootstrapError:
            return  # too few transitions: the independent-residual covariance
        cov = cov + prior_bias_covariance(
            (Phi * w[:, None]).T @ Phi, 1.0 / self.p0, np.diag(self.noise_covariance())
        )
        self.boot_cov, self.boot_lengths = cov, [int(v) for v in lengths]

    @property
    def ready(self) -> bool:
        return self.scaler.fitted

    # -- prediction ---------------------------------------------------------------------------
    def predict(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        if s.shape[-1] != N_IN:
            raise MethodError(f'rls: predict expects states of 4 values, got shape {s.shape}')
        if not self.scaler.fitted:
            raise MethodError(
                f'rls: predict called before {self.min_samples} transitions were observed'
            )
        sc = self.scaler.scale
        phi = poly3_features(s / sc)
        y = s[..., :N_OUT] + (phi @ self.theta) * sc[:N_OUT]
        if self.bound > 0:
            y = np.clip(y, -self.bound * sc[:N_OUT], self.bound * sc[:N_OUT])
        return y

    # -- predictive distribution ---------------------------------------------------------------
    # y - y_hat has covariance Sigma (1 + phi' P phi) (Ljung 1999, sec. 11.2: P is the inverse of
    # the forgetting-weighted information matrix), Sigma the forgetting-weighted mean of the
    # normalised a-priori errors e e' / (1 + phi' P phi), counted after 2 x 35 transitions.
    @property
    def has_uncertainty(self) -> bool:
        return self.scaler.fitted and self.noise_S is not None and self.noise_w >= 10.0

    def noise_covariance(self) -> np.ndarray:
        """Sigma in normalised units (3, 3)."""
        return self.noise_S / max(self.noise_w, 1e-12)

    def _predict_dist(self, s: np.ndarray):
        if not self.has_uncertainty:
            raise MethodError(
                'rls: no predictive covariance yet (too few transitions, or a model saved '
                'before it was kept)'
            )
        s = np.asarray(s, dtype=float)
        if s.shape[-1] != N_IN:
            raise MethodError(f'rls: predict expects states of 4 values, got shape {s.shape}')
        sc = self.scaler.scale
        phi = poly3_features(s / sc)
        mean = s[..., :N_OUT] + (phi @ self.theta) * sc[:N_OUT]
        if self.boot_cov is not None:
            # the block bootstrap's parameter covariance instead of the independent-residual one
            from ship_ident.learning.block_bootstrap import predictive_covariance

            return mean, predictive_covariance(
                self.noise_covariance(), phi, self.boot_cov, sc[:N_OUT]
            )
        sig = self.noise_covariance() * np.outer(sc[:N_OUT], sc[:N_OUT])
        lev = np.einsum('...i,ij,...j->...', phi, self.P, phi)
        cov = (1.0 + np.asarray(lev))[..., None, None] * sig
        return mean, cov

    # -- persistence --------------------------------------------------------------------------
    def get_state(self) -> Tuple[dict, Dict[str, np.ndarray]]:
        cfg = {
            'method': self.name,
            'seed': self.seed,
            'hyperparameters': self.hyperparameters(),
            'scaler': self.scaler.to_dict(),
            'n_seen': int(self.n_seen),
            'n_features': N_FEATURES,
            'features': (
                'poly3: 1, x_i, x_i x_j, x_i x_j x_k (i<=j<=k) '
                'of MaxAbs-normalised [u, v, r, delta]'
            ),
        }
        tensors = {'theta': self.theta.copy(), 'P': self.P.copy()}
        if self.noise_S is not None:
            tensors['noise_S'] = self.noise_S.copy()
            cfg['noise_w'] = float(self.noise_w)
        if self.boot_cov is not None:
            tensors['boot_cov'] = self.boot_cov.copy()
            cfg['boot_block_lengths'] = list(self.boot_lengths)
        return cfg, tensors

    @classmethod
    def from_state(cls, config: dict, tensors: Dict[str, np.ndarray]) -> 'RLS':
        if not isinstance(config, dict):
            raise MethodError('rls: model configuration is not a JSON object')
        if config.get('method', cls.name) != cls.name:
            raise MethodError(
                f'rls: model is of method {config.get("method")!r}, not {cls.name!r}'
            )
        if config.get('n_features', N_FEATURES) != N_FEATURES:
            raise MethodError(
                f'rls: model has {config.get("n_features")} features, this version {N_FEATURES}'
            )
        hp = config.get('hyperparameters', {})
        if not isinstance(hp, dict):
            raise MethodError('rls: hyperparameters are not a JSON object')
        obj = cls(seed=int(config.get('seed', 0)), **hp)
        try:
            theta = np.asarray(tensors['theta'], dtype=float)
            P = np.asarray(tensors['P'], dtype=float)
        except KeyError as exc:
            raise MethodError(f'rls: model lacks tensor {exc.args[0]!r}') from None
        if theta.shape != (N_FEATURES, N_OUT) or P.shape != (N_FEATURES, N_FEATURES):
            raise MethodError(
                f'rls: tensor shapes theta {theta.shape}, P {P.shape}; expected '
                f'({N_FEATURES}, {N_OUT}) and ({N_FEATURES}, {N_FEATURES})'
            )
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(P))):
            raise MethodError('rls: NaN or infinite values in the model tensors')
        sc = config.get('scaler')
        if sc is not None:
            try:
                obj.scaler = MaxAbsScaler.from_dict(sc)
            except Exception as exc:  # ScalerError
                raise MethodError(f'rls: {exc}') from None
            if obj.scaler.fitted and obj.scaler.scale.size != N_IN:
                raise MethodError(
                    f'rls: scaler has {obj.scaler.scale.size} columns, expected {N_IN}'
                )
        obj.theta = theta.copy()
        obj.P = P.copy()
        if 'noise_S' in tensors:
            nS = np.asarray(tensors['noise_S'], dtype=float)
            if nS.shape != (N_OUT, N_OUT) or not np.all(np.isfinite(nS)):
                raise MethodError(f'rls: tensor noise_S must be a finite ({N_OUT}, {N_OUT}) array')
            obj.noise_S = nS.copy()
            obj.noise_w = float(config.get('noise_w', 0.0))
        else:  # saved before the noise covariance was kept: no uncertainty
            obj.noise_S = None
            obj.noise_w = 0.0
        from ship_ident.learning.block_bootstrap import load_state

        obj.boot_cov, obj.boot_lengths = load_state('rls', config, tensors, N_FEATURES)
        obj.n_seen = int(config.get('n_seen', 0))
        return obj
