"""
One interface for every identification method (PER-DDPG, its ablations and the baselines).

A method maps the state ``s = [u, v, r, delta]`` (SI units, :data:`ship_ident.data.STATE_NAMES`)
to the predicted next ``[u, v, r]``. It owns its MaxAbs scaler (fitted on training data and stored
with the model). Every method supports both ways of learning:

* offline: ``fit(S, S_next, budget_s=...)`` on arrays of transitions;
* online: ``observe(s, s_next)`` one transition at a time, ``update(n_steps)`` when asked.

``predict(s)`` takes one state (4,) or a batch (N, 4) and returns (3,) or (N, 3), in SI units.
Methods with memory (the LSTM) set ``context_length > 1`` and take (..., context_length, 4).

``predict_dist(s)`` gives the predictive distribution of the next ``[u, v, r]``: the mean (what
``predict`` returns) and the covariance (3, 3) or (N, 3, 3), SI units, for the methods that have
one (``has_uncertainty``; see :mod:`ship_ident.learning.uncertainty`). A held-out recalibration (a
per-DOF variance scale) is applied to every covariance ``predict_dist`` returns.

Persistence to a model directory goes through ``get_state()`` → (JSON-able config, dict of numpy
arrays) and ``from_state(config, tensors)``; see :mod:`ship_ident.model_io`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, ClassVar, Dict, Optional, Tuple

import numpy as np

from ship_ident.errors import ShipIdentError
from ship_ident.learning.scaler import MaxAbsScaler


class MethodError(ShipIdentError):
    """Unknown method name, bad hyperparameter, or a method used before it can predict."""


class Method(ABC):
    """Base class; subclasses register themselves in :data:`METHODS` with :func:`register`."""

    name: ClassVar[str] = ''
    context_length: int = 1
    calibration: Optional[dict] = None  # the record of the held-out recalibration, if any

    def __init__(self, seed: int = 0, **hyperparameters):
        self.seed = int(seed)
        self.scaler = MaxAbsScaler()
        self.var_scale: Optional[np.ndarray] = None  # held-out recalibration, per DOF
        # held-out widening of the multi-step band (std factors per DOF; uncertainty_eval)
        self.rollout_scale: Optional[np.ndarray] = None
        # held-out persistence of the one-step error: AR(1) coefficients of the noise draws of a
        # sampled run, per DOF (uncertainty_eval; None: white draws)
        self.rollout_rho: Optional[np.ndarray] = None

    # -- learning ---------------------------------------------------------------------------
    @abstractmethod
    def fit(
        self,
        S: np.ndarray,
        S_next: np.ndarray,
        budget_s: Optional[float] = None,
        callback: Optional[Callable[[dict], None]] = None,
    ) -> dict:
        """Train offline on transitions (M, 4) → (M, 4); returns a training log (JSON-able)."""

    def observe(self, s: np.ndarray, s_next: np.ndarray) -> None:
        """Take one transition from a stream."""
        raise MethodError(f'method {self.name!r} does not learn online')

    def update(self, n_steps: int = 1) -> dict:
        """Run ``n_steps`` learning steps on what was observed; returns statistics."""
        return {}

    @property
    def ready(self) -> bool:
        """Return True once ``predict`` gives a model prediction."""
        return self.scaler.fitted

    # -- prediction -------------------------------------------------------------------------
    @abstractmethod
    def predict(self, s: np.ndarray) -> np.ndarray:
        """Predicted next [u, v, r] for state(s) [u, v, r, delta], SI units."""

    # -- predictive distribution ---------------------------------------------------------------
    @property
    def has_uncertainty(self) -> bool:
        """Return True when :meth:`predict_dist` gives a covariance (method and state allow it)."""
        return False

    def _predict_dist(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Uncalibrated (mean, covariance) of the next [u, v, r]; see :meth:`predict_dist`."""
        raise MethodError(f'method {self.name!r} has no predictive distribution')

    def predict_dist(self, s: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """
        (mean (3,) or (N, 3), covariance (3, 3) or (N, 3, 3)) of the next [u, v, r], SI units.

        The covariance is the method's own (ensemble spread plus noise, or the least-squares
        predictive covariance) times the held-out variance scale ``var_scale`` when one was fitted.
        Raises :class:`MethodError` when the method has no predictive distribution.
        """
        mean, cov = self._predict_dist(s)
        return mean, self.calibrated(cov)

    def calibrated(self, cov: np.ndarray) -> np.ndarray:
        """Return covariances (..., 3, 3) times the held-out variance scale, as predicted."""
        if self.var_scale is None:
            return cov
        d = np.sqrt(self.var_scale)
        return cov * (d[:, None] * d[None, :])

    # -- persistence ------------------------------------------------------------------------
    @abstractmethod
    def get_state(self) -> Tuple[dict, Dict[str, np.ndarray]]:
        """(JSON-able hyperparameters and scaler, named float arrays)."""

    @classmethod
    @abstractmethod
    def from_state(cls, config: dict, tensors: Dict[str, np.ndarray]) -> 'Method':
        """Rebuild a method saved by :meth:`get_state`; raise MethodError on any mismatch."""


METHODS: Dict[str, type] = {}

# Where each method lives, so that listing names (the CLI's --method choices) imports nothing and
# building one method imports only its own module (torch is imported only by the neural methods).
METHOD_MODULES: Dict[str, str] = {
    'persistence': 'baselines',
    'arx': 'baselines',
    'poly3': 'baselines',
    'mlp': 'baselines',
    'lstm': 'baselines',
    'per-ddpg': 'per_ddpg',
    'per-ddpg-faithful': 'per_ddpg',
    'ddpg': 'per_ddpg',
    'rls': 'rls',
}


def register(cls):
    """Class decorator: make ``cls`` available by its ``name``."""
    if not cls.name:
        raise TypeError(f'{cls.__name__} has no name')
    METHODS[cls.name] = cls
    return cls


def _load_all():
    """Import every method module (registers all methods)."""
    import importlib

    for module in sorted(set(METHOD_MODULES.values())):
        importlib.import_module(f'ship_ident.learning.{module}')


def method_names():
    """Names of every method, without importing any of them."""
    return sorted(set(METHOD_MODULES) | set(METHODS))


def method_class(name: str) -> type:
    """Return the class of method ``name``, importing its module on first use."""
    if name not in METHODS:
        module = METHOD_MODULES.get(name)
        if module is None:
            raise MethodError(
                f'unknown method {name!r}; choose one of {", ".join(method_names())}'
            )
        import importlib

        importlib.import_module(f'ship_ident.learning.{module}')
        if name not in METHODS:
            raise MethodError(f'method {name!r} is not registered by ship_ident.learning.{module}')
    return METHODS[name]


def make_method(name: str, seed: int = 0, **hyperparameters) -> Method:
    return method_class(name)(seed=seed, **hyperparameters)
