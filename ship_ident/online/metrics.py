"""Window metrics of the online predictors and the selector of the best one."""

from __future__ import annotations

import math
from typing import Dict, List, Optional, Sequence

import numpy as np

from ship_ident.learning.holdout import shrink_from_sums
from ship_ident.online.errors import OnlineError


class WindowMetrics:
    """
    Sliding window of the last ``size`` transitions and each predictor's one-step error on them.

    ``add(s_prev, s_next, predictions)``: ``predictions`` maps a name to the next [u, v, r]
    predicted at ``s_prev`` (None: that predictor had none); persistence (``s_prev`` itself) is
    always added. Each predictor is judged on the rows of the window where it predicted. Fixed-size
    NumPy rings: O(1) per transition, no Python objects per row, bounded memory.
    """

    def __init__(self, size: int = 600):
        if size < 2:
            raise OnlineError(f'diagnostics window must hold >= 2 transitions, got {size}')
        self.size = int(size)
        self._y = np.zeros((self.size, 3))  # actual s_t+1 [u, v, r]
        self._incr = np.zeros((self.size, 3))  # actual increment
        self._err: Dict[str, np.ndarray] = (
            {}
        )  # name -> (size, 3) errors, NaN where it did not predict
        self._i = 0
        self._n = 0
        self.n_added = 0

    def reset(self) -> None:
        self.__init__(self.size)

    def add(
        self, s_prev: np.ndarray, s_next: np.ndarray, predictions: Dict[str, Optional[np.ndarray]]
    ):
        i = self._i
        y = self._y[i]
        y[:] = s_next[:3]
        self._incr[i] = y - s_prev[:3]
        seen = set()
        for name, p in predictions.items():
            if p is None:
                continue
            e = self._err.get(name)
            if e is None:
                e = self._err[name] = np.full((self.size, 3), np.nan)
            e[i] = p - y
            seen.add(name)
        e = self._err.get('persistence')
        if e is None:
            e = self._err['persistence'] = np.full((self.size, 3), np.nan)
        e[i] = -self._incr[i]
        seen.add('persistence')
        for name, e in self._err.items():
            if name not in seen:
                e[i] = np.nan
        self._i = (i + 1) % self.size
        self._n = min(self._n + 1, self.size)
        self.n_added += 1

    def names(self) -> List[str]:
        return [n for n in self._err if self.count(n) > 0]

    def _rows(self, name):
        e = self._err.get(name)
        if e is None:
            return None
        e = e[: self._n]
        ok = ~np.isnan(e[:, 0])
        return ok, e

    def count(self, name: str) -> int:
        r = self._rows(name)
        return 0 if r is None else int(np.count_nonzero(r[0]))

    def rmse(self, name: str, lam: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
        """
        Return the window RMSE per DOF (SI), or None when the predictor has fewer than 2 rows.

        ``lam``: of the prediction published shrunk by it, ``s + lam (f(s) - s)`` (what
        ``shrink_to_persistence`` publishes).
        """
        r = self._rows(name)
        if r is None or np.count_nonzero(r[0]) < 2:
            return None
        ok, e = r
        a = e[ok]
        if lam is not None:  # e + (lam - 1) df, df = e + dy the predicted increment
            a = a + (np.asarray(lam, dtype=float) - 1.0) * (a + self._incr[: self._n][ok])
        return np.sqrt(np.mean(a * a, axis=0))

    def shrink(self, name: str, min_rows: int = 50) -> Optional[np.ndarray]:
        """
        Return the per-DOF shrink factor of ``name``'s predicted increment.

        It is the factor in [0, 1] that would have minimised the window error
        (``learning/holdout.py:shrink_factors`` on the window: predictions made before the outcome,
        so out of sample); None with fewer than ``min_rows`` rows.
        """
        r = self._rows(name)
        if r is None or np.count_nonzero(r[0]) < min_rows:
            return None
        ok, e = r
        dy = self._incr[: self._n][ok]
        df = e[ok] + dy
        return shrink_from_sums(
            np.sum(dy * df, axis=0), np.sum(df * df, axis=0), np.sum(e[ok] ** 2, axis=0)
        )

    def stack_weights(self, a: str, b: str, min_rows: int = 50) -> Optional[np.ndarray]:
        """
        Return the non-negative weights (3, 2) of two predictors' increments, per DOF.

        They minimise ``sum (dy - w_a df_a - w_b df_b)^2`` over the window rows where both
        predicted (stacked regression with non-negative weights, Breiman 1996, Machine Learning
        24: 49-64); None with fewer than ``min_rows`` such rows. Two unknowns per DOF: solved in
        closed form here, since ``scipy.optimize.nnls`` would load 0.4 s of scipy into the node
        on its callback thread.
        """
        ra, rb = self._rows(a), self._rows(b)
        if ra is None or rb is None:
            return None
        ok = ra[0] & rb[0]
        if np.count_nonzero(ok) < min_rows:
            return None
        dy = self._incr[: self._n][ok]
        fa = ra[1][ok] + dy
        fb = rb[1][ok] + dy
        out = np.zeros((3, 2))
        for d in range(3):
            x, y, t = fa[:, d], fb[:, d], dy[:, d]
            G = np.array([[x @ x, x @ y], [x @ y, y @ y]])
            c = np.array([x @ t, y @ t])
            w = None
            det = G[0, 0] * G[1, 1] - G[0, 1] ** 2
            if det > 1e-12 * max(G[0, 0] * G[1, 1], 1e-300):
                w = np.array([G[1, 1] * c[0] - G[0, 1] * c[1], G[0, 0] * c[1] - G[0, 1] * c[0]])
                w = w / det
            if w is None or np.any(w < 0):  # the best of the one-predictor fits (or none)
                cands = [np.zeros(2)]
                for i in range(2):
                    if G[i, i] > 0 and c[i] > 0:
                        v = np.zeros(2)
                        v[i] = c[i] / G[i, i]
                        cands.append(v)
                w = min(cands, key=lambda v: v @ G @ v - 2.0 * c @ v)
            out[d] = w
        return out

    def metrics(self, name: str, scale: Optional[np.ndarray] = None) -> Optional[dict]:
        """
        Return the window metrics of ``name``.

        They are the RMSE per DOF (SI), its mean in normalised units (``scale`` = MaxAbs of u, v,
        r), the skill against persistence on the same rows, and R² of the next state and of the
        increment per DOF.
        """
        r = self._rows(name)
        if r is None or np.count_nonzero(r[0]) < 2:
            return None
        ok, e = r
        err = e[ok]
        y = self._y[: self._n][ok]
        incr = self._incr[: self._n][ok]
        sse = np.sum(err * err, axis=0)
        rmse = np.sqrt(sse / err.shape[0])
        p_rmse = np.sqrt(np.mean(incr * incr, axis=0))  # persistence on exactly these rows
        sst = np.sum((y - y.mean(axis=0)) ** 2, axis=0)
        sst_i = np.sum((incr - incr.mean(axis=0)) ** 2, axis=0)
        with np.errstate(divide='ignore', invalid='ignore'):
            r2 = np.where(sst > 0, 1.0 - sse / sst, np.nan)
            r2i = np.where(sst_i > 0, 1.0 - sse / sst_i, np.nan)
        sc = np.ones(3) if scale is None else np.asarray(scale, dtype=float)[:3]
        mean_norm = float(np.mean(rmse / sc))
        p_mean_norm = float(np.mean(p_rmse / sc))
        skill = 1.0 - mean_norm / p_mean_norm if p_mean_norm > 0 else float('nan')
        return {
            'n': int(err.shape[0]),
            'rmse': rmse,
            'rmse_mean_norm': mean_norm,
            'persistence_rmse_mean_norm': p_mean_norm,
            'skill': float(skill),
            'r2': r2,
            'r2_increment': r2i,
        }


class BestSelector:
    """
    Choose the candidate with the lower window RMSE, with hysteresis.

    It switches only when another candidate has been better by ``margin`` (relative) for
    ``patience`` consecutive evaluations.
    """

    def __init__(self, candidates: Sequence[str], margin: float = 0.1, patience: int = 5):
        if not candidates:
            raise OnlineError('best selector needs at least one candidate')
        if not 0.0 <= margin < 1.0:
            raise OnlineError(f'selector margin must be in [0, 1), got {margin}')
        self.candidates = list(candidates)
        self.margin = float(margin)
        self.patience = max(1, int(patience))
        self.current: Optional[str] = None
        self._challenger: Optional[str] = None
        self._streak = 0
        self.switches = 0

    def update(self, scores: Dict[str, Optional[float]]) -> Optional[str]:
        """``scores``: window RMSE (lower is better) per candidate, None when not available."""
        avail = {
            k: v
            for k, v in scores.items()
            if k in self.candidates and v is not None and math.isfinite(v)
        }
        if not avail:
            return self.current
        best = min(avail, key=avail.get)
        if self.current is None or self.current not in avail:
            if self.current is not None and self.current != best:
                self.switches += 1
            self.current = best
            self._challenger, self._streak = None, 0
            return self.current
        if best != self.current and avail[best] < (1.0 - self.margin) * avail[self.current]:
            if best == self._challenger:
                self._streak += 1
            else:
                self._challenger, self._streak = best, 1
            if self._streak >= self.patience:
                self.current = best
                self.switches += 1
                self._challenger, self._streak = None, 0
        else:
            self._challenger, self._streak = None, 0
        return self.current
