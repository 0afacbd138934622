"""
The identifier core: :class:`OnlineIdentifier` ties pairing, window metrics, RLS and the trainer.

Scaling (why learned weights stay valid)
----------------------------------------
The agent's MaxAbs scaler (Eq. 21) and, for ``per-ddpg``, the one-step scale sigma_delta, are
fitted once on the first ``warmup_samples`` transitions and then fixed for the life of the model:
later values beyond the warm-up maximum are simply > 1 in normalised units, the weights keep their
meaning, and a saved model carries the scaler it was trained with. RLS keeps its scale current
exactly instead (see :mod:`ship_ident.learning.rls`). Nothing is published before the warm-up ends.

Uncertainty
-----------
Every prediction carries a covariance (``Prediction.cov``, 3 × 3, SI, FRD) when its predictor has
one: RLS its analytic ``Sigma (1 + phi' P phi)``; the agent (one network, trained in the worker)
the exponentially weighted covariance of its own recent one-step errors, each judged before its
outcome was known (:class:`ship_ident.learning.uncertainty.ResidualCovariance`, memory of the
diagnostics window), or its own ``predict_dist`` when it has one. The 95 % coverage and the mean
predicted std of every predictor over the diagnostics window are in
``diagnostics()['uncertainty']``.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

import numpy as np

from ship_ident.errors import ShipIdentError
from ship_ident.online.errors import OnlineError
from ship_ident.online.metrics import BestSelector, WindowMetrics
from ship_ident.online.pairing import TransitionFormer
from ship_ident.online.trainer import Trainer


@dataclass
class OnlineConfig:
    dt: float = 0.0  # s; 0 = median interval of the stream
    warmup_samples: int = (
        300  # transitions before the agent's scaler is fixed and publishing starts
    )
    updates_per_sample: float = 0.0  # agent updates per transition; 0 = as many as the worker can
    method: str = 'best'  # published: best (agent, rls, stack, persistence) | per-ddpg | rls
    agent: str = 'per-ddpg'  # the learning agent trained in the worker ('' = none)
    agent_hyperparameters: dict = field(default_factory=dict)
    rls_hyperparameters: dict = field(default_factory=dict)
    diagnostics_window: int = 600  # transitions in the sliding window
    rudder_timeout: float = 0.0  # s; 0 = 2.5 dt
    max_forward_jump: float = 60.0  # s of stream time: a jump further ahead is a candidate segment
    lr_final_fraction: float = (
        0.1  # floor of the agent's cosine lr schedule (online: keep adapting)
    )
    seed: int = 0
    trainer_mode: str = 'process'  # process | thread
    trainer_priority: str = (
        'idle'  # idle (SCHED_IDLE) | background (nice 10) | normal; process mode only
    )
    trainer_duty: float = 1.0  # at most this fraction of wall time (one core) spent training
    trainer_between_states: bool = True  # the worker's updates fall between states (StateGate)
    sync_period_s: float = 1.0
    update_burst: int = 4
    best_margin: float = 0.02  # relative RMSE: about 0.02 of skill at the skills of a real stream
    best_patience: int = 5
    shrink_to_persistence: bool = (
        True  # publish s + lambda (f(s) - s), lambda per DOF from the window
    )
    diagnostics_horizon_s: float = (
        5.0  # rolling rollout skill over the window at this horizon (0 = off)
    )
    stack: bool = True  # with an agent: 'stack', s + a (f_agent - s) + b (f_rls - s), a, b >= 0
    # per DOF fitted on the window every 10 transitions, is a predictor and a candidate of best


@dataclass
class Prediction:
    stamp: float  # state stamp + dt
    uvr: np.ndarray  # predicted next [u, v, r], SI (core FRD)
    method: str  # which predictor produced it
    state_stamp: float
    cov: Optional[np.ndarray] = (
        None  # (3, 3) covariance of uvr, SI (core FRD); None: not known yet
    )


class OnlineIdentifier:
    """The identifier's logic between its inputs and its outputs (no ROS)."""

    def __init__(
        self,
        config: OnlineConfig,
        agent_initial=None,
        rls_initial=None,
        start_trainer: bool = True,
    ):
        from ship_ident.learning.base import MethodError, method_class, method_names
        from ship_ident.learning.rls import RLS

        c = self.config = config
        if c.method not in ('per-ddpg', 'rls', 'best'):
            raise OnlineError(f'method must be per-ddpg, rls or best, got {c.method!r}')
        if c.warmup_samples < 1:
            raise OnlineError(f'warmup_samples must be >= 1, got {c.warmup_samples}')
        self.former = TransitionFormer(
            dt=c.dt, rudder_timeout=c.rudder_timeout, max_forward_jump=c.max_forward_jump
        )
        self.window = WindowMetrics(c.diagnostics_window)
        try:
            self.rls = (
                RLS.from_state(*rls_initial)
                if rls_initial is not None
                else RLS(seed=c.seed, **c.rls_hyperparameters)
            )
        except MethodError as exc:
            raise OnlineError(f'rls: {exc}') from None
        self.agent_name = c.agent
        self.agent_status = 'off'
        self.agent = None  # predict-side copy, rebuilt from the worker's syncs
        self.agent_stats: dict = {}
        self.trainer: Optional[Trainer] = None
        self._agent_cls = None
        if c.agent:
            if c.agent not in method_names():
                raise OnlineError(
                    f'unknown agent {c.agent!r}; choose one of {", ".join(method_names())}'
                )
            self._agent_cls = method_class(c.agent)
            if agent_initial is not None:
                try:
                    self.agent = self._agent_cls.from_state(*agent_initial)
                except MethodError as exc:
                    raise OnlineError(f'{c.agent}: {exc}') from None
            self.agent_status = 'starting' if agent_initial is None else 'resumed'
            hp = dict(c.agent_hyperparameters)
            fields = getattr(
                getattr(self._agent_cls, 'defaults', None), '__dataclass_fields__', {}
            )
            if 'warmup' in fields:
                hp.setdefault(
                    'warmup', c.warmup_samples
                )  # the agent fits its scaler on the same warm-up
            if 'lr_final_fraction' in fields:
                # the paper's cosine schedule ends at lr 0 after its update budget (~15-20 min
                # online): a node that runs for weeks must keep adapting, so the online default is
                # a floor
                hp.setdefault('lr_final_fraction', c.lr_final_fraction)
            self.agent_hyperparameters = hp
            if self.agent is None:
                # Build one instance now: it validates the hyperparameters. The predict-side copy
                # never imports torch (it predicts with NumPy); a training *thread* shares this
                # process, so in thread mode the networks are built here, at start-up, because the
                # first one imports torch and its optimiser (torch._dynamo: 1.4 s measured), which
                # must not happen later, holding the GIL, while states arrive.
                try:
                    probe = self._agent_cls(seed=c.seed, **hp)
                    if c.trainer_mode == 'thread' and hasattr(probe, '_torch_nets'):
                        probe._torch_nets()
                except (MethodError, TypeError, ValueError) as exc:
                    raise OnlineError(f'{c.agent}: {exc}') from None
            if start_trainer:
                self.trainer = Trainer(
                    c.agent,
                    seed=c.seed,
                    hyperparameters=hp,
                    initial=agent_initial,
                    updates_per_sample=c.updates_per_sample,
                    sync_period_s=c.sync_period_s,
                    burst=c.update_burst,
                    warmup=c.warmup_samples,
                    mode=c.trainer_mode,
                    priority=c.trainer_priority,
                    duty=c.trainer_duty,
                    between_states=c.trainer_between_states,
                )
        # persistence is a candidate of 'best': on a stream where the models are not yet (or never)
        # better than "nothing changes" one step ahead, 'best' publishes that
        self.stacking = bool(c.stack and self.agent_label)
        self.stack_w: Optional[np.ndarray] = None  # (3, 2): the stack's weights (agent, rls)
        # the predictors judged on the window (their shrink factors), persistence aside
        self._learners = tuple(
            n for n in (self.agent_label, 'rls', 'stack' if self.stacking else '') if n
        )
        self.selector = BestSelector(
            list(self._learners) + ['persistence'],
            margin=c.best_margin,
            patience=c.best_patience,
        )
        self.shrink: Dict[str, np.ndarray] = {}  # per predictor: lambda of its published increment
        self._recent = deque(
            maxlen=max(2, int(c.diagnostics_window))
        )  # (s_prev, s) for the horizon skill
        self.resumed = agent_initial is not None or rls_initial is not None
        self.n_transitions = 0 if not self.resumed else c.warmup_samples
        self.n_published = 0
        self.n_predictable = 0
        from ship_ident.learning.uncertainty import CoverageWindow, ResidualCovariance

        self._resid_cls, self._cover_cls = ResidualCovariance, CoverageWindow
        self.residuals: Dict[str, ResidualCovariance] = (
            {}
        )  # per predictor: its recent one-step errors
        self.coverage: Dict[str, CoverageWindow] = {}  # per predictor: window coverage
        self._pending_cov: Dict[str, np.ndarray] = {}
        self._pending: Dict[str, np.ndarray] = {}  # predictions made at the current anchor
        self._pending_t: Optional[float] = None
        self._pending_apply = None
        self.metric_scale: Optional[np.ndarray] = (
            None  # MaxAbs of u, v, r over the warm-up (fixed)
        )
        self._maxabs = np.zeros(3)
        self._eval_counter = 0
        self.last_published_method: Optional[str] = None
        self.agent_syncs = 0
        self._agent_weights = None
        self._todo = None
        self.n_arrivals_during_update = (
            0  # states that came while the worker was computing an update
        )
        if self.resumed:
            for m in (self.agent, self.rls):
                if m is not None and m.scaler.fitted:
                    self.metric_scale = np.asarray(m.scaler.scale[:3], dtype=float).copy()
                    break

    @property
    def agent_label(self) -> str:
        return self.config.agent or ''

    @property
    def warm(self) -> bool:
        return self.n_transitions >= self.config.warmup_samples

    @property
    def dt(self) -> float:
        return self.former.dt

    # -- inputs -------------------------------------------------------------------------------
    def on_rudder(self, delta: float, src: Optional[float] = None) -> bool:
        return self.former.on_rudder(delta, src)

    def reject_state(self, reason: str) -> None:
        """Count a state the node rejected before judging it (``bad_stamp``)."""
        self.former.reject(reason)

    def on_state(
        self,
        t: float,
        u: float,
        v: float,
        r: float,
        src: Optional[float] = None,
        defer_learning: bool = False,
    ) -> Optional[Prediction]:
        """
        Judge a state and return the prediction to publish (or None).

        With ``defer_learning`` the transition this state completes is learned (RLS, window,
        hand-off to the worker) only by :meth:`learn_pending`, which the node calls right after
        publishing, so that none of it sits between a state's arrival and its prediction's
        publication (the prediction then comes from the models as they were one sample earlier).
        """
        if self._todo is not None:
            self.learn_pending()
        if self.trainer is not None:
            self.n_arrivals_during_update += self.trainer.state_arrived()
        ev = self.former.on_state(t, u, v, r, src)
        if ev.transition is not None:
            s_prev, s = ev.transition
            same = self._pending_t == ev.prev_t
            self._todo = (
                s_prev,
                s,
                self._pending if same else None,
                self._pending_cov if same else {},
            )
            if not defer_learning:
                self.learn_pending()
        if not ev.predict:
            return None
        preds = self.predict_all(ev.s)
        name = self._published_name(preds) if self.warm else None
        if name is not None:
            preds['published'] = self.published_value(name, ev.s, preds[name])
        covs = self.covariances(ev.s, preds)
        if self.former.anchor_t == ev.t:
            self._pending = preds
            self._pending_cov = covs
            self._pending_t = ev.t
        if name is None:
            return None
        self.n_predictable += 1
        self.n_published += 1
        self.last_published_method = name
        # the covariance of what is published: the predictor's own, or (shrunk towards persistence)
        # that of the published values' recent errors
        cov = covs.get(name) if preds['published'] is preds[name] else covs.get('published')
        return Prediction(
            stamp=ev.t + self.dt, uvr=preds['published'], method=name, state_stamp=ev.t, cov=cov
        )

    def covariances(self, s: np.ndarray, preds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        """
        Return the covariance (3, 3, SI) of each prediction in ``preds`` that has one.

        See the module docstring.
        """
        out = {}
        for name in preds:
            m = self.rls if name == 'rls' else (self.agent if name == self.agent_label else None)
            if m is not None and getattr(m, 'has_uncertainty', False):
                try:
                    out[name] = np.asarray(m.predict_dist(s)[1], dtype=float).reshape(3, 3)
                    continue
                except ShipIdentError:
                    pass
            rc = self.residuals.get(name)
            c = rc.cov() if rc is not None else None
            if c is not None:
                out[name] = c
        return out

    def published_value(self, name: str, s: np.ndarray, pred: np.ndarray) -> np.ndarray:
        """
        Return what is published for predictor ``name``'s prediction ``pred`` at state ``s``.

        With ``shrink_to_persistence``, ``s + lambda (pred - s)`` (lambda from the window, 1 before
        it has enough rows), so that the publication is never worse than persistence over the
        window.
        """
        lam = self.shrink.get(name) if self.config.shrink_to_persistence else None
        if lam is None:
            return pred
        base = np.asarray(s, dtype=float)[..., :3]
        return base + lam * (pred - base)

    def learn_pending(self) -> None:
        """Learn from the transition the last state completed (see :meth:`on_state`)."""
        if self.trainer is not None:
            self.trainer.state_done()  # once per state: the gate ignores a second call
        todo, self._todo = self._todo, None
        if todo is None:
            return
        s_prev, s, preds, covs = todo
        if preds is not None:
            self.window.add(s_prev, s, {k: v for k, v in preds.items() if k != 'persistence'})
            for name, p in preds.items():
                rc = self.residuals.get(name)
                if rc is None:
                    rc = self.residuals[name] = self._resid_cls(self.config.diagnostics_window)
                c = covs.get(name)
                if c is not None:
                    cw = self.coverage.get(name)
                    if cw is None:
                        cw = self.coverage[name] = self._cover_cls(self.config.diagnostics_window)
                    cw.add(s[:3], p, np.diagonal(c))
                rc.add(np.asarray(p) - s[:3])
        self._recent.append((s_prev, s))
        self.rls.observe(s_prev, s)
        if self.trainer is not None:
            self.trainer.submit(s_prev, s)
        self.n_transitions += 1
        if self.metric_scale is None:
            self._maxabs = np.maximum(self._maxabs, np.abs(s_prev[:3]))
            if self.warm:
                self.metric_scale = np.where(self._maxabs > 0, self._maxabs, 1.0)
        self._eval_counter += 1
        if self._eval_counter % 10 == 0:
            if self.stacking:
                w = self.window.stack_weights(self.agent_label, 'rls')
                if w is not None:
                    self.stack_w = w
            for name in self._learners:
                lam = self.window.shrink(name)
                if lam is not None:
                    self.shrink[name] = lam
            if self.config.method == 'best':
                self._update_selector()

    @property
    def last_predictions(self) -> Tuple[Optional[float], Dict[str, np.ndarray]]:
        """(stamp of the latest paired-able state, every predictor's prediction made at it)."""
        return self._pending_t, dict(self._pending)

    def predict_all(self, s: np.ndarray) -> Dict[str, np.ndarray]:
        out = {}
        if self.rls.ready:
            out['rls'] = self.rls.predict(s)
        if self.agent is not None and self.agent.ready:
            out[self.agent_label] = np.asarray(self.agent.predict(s), dtype=float).reshape(3)
        if self.stack_w is not None and 'rls' in out and self.agent_label in out:
            out['stack'] = self._stack(s, out[self.agent_label], out['rls'])
        out['persistence'] = np.asarray(s, dtype=float)[:3].copy()
        return out

    def _stack(self, s, f_agent, f_rls) -> np.ndarray:
        """Return the stack's prediction from the agent's and RLS's (one state or a batch)."""
        x3 = np.asarray(s, dtype=float)[..., :3]
        w = self.stack_w
        return x3 + w[:, 0] * (f_agent - x3) + w[:, 1] * (f_rls - x3)

    def _published_name(self, preds) -> Optional[str]:
        m = self.config.method
        want = (
            self.agent_label
            if m == 'per-ddpg'
            else ('rls' if m == 'rls' else self.selector.current)
        )
        if want in preds:
            return want
        # fallback while the wanted predictor is not ready: rls (persistence only when chosen by
        # 'best')
        if 'rls' in preds:
            return 'rls'
        return None

    def horizon_skills(
        self, horizon_s: Optional[float] = None, stride: int = 10
    ) -> Dict[str, dict]:
        """
        Return the rollout skill over the window of recent transitions.

        Each predictor (agent, rls, and what is published) rolled ``horizon_s`` seconds from
        every ``stride``-th state of each gap-free run, fed the measured rudder, against
        persistence (MaxAbs units of the warm-up). Empty before the warm-up or when no run is long
        enough.
        """
        from ship_ident.learning.holdout import rollout_errors

        h = self.config.diagnostics_horizon_s if horizon_s is None else horizon_s
        if not h or h <= 0 or self.metric_scale is None or self.dt <= 0 or len(self._recent) < 2:
            return {}
        steps = max(1, int(round(h / self.dt)))
        S = np.array([a for a, _ in self._recent])
        Sn = np.array([b for _, b in self._recent])
        predictors = {}
        if self.rls.ready:
            predictors['rls'] = self.rls.predict
        if self.agent is not None and self.agent.ready:
            predictors[self.agent_label] = self.agent.predict
        if self.stack_w is not None and 'rls' in predictors and self.agent_label in predictors:
            fa, fb = predictors[self.agent_label], predictors['rls']
            predictors['stack'] = lambda x: self._stack(x, fa(x), fb(x))
        name = self.last_published_method
        if name in predictors or name == 'persistence':
            base = predictors.get(name, lambda x: np.asarray(x, dtype=float)[..., :3])
            predictors['published'] = lambda x, f=base, n=name: self.published_value(n, x, f(x))
        out = {}
        sc = self.metric_scale
        for label, f in predictors.items():
            err, pers = rollout_errors(f, S, Sn, steps, stride)
            if err.shape[0] == 0:
                continue
            with np.errstate(all='ignore'):
                rm = np.sqrt(np.mean((np.nan_to_num(err, nan=1e6) / sc) ** 2, axis=0))
                rp = np.sqrt(np.mean((pers / sc) ** 2, axis=0))
            skill = (
                1.0 - float(np.mean(rm)) / float(np.mean(rp)) if np.mean(rp) > 0 else float('nan')
            )
            out[label] = {'skill': skill, 'n_starts': int(err.shape[0]), 'h_s': steps * self.dt}
        return out

    def _update_selector(self):
        """
        Score the candidates of ``best`` on the window.

        Each as it would be published: shrunk by its factor when ``shrink_to_persistence`` (so
        the choice is between the publications, not between the raw models).
        """
        scores = {}
        for name in self.selector.candidates:
            lam = self.shrink.get(name) if self.config.shrink_to_persistence else None
            r = self.window.rmse(name, lam)
            if r is not None and self.metric_scale is not None:
                scores[name] = float(np.mean(r / self.metric_scale))
        self.selector.update(scores)

    # -- housekeeping (call after publishing, or from a timer) --------------------------------
    def poll_trainer(self) -> bool:
        """
        Fetch the worker's latest weights and statistics (cheap).

        Returns True if new weights wait to be applied by :meth:`apply_agent_weights`. Also flushes
        the queued transitions.
        """
        if self.trainer is None:
            return False
        self.trainer.flush()
        got = self.trainer.poll()
        if self.trainer.error:
            self.agent_status = f'error: {self.trainer.error}'
        if got is None:
            if not self.trainer.alive and not self.agent_status.startswith('error'):
                self.agent_status = 'error: training worker exited'
            return self._agent_weights is not None
        cfg, tensors, stats = got
        self.agent_stats = stats
        self._agent_weights = (cfg, tensors)
        return True

    def apply_agent_weights(self) -> bool:
        """
        Rebuild the predict-side agent from the last synced weights.

        It takes a few ms for per-ddpg: call it right after a publication, when the next state is
        furthest away.
        """
        w = self._agent_weights
        if w is None:
            return False
        self._agent_weights = None
        try:
            self.agent = self._agent_cls.from_state(*w)
        except ShipIdentError as exc:
            self.agent_status = f'error: cannot load the synced weights: {exc}'
            return False
        self.agent_syncs += 1
        self.agent_status = 'training'
        return True

    def reset(self) -> None:
        """Forget everything learned (the stream position too) and start over."""
        from ship_ident.learning.rls import RLS

        self.rls = RLS(seed=self.config.seed, **self.config.rls_hyperparameters)
        self.agent = None
        self.agent_stats = {}
        self._agent_weights = None
        if self.trainer is not None:
            self.trainer.reset()
            self.agent_status = 'starting'
        self.window.reset()
        self.residuals, self.coverage, self._pending_cov = {}, {}, {}
        self.former.reset_stream()
        self.n_transitions = 0
        self.metric_scale = None
        self._maxabs = np.zeros(3)
        self.resumed = False
        self._pending, self._pending_t = {}, None
        self._todo = None
        self.shrink = {}
        self.stack_w = None
        self._recent.clear()

    def close(self) -> None:
        if self.trainer is not None:
            self.trainer.stop()
            self.trainer = None

    # -- outputs ------------------------------------------------------------------------------
    def window_metrics(self) -> Dict[str, dict]:
        out = {}
        for name in self.window.names():
            m = self.window.metrics(name, self.metric_scale)
            if m is not None:
                out[name] = m
        return out

    def rejections(self) -> Dict[str, int]:
        c = dict(self.former.counts)
        if self.trainer is not None:
            c['handoff_dropped'] = self.trainer.dropped_rows
        return c

    # the rolling rollout skill is recomputed at most this often (wall seconds)
    HORIZON_PERIOD_S = 5.0

    def _horizon_throttled(self) -> Dict[str, dict]:
        """
        Return :meth:`horizon_skills`, recomputed at most every ``HORIZON_PERIOD_S`` wall seconds.

        A rollout over the window costs milliseconds per model; at 100 states/s and /diagnostics at
        4 Hz it must not take the node's time from its states.
        """
        now = time.monotonic()
        cached = getattr(self, '_horizon_cache', None)
        if cached is None or now - cached[0] >= self.HORIZON_PERIOD_S:
            cached = self._horizon_cache = (now, self.horizon_skills())
        return cached[1]

    def diagnostics(self) -> dict:
        """Return a flat-ish JSON-able summary (DiagnosticStatus key/values in the node)."""
        d = {
            'states': self.former.n_states,
            'rudders': self.former.n_rudders,
            'transitions': self.n_transitions,
            'warm': self.warm,
            'dt': self.dt,
            'published': self.n_published,
            'published_method': self.last_published_method or '',
            'method': self.config.method,
            'agent': self.agent_label,
            'agent_status': self.agent_status,
            'agent_syncs': self.agent_syncs,
            'best_current': self.selector.current or '',
            'best_switches': self.selector.switches,
            'rejections': self.rejections(),
            'agent_stats': dict(self.agent_stats),
            'window': self.window_metrics(),
            'horizon': self._horizon_throttled(),
            'shrink': {k: [float(x) for x in v] for k, v in self.shrink.items()},
            'arrivals_during_update': self.n_arrivals_during_update,
            'uncertainty': {
                n: s for n, s in ((n, cw.summary()) for n, cw in self.coverage.items()) if s
            },
        }
        return d

    def models(self) -> Dict[str, Tuple[dict, dict]]:
        """(config, tensors) of the learned models that can be saved now."""
        out = {}
        if self.rls.ready:
            out['rls'] = self.rls.get_state()
        if self.agent is not None:
            out[self.agent_label] = self.agent.get_state()
        return out
