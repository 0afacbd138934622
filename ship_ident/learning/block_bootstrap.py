"""
Least-squares parameter covariance on serially dependent data, by the moving-block bootstrap.

The textbook predictive variance of least squares, ``Σ (1 + φᵀ P φ)``, takes the residuals as
independent: the parameter covariance ``Σ P`` shrinks as 1 / n. On a manoeuvre the residuals are
not independent: a model that is wrong in a region of the state space is wrong at every sample of
the seconds it spends there (on the KVLCC2 model tests the one-step error of r has a lag-1
autocorrelation of 1.00 and 0.6-0.95 one second later), so n samples hold far fewer independent
looks at the model error, and ``Σ P`` is too small exactly where the model extrapolates.

The moving-block bootstrap (Künsch 1989, Ann. Statist. 17(3) 1217; Lahiri 2003, *Resampling
Methods for Dependent Data*, ch. 2) resamples whole blocks of consecutive transitions, so that each
resample keeps the dependence within a block. The least-squares fits on ``n_boot`` such resamples
give the parameter covariance of every output (the sample covariance of their coefficients). The
block length of each output is the automatic choice of Politis & White (2004, Econometric Rev.
23(1) 53; the correction of Patton, Politis & White 2009, ibid. 28(4) 372) from the residuals of
the fit on all data: about 1 when they are white (the bootstrap is then the ordinary one and the
covariance about ``Σ P``), long when the model error persists.

Pure NumPy; used by ``arx``, ``poly3`` and (fitted offline) ``rls``.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

#: bootstrap resamples per block length: the covariance of 35 coefficients is a sample covariance
#: of this many fits, its relative error about sqrt(2 / N_BOOT) (7 %) for light tails and more
#: for the heavy ones of resamples that miss a manoeuvre's turn. Measured (docs/uncertainty.md,
#: "Bootstrap resamples"): with 50, `rls`'s 95 % coverage of r on the USV test bag ranged
#: 0.879-0.962 over six seeds; with 400, 0.902-0.930 over four. 0.05-0.15 s per 1000 samples
#: and block length (:func:`_resample_fits`).
N_BOOT = 400


class BlockBootstrapError(ValueError):
    """Bad input to the block bootstrap (too few samples, wrong shapes, non-finite values)."""


def _flat_top(x: np.ndarray):
    """
    Return ``(n, var, G, g0)`` of Politis & White's flat-top lag-window estimates of a series.

    ``g0 = Σ λ(k/M) R(k)`` estimates the long-run variance (2π times the spectral density at
    frequency zero), ``G = Σ λ(k/M) |k| R(k)``; ``M = 2 m̂``, ``m̂`` the first lag after which
    ``K_n = max(5, sqrt(log10 n))`` autocorrelations in a row are inside ``±2 sqrt(log10 n / n)``
    (Politis 2003). ``var`` 0 (a constant series) leaves ``G`` and ``g0`` 0.
    """
    x = np.asarray(x, dtype=float).ravel()
    n = x.size
    if n < 8 or not np.all(np.isfinite(x)):
        raise BlockBootstrapError(f'the flat-top estimates need >= 8 finite samples, got {n}')
    x = x - x.mean()
    var = float(x @ x) / n
    if not var > 0.0:
        return n, 0.0, 0.0, 0.0
    kn = max(5, int(math.ceil(math.sqrt(math.log10(n)))))
    mmax = min(int(math.ceil(math.sqrt(n))) + kn, n - 1)
    R = np.array([float(x[: n - k] @ x[k:]) / n for k in range(mmax + 1)])
    rho = np.abs(R / var)
    thr = 2.0 * math.sqrt(math.log10(n) / n)
    m_hat = mmax
    for m in range(1, mmax - kn + 1):
        if np.all(rho[m + 1:m + kn + 1] < thr):
            m_hat = m
            break
    M = min(2 * m_hat, mmax)
    k = np.arange(-M, M + 1)
    t = np.abs(k) / M
    lam = np.where(t <= 0.5, 1.0, np.where(t <= 1.0, 2.0 * (1.0 - t), 0.0))
    Rk = R[np.abs(k)]
    return n, var, float(np.sum(lam * np.abs(k) * Rk)), float(np.sum(lam * Rk))


def block_length(x: np.ndarray) -> float:
    """
    Politis & White's (2004) automatic block length of a series for the moving-block bootstrap.

    ``b = (2 G² / D)^(1/3) n^(1/3)`` with the flat-top lag window estimates ``G`` and ``D = 4/3
    g(0)²`` of :func:`_flat_top` (Patton, Politis & White 2009 for the moving-block constant).
    Capped at ``min(3 sqrt(n), n / 3)``; a constant series has length 1.
    """
    n, var, G, g0 = _flat_top(x)
    if not var > 0.0 or not g0 > 0.0:
        return 1.0
    b = (2.0 * G * G / (4.0 / 3.0 * g0 * g0)) ** (1.0 / 3.0) * n ** (1.0 / 3.0)
    return float(min(max(b, 1.0), 3.0 * math.sqrt(n), n / 3.0))


def long_run_variance_ratio(x: np.ndarray) -> float:
    """
    Return the long-run variance of a series over its variance (1 for white noise).

    The flat-top estimate ``g0`` of :func:`_flat_top` over the sample variance; above 1 when the
    series persists (an AR(1) with coefficient ρ: (1 + ρ) / (1 − ρ)), below 1 when it alternates.
    A constant series gives 1. Never below 0 (a negative flat-top estimate is cut to 0).
    """
    _, var, _, g0 = _flat_top(x)
    if not var > 0.0:
        return 1.0
    return float(max(g0, 0.0) / var)


def moving_block_indices(n: int, length: int, rng: np.random.Generator) -> np.ndarray:
    """Return the indices of a moving-block resample of ``n`` samples (ceil(n / length) blocks)."""
    length = int(max(1, min(int(length), n)))
    starts = rng.integers(0, n - length + 1, int(math.ceil(n / length)))
    return (starts[:, None] + np.arange(length)[None, :]).ravel()[:n]


#: resamples and samples per matrix product of :func:`_resample_fits` (bounds its memory to a few
#: tens of MB whatever the data's length)
_CHUNK_RESAMPLES = 100
_CHUNK_SAMPLES = 4096


def _resample_fits(Phi, T, w, reg, length: int, n_boot: int, rng) -> np.ndarray:
    """
    Return the (n_boot, p, q) least-squares coefficients of moving-block resamples of (Phi, T).

    A resample counts each sample as often as its drawn blocks cover it, so its weighted normal
    equations are ``Σ c_t w_t φ_t φ_tᵀ`` and ``Σ c_t w_t φ_t y_tᵀ``: for a chunk of resamples, one
    matrix product of their (resamples × samples) counts with the samples' outer products (the
    upper triangle of ``φ φᵀ``, and ``φ yᵀ``), then one batched solve.
    """
    n, p = Phi.shape
    q = T.shape[1]
    iu, ju = np.triu_indices(p)
    out = np.empty((n_boot, p, q))
    for b0 in range(0, n_boot, _CHUNK_RESAMPLES):
        nb = min(_CHUNK_RESAMPLES, n_boot - b0)
        C = np.empty((nb, n))
        for i in range(nb):
            C[i] = np.bincount(moving_block_indices(n, length, rng), minlength=n)
        C *= w
        G = np.zeros((nb, iu.size))
        R = np.zeros((nb, p * q))
        for a in range(0, n, _CHUNK_SAMPLES):
            z = slice(a, a + _CHUNK_SAMPLES)
            P = Phi[z]
            G += C[:, z] @ (P[:, iu] * P[:, ju])
            R += C[:, z] @ (P[:, :, None] * T[z, None, :]).reshape(P.shape[0], p * q)
        sw = C.sum(axis=1)[:, None, None]
        A = np.empty((nb, p, p))
        A[:, iu, ju] = G
        A[:, ju, iu] = G
        A /= sw
        A += reg
        B = R.reshape(nb, p, q) / sw
        try:
            out[b0:b0 + nb] = np.linalg.solve(A, B)
        except np.linalg.LinAlgError:
            for i in range(nb):
                try:
                    out[b0 + i] = np.linalg.solve(A[i], B[i])
                except np.linalg.LinAlgError:
                    out[b0 + i] = np.linalg.lstsq(A[i], B[i], rcond=None)[0]
    return out


def parameter_covariance(
    Phi: np.ndarray,
    T: np.ndarray,
    theta: np.ndarray,
    ridge: Sequence[float],
    weights: Optional[np.ndarray] = None,
    n_boot: int = N_BOOT,
    seed: int = 0,
):
    """
    Block-bootstrap covariance of the least-squares coefficients of every output.

    ``Phi`` (n, p) are the features of the transitions in time order, ``T`` (n, q) the targets,
    ``theta`` (p, q) the fit on all of them (its residuals choose the block lengths), ``ridge``
    (p,) what is added to the diagonal of ``Σ w φ φᵀ / Σ w`` (the fit's own regularisation),
    ``weights`` (n,) per-sample weights (RLS's forgetting; default 1). Returns ``(cov (q, p, p),
    block lengths (q,))``: ``cov[d]`` the sample covariance of column ``d`` of the ``n_boot``
    coefficient matrices fitted on moving-block resamples of length ``block lengths[d]``.
    """
    Phi = np.asarray(Phi, dtype=float)
    T = np.asarray(T, dtype=float)
    n, p = Phi.shape
    q = T.shape[1]
    if T.shape[0] != n or theta.shape != (p, q) or n < max(8, 2 * p) or n_boot < 2:
        raise BlockBootstrapError(
            f'block bootstrap needs (n, p) features and (n, q) targets with n >= {max(8, 2 * p)} '
            f'and >= 2 resamples; got {Phi.shape}, {T.shape}, theta {np.shape(theta)}, {n_boot}'
        )
    if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(T))):
        raise BlockBootstrapError('block bootstrap: NaN or infinite features or targets')
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=float)
    resid = T - Phi @ theta
    lengths = np.array([int(round(block_length(resid[:, d]))) for d in range(q)])
    reg = np.diag(np.asarray(ridge, dtype=float))
    rng = np.random.default_rng(seed)
    cov = np.zeros((q, p, p))
    for L in sorted(set(lengths.tolist())):
        cols = np.flatnonzero(lengths == L)
        ths = _resample_fits(Phi, T[:, cols], w, reg, L, n_boot, rng)
        D = ths - ths.mean(axis=0)
        for j, d in enumerate(cols):
            cov[d] = D[:, :, j].T @ D[:, :, j] / (n_boot - 1)
    return 0.5 * (cov + np.swapaxes(cov, 1, 2)), lengths


def check_covariance(cov, p: int, q: int = 3, what: str = 'boot_cov') -> np.ndarray:
    """Check a saved parameter covariance: finite, (q, p, p), symmetric, no negative variances."""
    a = np.asarray(cov, dtype=float)
    if a.shape != (q, p, p) or not np.all(np.isfinite(a)):
        raise BlockBootstrapError(f'tensor {what} must be a finite ({q}, {p}, {p}) array')
    tol = 1e-12 * max(1.0, float(np.abs(a).max()))
    if not np.allclose(a, np.swapaxes(a, 1, 2), rtol=1e-6, atol=tol):
        raise BlockBootstrapError(f'tensor {what} is not symmetric')
    if np.any(np.diagonal(a, axis1=1, axis2=2) < 0):
        raise BlockBootstrapError(f'tensor {what} has a negative variance')
    return a


def load_state(name: str, config: dict, tensors: dict, p: int, q: int = 3):
    """
    Return a saved model's ``(boot_cov, boot_block_lengths)``, ``(None, None)`` without them.

    The tensor ``boot_cov`` is checked by :func:`check_covariance`, and the configuration's
    ``boot_block_lengths`` must be ``q`` integers >= 1; anything else raises MethodError naming
    the method ``name``.
    """
    from ship_ident.learning.base import MethodError

    if 'boot_cov' not in tensors:
        return None, None  # saved before the bootstrap, or fitted online
    lengths = config.get('boot_block_lengths')
    try:
        a = check_covariance(tensors['boot_cov'], p, q)
    except BlockBootstrapError as exc:
        raise MethodError(f'{name}: {exc}') from None
    if (
        not isinstance(lengths, list)
        or len(lengths) != q
        or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in lengths)
    ):
        raise MethodError(
            f'{name}: boot_block_lengths must be {q} integers >= 1, got {lengths!r:.60}'
        )
    return a.copy(), list(lengths)


def predictive_covariance(sigma: np.ndarray, Phi: np.ndarray, cov: np.ndarray, scale):
    """
    Return the predictive covariance ``Sigma + diag_d(phi' C_d phi)`` in SI units.

    ``sigma`` (q, q) the residual covariance and ``cov`` (q, p, p) the parameter covariance, both
    in the normalised units of the outputs, ``Phi`` (..., p) the features of the states, ``scale``
    (q,) the outputs' scale. Returns (..., q, q).
    """
    sc = np.asarray(scale, dtype=float)
    var = np.maximum(np.einsum('...i,dij,...j->...d', Phi, cov, Phi), 0.0)
    out = np.broadcast_to(sigma, var.shape + (sc.size,)).copy()
    idx = np.arange(sc.size)
    out[..., idx, idx] += var
    return out * np.outer(sc, sc)
