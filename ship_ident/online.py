"""Online identification core (no rclpy): what the ``identifier`` node does between its topics.

Pieces, each usable and tested on its own:

* :class:`TransitionFormer` — turns the stream of states and the held rudder into transitions
  ``(s_t, s_t+1)`` on the sample interval ``dt``, with the pairing rules below, and counts every
  rejected input by reason.
* :class:`WindowMetrics` — sliding-window one-step RMSE per DOF of each predictor against what
  actually happened next, persistence's, the skill score and R² (of the state and of the increment).
* :class:`BestSelector` — picks the predictor with the lower window RMSE, with hysteresis.
* :class:`Trainer` — runs the learning agent's ``observe``/``update`` off the subscription path, in a
  separate process (default) or a thread, with a bounded hand-off of transitions and a periodic
  weight sync back to a predict-side copy; :class:`StateGate` lets it time its updates to fall
  between the node's states.
* :class:`OnlineIdentifier` — ties them together: ``on_rudder``, ``on_state`` → a prediction to
  publish, ``diagnostics()``, ``models()`` for saving.

Pairing rules (:class:`TransitionFormer`)
-----------------------------------------
``dt`` is a parameter; 0 means "from the stream": the median of the first ``dt_estimate_samples``
positive intervals (states before that are counted ``dt_estimation`` and not paired). A state of
stamp ``t`` following the last paired state (stamp ``t0``) of the same segment:

* ``t - t0 < 0.5 dt`` (faster than ``dt``): not paired (``decimated``), but predicted for;
* ``0.5 dt <= t - t0 <= 1.5 dt``: the transition ``(s_t0, s_t)`` is formed;
* ``t - t0 > 1.5 dt``: a ``gap`` — no transition across it, pairing restarts at ``t``;
* ``t == t0``: ``duplicate``, rejected;
* ``t < t0``: a jump backwards. One such message alone is ``out_of_order`` (rejected); if the next
  state continues from it (later than it, within 1.5 dt, still before ``t0``), the jump is
  *sustained* — a bag looping or an older bag of a series — and a new segment starts there
  (``segments`` counter): what was learned is kept, pairing restarts in the new segment.
  The state that opened the segment gets no prediction (it was judged before it was confirmed).
* ``t - t0 > max_forward_jump`` (default 60 s of stream time): a jump far ahead, judged like a jump
  back: alone it is ``future_stamp`` (dropped; pairing goes on from ``t0``, so one garbage stamp
  costs no good data), sustained it opens a new segment (a later bag, a long outage).
* a header stamp with ``nanosec >= 1e9`` is not a valid ``builtin_interfaces/Time``: the node
  rejects it as ``bad_stamp`` before it gets here (:meth:`TransitionFormer.reject`).

The rudder (``std_msgs/Float64`` carries no stamp) is held from message to message, as a control
loop would hold it. Each state is paired with the rudder that was held when the state was
*published*: the latest rudder whose publication time (the DDS source timestamp the node passes as
``src``) precedes the state's. So the pairing does not depend on the order in which a busy node
happens to process its two subscriptions (a node that fell behind may find a second of rudders
queued ahead of the states); without publication times the arrival order stands in. The rudder's
age is measured on the state stream's own clock, so it does not matter whether the node runs on wall
or simulated time: a rudder is dated by the stamp of the latest state published before it.
At a state of stamp ``t`` the held rudder is *stale* when ``t - date > rudder_timeout``; the default
``rudder_timeout = 0`` means 2.5·dt, i.e. the rudder must have been refreshed since the state
before last (one lost rudder message at the state rate is tolerated, two are not). A state with a
stale rudder is still predicted for with the held value (as a control loop would hold it), counted
``stale_rudder``, and not paired on either side. A state before any rudder is ``no_rudder``.

Values: NaN/Inf or beyond physical limits (``|u|, |v| > 100 m/s``, ``|r| > 10 rad/s``,
``|delta| > pi/2``) are ``nonfinite`` / ``out_of_range``; stamps ``<= 0`` are ``zero_stamp``. None of
the rejected inputs reaches a method, the scaler or the window.

Scaling (why learned weights stay valid)
----------------------------------------
The agent's MaxAbs scaler (Eq. 21) and, for ``per-ddpg``, the one-step scale sigma_delta, are fitted
once on the first ``warmup_samples`` transitions and then fixed for the life of the model: later
values beyond the warm-up maximum are simply > 1 in normalised units, the weights keep their
meaning, and a saved model carries the scaler it was trained with. RLS keeps its scale current
exactly instead (see :mod:`ship_ident.learning.rls`). Nothing is published before the warm-up ends.
"""
from __future__ import annotations

import dataclasses
import math
import os
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from ship_ident.errors import ShipIdentError

REJECTION_REASONS = ('nonfinite', 'out_of_range', 'zero_stamp', 'duplicate', 'out_of_order', 'no_rudder',
                     'stale_rudder', 'gap', 'decimated', 'dt_estimation', 'rudder_nonfinite',
                     'rudder_out_of_range', 'handoff_dropped', 'future_stamp', 'bad_stamp')
# ``gap``, ``decimated``, ``stale_rudder``, ``dt_estimation`` are states that were *predicted for*
# but not paired; the others were dropped. ``segments`` counts sustained jumps back.

U_MAX = 100.0        # m/s   (|u|, |v|): no ship moves at 200 knots
R_MAX = 10.0         # rad/s (|r|): about 570 deg/s
DELTA_MAX = math.pi / 2
_HISTORY = 256       # rudders / state source times remembered for the pairing (bounded)


class OnlineError(ShipIdentError):
    """Bad configuration of the online identifier, or a trainer that failed."""


# =============================================================================================
# transitions
# =============================================================================================
@dataclass
class StateEvent:
    """What :meth:`TransitionFormer.on_state` made of one state message."""

    t: float
    s: Optional[np.ndarray] = None          # [u, v, r, delta] SI, None when dropped
    predict: bool = False                    # a prediction may be published for it
    reason: Optional[str] = None             # rejection / not-paired reason, None when paired or first
    transition: Optional[Tuple[np.ndarray, np.ndarray]] = None   # (s_prev, s) formed by this state
    prev_t: Optional[float] = None           # stamp of s_prev when a transition was formed
    new_segment: bool = False


class TransitionFormer:
    """Pairs states on the interval ``dt`` (see the module docstring for the rules)."""

    def __init__(self, dt: float = 0.0, gap_factor: float = 1.5, min_factor: float = 0.5,
                 rudder_timeout: float = 0.0, dt_estimate_samples: int = 10, max_forward_jump: float = 60.0):
        if not (dt >= 0 and math.isfinite(dt)):
            raise OnlineError(f'dt must be >= 0 (0 = from the stream), got {dt}')
        if not gap_factor > 1.0:
            raise OnlineError(f'gap_factor must be > 1, got {gap_factor}')
        if not 0.0 <= min_factor < 1.0:
            raise OnlineError(f'min_factor must be in [0, 1), got {min_factor}')
        if not (rudder_timeout >= 0 and math.isfinite(rudder_timeout)):
            raise OnlineError(f'rudder_timeout must be >= 0 (0 = 2.5 dt), got {rudder_timeout}')
        if not max_forward_jump > 0:
            raise OnlineError(f'max_forward_jump must be > 0 s, got {max_forward_jump}')
        if dt_estimate_samples < 1:
            raise OnlineError(f'dt_estimate_samples must be >= 1, got {dt_estimate_samples}')
        self.dt = float(dt)
        self.dt_from_stream = dt == 0
        self.gap_factor = float(gap_factor)
        self.min_factor = float(min_factor)
        self._rudder_timeout = float(rudder_timeout)
        self.dt_estimate_samples = int(dt_estimate_samples)
        self.max_forward_jump = float(max_forward_jump)
        self.counts: Dict[str, int] = {k: 0 for k in REJECTION_REASONS}
        self.counts['segments'] = 0
        self.n_states = 0
        self.n_rudders = 0
        self.n_transitions = 0
        self._seq = 0.0
        self.reset_stream()

    def reset_stream(self) -> None:
        """Forget the stream position (not the counters, not dt)."""
        self._rudders: deque = deque(maxlen=_HISTORY)   # (source time, value), in arrival order
        self._states_src: deque = deque(maxlen=_HISTORY)  # (source time, stamp) of accepted states
        self._cur_rudder: Optional[float] = None      # the rudder chosen for the state being judged
        self._cur_date: Optional[float] = None        # and its date (a state stamp), None = fresh
        self._last_t: Optional[float] = None           # latest state stamp accepted in this segment
        self._anchor: Optional[Tuple[float, np.ndarray]] = None   # last state that can start a pair
        self._pending = None     # (t, s, fresh, src, reason): candidate start of a segment
        self._intervals: List[float] = []
        self._est_last_t: Optional[float] = None
        self._cur_src = 0.0

    @property
    def dt_known(self) -> bool:
        return self.dt > 0

    @property
    def rudder_timeout(self) -> float:
        if self._rudder_timeout > 0:
            return self._rudder_timeout
        return 2.5 * self.dt if self.dt > 0 else math.inf

    @property
    def rudder(self) -> Optional[float]:
        """The latest rudder angle received (rad), None before any."""
        return self._rudders[-1][1] if self._rudders else None

    def _src(self, src) -> float:
        # publication time of a message; without one, the arrival order stands in for it
        if src:
            self._seq = float(src)
        else:
            self._seq += 1e-3
        return self._seq

    def _count(self, reason: str) -> None:
        self.counts[reason] = self.counts.get(reason, 0) + 1

    # -- inputs -------------------------------------------------------------------------------
    def on_rudder(self, delta: float, src: Optional[float] = None) -> bool:
        """Hold a new rudder angle (rad, core convention), published at ``src`` (see :meth:`on_state`).
        Returns False (and counts) if rejected."""
        try:
            delta = float(delta)
        except (TypeError, ValueError):
            self._count('rudder_nonfinite')
            return False
        if not math.isfinite(delta):
            self._count('rudder_nonfinite')
            return False
        if abs(delta) > DELTA_MAX:
            self._count('rudder_out_of_range')
            return False
        self.n_rudders += 1
        self._rudders.append((self._src(src), delta))
        return True

    def _choose_rudder(self, src: float) -> bool:
        """The rudder held when the state was published: the latest one published before it."""
        rs = self._rudders
        chosen = None
        for i in range(len(rs) - 1, -1, -1):
            if rs[i][0] <= src:
                chosen = i
                break
        if chosen is None:
            return False
        r_src, value = rs[chosen]
        for _ in range(chosen):          # older ones can serve no later state
            rs.popleft()
        # date: the stamp of the latest state published before this rudder
        date = None
        ss = self._states_src
        for i in range(len(ss) - 1, -1, -1):
            if ss[i][0] < r_src:
                date = ss[i][1]
                break
        if date is None and len(ss) == ss.maxlen and ss[0][0] >= r_src:
            date = -math.inf             # older than every state remembered: stale
        self._cur_rudder, self._cur_date = value, date
        return True

    def _rudder_fresh(self, t: float) -> bool:
        if self._cur_date is None:       # published before any state of this segment: fresh
            return True
        age = t - self._cur_date
        return age <= self.rudder_timeout + 1e-9 * max(1.0, abs(t))

    def reject(self, reason: str) -> StateEvent:
        """Count a state the caller found bad before it could be judged here (e.g. ``bad_stamp``:
        a header stamp with nanosec >= 1e9, an invalid builtin_interfaces/Time)."""
        self.n_states += 1
        self._count(reason)
        return StateEvent(t=math.nan, reason=reason)

    def on_state(self, t: float, u: float, v: float, r: float, src: Optional[float] = None) -> StateEvent:
        """Judge one state (stamp ``t`` s, ``u, v, r`` SI FRD); ``src``: its publication time (any
        clock shared with the rudder's, e.g. the DDS source timestamp in ns), None = arrival order."""
        self.n_states += 1
        ev = StateEvent(t=float(t))
        src = self._src(src)
        vals = (t, u, v, r)
        if not all(math.isfinite(x) for x in vals):
            self._count('nonfinite')
            ev.reason = 'nonfinite'
            return ev
        if abs(u) > U_MAX or abs(v) > U_MAX or abs(r) > R_MAX:
            self._count('out_of_range')
            ev.reason = 'out_of_range'
            return ev
        if t <= 0.0:
            self._count('zero_stamp')
            ev.reason = 'zero_stamp'
            return ev
        if not self._choose_rudder(src):
            self._count('no_rudder')
            ev.reason = 'no_rudder'
            return ev
        self._cur_src = src

        if not self.dt_known:
            return self._estimate_dt(ev, u, v, r)

        last = self._last_t
        if last is not None and t == last:
            self._count('duplicate')
            ev.reason = 'duplicate'
            return ev
        if last is not None and t < last:
            return self._jump(ev, u, v, r, 'out_of_order')
        if last is not None and t - last > self.max_forward_jump:
            return self._jump(ev, u, v, r, 'future_stamp')
        # t continues the stream: a pending candidate segment was a single late (or future) message
        if self._pending is not None:
            self._count(self._pending[4])
            self._pending = None
        return self._accept(ev, u, v, r)

    # -- helpers ------------------------------------------------------------------------------
    def _state(self, u, v, r) -> np.ndarray:
        return np.array([u, v, r, self._cur_rudder], dtype=float)

    def _estimate_dt(self, ev: StateEvent, u, v, r) -> StateEvent:
        t = ev.t
        if self._est_last_t is not None:
            d = t - self._est_last_t
            if d > 0:
                self._intervals.append(d)
            elif d < 0:
                self._intervals.clear()       # a jump back while estimating: start over
        self._est_last_t = t
        if len(self._intervals) >= self.dt_estimate_samples:
            self.dt = float(np.median(self._intervals))
            self._intervals.clear()
            # this state is the first of the stream proper
            self._last_t = None
            return self._accept(ev, u, v, r)
        self._count('dt_estimation')
        ev.reason = 'dt_estimation'
        return ev

    def _jump(self, ev: StateEvent, u, v, r, reason: str) -> StateEvent:
        """A jump back (``out_of_order``) or far ahead (``future_stamp``, more than
        ``max_forward_jump`` s): a candidate new segment, confirmed only by the next state."""
        t = ev.t
        # the rudder's date is on the old segment's clock: the new segment's rudders are judged
        # from its own states on
        fresh = True
        if self._pending is not None:
            pt, ps, pfresh, psrc, preason = self._pending
            d = t - pt
            if 0 < d <= self.gap_factor * self.dt:
                # sustained: a new segment starting at the pending state
                self._pending = None
                self._count('segments')
                self._last_t = pt
                self._anchor = (pt, ps) if pfresh else None
                self._states_src.clear()
                self._states_src.append((psrc, pt))
                self._cur_date = None if self._cur_date is None or self._cur_date == -math.inf else pt
                ev.new_segment = True
                return self._accept(ev, u, v, r)
            # not a continuation of the candidate: the candidate was a single bad message;
            # this one becomes the new candidate
            self._count(preason)
        self._pending = (t, self._state(u, v, r), fresh, self._cur_src, reason)
        ev.reason = reason            # provisional: counted when resolved (see above / on_state)
        return ev

    def _accept(self, ev: StateEvent, u, v, r) -> StateEvent:
        t = ev.t
        s = self._state(u, v, r)
        ev.s = s
        ev.predict = True
        fresh = self._rudder_fresh(t)
        anchor = self._anchor
        prev = self._last_t
        self._last_t = t
        self._states_src.append((self._cur_src, t))
        gap = prev is not None and t - prev > self.gap_factor * self.dt
        if gap:                          # a gap in the stream: nothing is paired across it
            self._count('gap')
            ev.reason = 'gap'
            anchor = None
        if not fresh:
            self._count('stale_rudder')
            ev.reason = 'stale_rudder'
            self._anchor = None
            return ev
        if anchor is None:
            self._anchor = (t, s)
            return ev
        d = t - anchor[0]
        if d < self.min_factor * self.dt:
            self._count('decimated')
            ev.reason = 'decimated'
            return ev
        if d > self.gap_factor * self.dt:    # (after decimated states: the anchor is older than prev)
            self._count('gap')
            ev.reason = 'gap'
            self._anchor = (t, s)
            return ev
        ev.transition = (anchor[1], s)
        ev.prev_t = anchor[0]
        self._anchor = (t, s)
        self.n_transitions += 1
        return ev

    @property
    def anchor_t(self) -> Optional[float]:
        return None if self._anchor is None else self._anchor[0]


# =============================================================================================
# window metrics
# =============================================================================================
class WindowMetrics:
    """Sliding window of the last ``size`` transitions and each predictor's one-step error on them.

    ``add(s_prev, s_next, predictions)``: ``predictions`` maps a name to the next [u, v, r] predicted
    at ``s_prev`` (None: that predictor had none); persistence (``s_prev`` itself) is always added.
    Each predictor is judged on the rows of the window where it predicted. Fixed-size NumPy rings:
    O(1) per transition, no Python objects per row, bounded memory.
    """

    def __init__(self, size: int = 600):
        if size < 2:
            raise OnlineError(f'diagnostics window must hold >= 2 transitions, got {size}')
        self.size = int(size)
        self._y = np.zeros((self.size, 3))        # actual s_t+1 [u, v, r]
        self._incr = np.zeros((self.size, 3))     # actual increment
        self._err: Dict[str, np.ndarray] = {}     # name -> (size, 3) errors, NaN where it did not predict
        self._i = 0
        self._n = 0
        self.n_added = 0

    def reset(self) -> None:
        self.__init__(self.size)

    def add(self, s_prev: np.ndarray, s_next: np.ndarray, predictions: Dict[str, Optional[np.ndarray]]):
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
        e = e[:self._n]
        ok = ~np.isnan(e[:, 0])
        return ok, e

    def count(self, name: str) -> int:
        r = self._rows(name)
        return 0 if r is None else int(np.count_nonzero(r[0]))

    def rmse(self, name: str) -> Optional[np.ndarray]:
        """Window RMSE per DOF (SI), or None when the predictor has fewer than 2 rows."""
        r = self._rows(name)
        if r is None or np.count_nonzero(r[0]) < 2:
            return None
        a = r[1][r[0]]
        return np.sqrt(np.mean(a * a, axis=0))

    def metrics(self, name: str, scale: Optional[np.ndarray] = None) -> Optional[dict]:
        """RMSE per DOF (SI), its mean in normalised units (``scale`` = MaxAbs of u, v, r), the skill
        against persistence on the same rows, R² of the next state and of the increment per DOF."""
        r = self._rows(name)
        if r is None or np.count_nonzero(r[0]) < 2:
            return None
        ok, e = r
        err = e[ok]
        y = self._y[:self._n][ok]
        incr = self._incr[:self._n][ok]
        sse = np.sum(err * err, axis=0)
        rmse = np.sqrt(sse / err.shape[0])
        p_rmse = np.sqrt(np.mean(incr * incr, axis=0))      # persistence on exactly these rows
        sst = np.sum((y - y.mean(axis=0)) ** 2, axis=0)
        sst_i = np.sum((incr - incr.mean(axis=0)) ** 2, axis=0)
        with np.errstate(divide='ignore', invalid='ignore'):
            r2 = np.where(sst > 0, 1.0 - sse / sst, np.nan)
            r2i = np.where(sst_i > 0, 1.0 - sse / sst_i, np.nan)
        sc = np.ones(3) if scale is None else np.asarray(scale, dtype=float)[:3]
        mean_norm = float(np.mean(rmse / sc))
        p_mean_norm = float(np.mean(p_rmse / sc))
        skill = 1.0 - mean_norm / p_mean_norm if p_mean_norm > 0 else float('nan')
        return {'n': int(err.shape[0]), 'rmse': rmse, 'rmse_mean_norm': mean_norm,
                'persistence_rmse_mean_norm': p_mean_norm, 'skill': float(skill), 'r2': r2, 'r2_increment': r2i}


class BestSelector:
    """Chooses the candidate with the lower window RMSE, switching only when another candidate has
    been better by ``margin`` (relative) for ``patience`` consecutive evaluations (hysteresis)."""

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
        avail = {k: v for k, v in scores.items() if k in self.candidates and v is not None and math.isfinite(v)}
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


# =============================================================================================
# trainer
# =============================================================================================
def _die_with_parent(parent_pid: int) -> None:
    """Linux: ask the kernel to SIGKILL this process when its parent dies (PR_SET_PDEATHSIG), a
    second line behind the loop's own parent check, so a SIGKILLed node never leaves a worker."""
    if not sys.platform.startswith('linux'):
        return
    try:
        import ctypes
        import signal
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        if os.getppid() != parent_pid:       # the parent died before the request was made
            os._exit(0)
    except (OSError, AttributeError):
        pass


TRAINER_PRIORITIES = ('idle', 'background', 'normal')


def _lower_priority(priority: str) -> str:
    """Lower the calling process's CPU priority; returns what was applied.

    ``idle`` = Linux ``SCHED_IDLE``: the worker runs only on CPU time nobody else wants, and the
    scheduler treats a core that runs nothing else as idle, so other tasks' wake-ups may land there at
    once (on the 2-core test machine its effect on the node's latency against ``nice 10`` was within
    the run-to-run noise: docs/online.md). ``background`` = nice 10 (the fallback where SCHED_IDLE is
    missing); ``normal`` = unchanged. Lowering one's own priority needs no privilege."""
    if priority == 'normal':
        return 'normal'
    if priority == 'idle' and hasattr(os, 'SCHED_IDLE'):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return 'idle'
        except OSError:
            pass
    try:
        os.nice(10)
        return 'background'
    except OSError:
        return 'normal'


class StateGate:
    """Tells the training worker when the node's next state is due, so that its updates fall between
    states instead of across their arrival.

    A few doubles in shared memory (a ``multiprocessing.RawArray``: a spawned worker reads what the
    node writes, without a message or a lock): ``busy`` (the arrival time of the state being handled,
    0 = none), ``seq`` (states handled so far), ``due`` (when the next state is expected,
    ``time.monotonic()`` s, a system-wide clock), ``period`` (the median interval of the last
    arrivals, wall time; 0 = no regular stream), ``handle`` (how long handling a state takes, s) and
    ``computing`` (1 while the worker runs an update; read by the node's diagnostics). The node calls
    :meth:`arrived` when a state comes in and :meth:`done` once its prediction is published (a
    ``done`` without an ``arrived`` before it does nothing); the worker calls :meth:`wait_for_slot`
    before each burst of updates.

    Why: on the 2-core test machine a worker computing while the node handled a state made the
    node's ``publish()`` take 0.7-1 ms of wall time for 0.08 ms of its CPU time, even with the worker
    at ``SCHED_IDLE`` (no CPU priority cured it: docs/online.md); not computing then does.
    """

    BUSY, SEQ, DUE, PERIOD, HANDLE, COMPUTING = range(6)
    MIN_PAUSE_S = 0.05        # the worker waits at most max(this, 2.5 periods) for one slot
    STALE_BUSY_S = 0.05       # a state "being handled" for longer (an exception on the way) is ignored

    def __init__(self, shared=None, keep: int = 16):
        if shared is None:
            import multiprocessing as mp
            shared = mp.RawArray('d', 6)
        self.shared = shared
        self._arrivals = deque(maxlen=keep + 1)
        self._since = 0.0             # arrival of the state being handled (0 = none)

    # -- the node's side (its executor thread) ---------------------------------------------------
    def arrived(self, now: Optional[float] = None) -> None:
        now = time.monotonic() if now is None else now
        a = self._arrivals
        if a and now - a[-1] > 1.0:       # the stream paused: its old rhythm means nothing
            a.clear()
        a.append(now)
        self._since = now
        self.shared[self.BUSY] = now

    def done(self, now: Optional[float] = None) -> None:
        if not self._since:
            return
        now = time.monotonic() if now is None else now
        sh, a = self.shared, self._arrivals
        if len(a) >= 3:
            per = float(np.median(np.diff(np.asarray(a))))
            sh[self.PERIOD] = per
            sh[self.DUE] = a[-1] + per
        else:
            sh[self.PERIOD] = 0.0
        sh[self.HANDLE] += 0.1 * (min(now - self._since, 0.05) - sh[self.HANDLE])
        self._since = 0.0
        sh[self.SEQ] += 1.0
        sh[self.BUSY] = 0.0

    # -- the worker's side ------------------------------------------------------------------------
    def wait_for_slot(self, need: float, margin: float = 5e-4, poll: float = 2.5e-4) -> Tuple[float, float]:
        """Wait until ``need`` seconds of work fit before the next state is due, or until a state
        has just been handled (the longest gap before the next one starts then, so at least one burst
        per state goes through even when it does not fit). Returns at once when no regular stream
        comes or the next state is overdue by two periods. Returns ``(waited, available)``: the
        seconds waited and those left before the next state is due (``inf`` = no stream)."""
        sh = self.shared
        t0 = now = time.monotonic()
        seq0 = sh[self.SEQ]
        end = t0 + max(self.MIN_PAUSE_S, 2.5 * sh[self.PERIOD])
        while now < end:
            busy = sh[self.BUSY]
            if busy > 0.0 and now - busy < self.STALE_BUSY_S:
                time.sleep(poll)                     # a state is being handled right now
                now = time.monotonic()
                continue
            per, due = sh[self.PERIOD], sh[self.DUE]
            if per <= 0.0 or now > due + 2.0 * per:
                return now - t0, math.inf            # no regular stream (or it stopped)
            slack = margin + 0.1 * per
            if sh[self.SEQ] != seq0 or now + need + slack <= due:
                return now - t0, max(0.0, due - slack - now)
            wake = due + sh[self.HANDLE] - poll       # about when the next state will have been handled
            time.sleep(min(max(wake - now, poll), end - now))
            now = time.monotonic()
        return now - t0, 0.0


def _trainer_loop(cmd_q, out_q, method_name: str, seed: int, hyperparameters: dict, initial,
                  updates_per_sample: float, sync_period_s: float, burst: int, warmup: int,
                  torch_threads: int, in_process: bool, parent_pid: int, idle_pause_s: float,
                  priority: str = 'idle', duty: float = 1.0, gate_shared=None, between_states: bool = False):
    """Body of the training worker (a process or a thread). Never raises: errors go to ``out_q``.

    The method fits its own normalisation on its first transitions (``per-ddpg``: its ``warmup``
    hyperparameter, set to the node's ``warmup_samples``); this loop only starts calling ``update``
    once ``warmup`` transitions were observed (at once when resuming from ``initial``).
    With ``updates_per_sample`` = 0 it updates continuously while transitions keep coming (it pauses
    when none arrived for ``idle_pause_s``), otherwise it spends that many updates per transition.
    ``duty`` < 1 rests after each burst of updates so that training takes at most that fraction of
    the wall time (of one core). ``gate_shared`` is a :class:`StateGate`'s memory: the loop marks
    there when it computes, and with ``between_states`` each burst is started only when it fits
    before the node's next state is due, or right after a state was handled, and holds as many
    updates as fit (at least one).
    """
    try:
        if in_process:
            import signal
            signal.signal(signal.SIGINT, signal.SIG_IGN)    # the parent decides when we stop
            # Never wait at exit for undelivered messages: with the parent gone (SIGKILL) nobody reads
            # the pipe, and multiprocessing's exit handler would join the feeder thread forever
            # (observed: orphaned workers blocked in pipe_write after a fault test killed the node).
            out_q.cancel_join_thread()
            cmd_q.cancel_join_thread()
            _die_with_parent(parent_pid)
            _lower_priority(priority)
        try:
            import torch
            torch.set_num_threads(max(1, int(torch_threads)))
        except Exception:   # torch missing is fine for numpy methods
            pass
        from ship_ident.learning.base import make_method, method_class

        def fresh():
            return make_method(method_name, seed=seed, **hyperparameters)

        if initial is not None:
            cfg, tensors = initial
            method = method_class(method_name).from_state(cfg, tensors)
            # the online learning-rate floor applies to a resumed model too (one saved with a floor of
            # 0 whose schedule has run out would otherwise never adapt again)
            hp0 = getattr(method, 'hp', None)
            if 'lr_final_fraction' in hyperparameters and dataclasses.is_dataclass(hp0) \
                    and hasattr(hp0, 'lr_final_fraction'):
                method.hp = dataclasses.replace(hp0, lr_final_fraction=float(hyperparameters['lr_final_fraction']))
        else:
            method = fresh()
        warm = initial is not None
        n_obs = 0
        n_updates = 0
        credit = 0.0
        last_sync = last_data = last_parent_check = time.monotonic()
        rate_t0, rate_n0 = last_sync, 0
        updates_per_s = 0.0
        stats: dict = {}
        dirty = initial is not None
        running = True
        t_train = 0.0

        def buffer_stats():
            buf = getattr(method, 'buffer', None)
            cap = getattr(getattr(method, 'hp', None), 'buffer_size', None)
            out = {}
            if buf is not None:
                try:
                    out['buffer_fill'] = int(len(buf))
                except TypeError:
                    pass
            if cap is not None:
                out['buffer_size'] = int(cap)
            return out

        def send_state(reason):
            nonlocal dirty
            try:
                cfg, tensors = method.get_state()
            except Exception as exc:      # not warmed up yet: nothing to send
                if reason != 'periodic':
                    out_q.put(('state', reason, None, None, {'error': str(exc)}), timeout=10.0)
                return
            msg = ('state', reason, cfg, tensors,
                   {**stats, **buffer_stats(), 'n_observed': n_obs, 'n_updates': n_updates,
                    'updates_per_s': updates_per_s, 'train_s': t_train, 'paused_s': t_paused,
                    'update_ms': update_s * 1e3})
            if reason == 'periodic':
                try:
                    out_q.put_nowait(msg)
                except queue.Full:
                    return
            else:
                out_q.put(msg, timeout=10.0)
            dirty = False

        rest_until = 0.0       # duty cycle: no update before this (monotonic s)
        gate = StateGate(gate_shared) if gate_shared is not None else None
        wait_gate = gate if between_states else None
        update_s = 0.005       # running estimate of one update's duration (s), for the gate
        t_paused = 0.0         # s spent waiting for a slot between states

        def can_update(now):
            if not warm or now < rest_until:
                return False
            if updates_per_sample == 0:
                return now - last_data <= idle_pause_s
            return credit >= 1.0

        while running:
            now = time.monotonic()
            if in_process and now - last_parent_check > 1.0:
                last_parent_check = now
                if os.getppid() != parent_pid:       # the node died without stopping us
                    break
            block = not can_update(now)
            try:
                wait = min(0.05, max(0.001, rest_until - now)) if now < rest_until else 0.05
                item = cmd_q.get(timeout=wait) if block else cmd_q.get_nowait()
            except queue.Empty:
                item = None
            while item is not None:
                kind = item[0]
                if kind == 'data':
                    rows = item[1]
                    for row in rows:
                        method.observe(row[:4], row[4:])
                    n_obs += len(rows)
                    if len(rows):
                        last_data = time.monotonic()
                    if not warm and n_obs >= warmup:
                        warm = True
                        credit += updates_per_sample * n_obs
                    elif warm:
                        credit += updates_per_sample * len(rows)
                elif kind == 'sync':
                    send_state('sync')
                elif kind == 'reset':
                    method = fresh()
                    warm, credit, n_obs, n_updates, stats, t_train = False, 0.0, 0, 0, {}, 0.0
                    try:
                        out_q.put(('reset_done',), timeout=10.0)
                    except queue.Full:
                        pass
                elif kind == 'stop':
                    running = False
                    break
                try:
                    item = cmd_q.get_nowait()
                except queue.Empty:
                    item = None
            if not running:
                break
            now = time.monotonic()
            if can_update(now):
                k = burst if updates_per_sample == 0 else int(min(burst, credit))
                if wait_gate is not None:
                    waited, available = wait_gate.wait_for_slot(1.25 * update_s)
                    t_paused += waited
                    if available < math.inf:      # as many updates as fit before the next state, >= 1
                        k = max(1, min(k, int(available / (1.25 * update_s))))
                if gate is not None:
                    gate.shared[gate.COMPUTING] = 1.0
                t0 = time.perf_counter()
                st = method.update(k)
                spent = time.perf_counter() - t0
                if gate is not None:
                    gate.shared[gate.COMPUTING] = 0.0
                update_s += 0.1 * (spent / k - update_s)
                t_train += spent
                if duty < 1.0:
                    rest_until = time.monotonic() + spent * (1.0 - duty) / duty
                if isinstance(st, dict):
                    stats = {key: val for key, val in st.items()
                             if isinstance(val, (int, float, str, bool)) or val is None}
                n_updates += k
                if updates_per_sample > 0:
                    credit -= k
                dirty = True
            now = time.monotonic()
            if now - rate_t0 >= 1.0:
                updates_per_s = (n_updates - rate_n0) / (now - rate_t0)
                rate_t0, rate_n0 = now, n_updates
            if warm and dirty and now - last_sync >= sync_period_s:
                if wait_gate is not None:
                    t_paused += wait_gate.wait_for_slot(2.0 * update_s)[0]    # get_state + pickling: ~ an update
                last_sync = now
                send_state('periodic')
    except BaseException as exc:   # report, never hang the node
        try:
            out_q.put(('error', f'{type(exc).__name__}: {exc}'), timeout=1.0)
        except Exception:
            pass


class Trainer:
    """Runs a method's ``observe``/``update`` in a worker, off the caller's thread.

    ``mode='process'`` (default) uses a spawned process: training never holds the caller's GIL.
    ``mode='thread'`` uses a thread (the GIL is shared: measure before choosing it).
    Transitions go through a bounded queue (``queue_size`` batches; a full queue drops the batch
    and counts it); weights come back every ``sync_period_s`` as ``(config, tensors)``, from which the
    caller rebuilds its own predict-side copy (:meth:`poll`). With ``between_states`` (default) the
    caller marks each state's arrival and the end of its handling (:meth:`state_arrived`,
    :meth:`state_done`) and the worker times its updates to fall between states (:class:`StateGate`).
    """

    def __init__(self, method_name: str, seed: int = 0, hyperparameters: Optional[dict] = None,
                 initial=None, updates_per_sample: float = 0.0, sync_period_s: float = 1.0, burst: int = 4,
                 warmup: int = 300, mode: str = 'process', queue_size: int = 64, batch_rows: int = 256,
                 torch_threads: int = 1, idle_pause_s: float = 5.0, priority: str = 'idle',
                 duty: float = 1.0, between_states: bool = True):
        if mode not in ('process', 'thread'):
            raise OnlineError(f'trainer mode must be process or thread, got {mode!r}')
        if priority not in TRAINER_PRIORITIES:
            raise OnlineError(f'trainer priority must be one of {", ".join(TRAINER_PRIORITIES)}, got {priority!r}')
        if not 0.0 < duty <= 1.0:
            raise OnlineError(f'trainer duty must be in (0, 1], got {duty}')
        if updates_per_sample < 0:
            raise OnlineError(f'updates_per_sample must be >= 0, got {updates_per_sample}')
        self.method_name = method_name
        self.mode = mode
        self.max_rows = max(1, int(batch_rows))     # flushed at the latest when this many wait
        self._rows: List[np.ndarray] = []
        self.dropped_rows = 0
        self.sent_rows = 0
        self.error: Optional[str] = None
        self.last_stats: dict = {}
        self.gate = StateGate()           # where the worker shows it computes (and, between_states, waits)
        self.between_states = bool(between_states)
        args = (method_name, int(seed), dict(hyperparameters or {}), initial, float(updates_per_sample),
                float(sync_period_s), int(burst), int(warmup), int(torch_threads), mode == 'process', os.getpid(),
                float(idle_pause_s), priority, float(duty), self.gate.shared, self.between_states)
        if mode == 'process':
            import multiprocessing as mp
            ctx = mp.get_context('spawn')
            self._cmd = ctx.Queue(maxsize=queue_size)
            self._out = ctx.Queue(maxsize=2)
            self._worker = ctx.Process(target=_trainer_loop, args=(self._cmd, self._out) + args,
                                       name=f'ship_ident-trainer-{method_name}', daemon=True)
        else:
            self._cmd = queue.Queue(maxsize=queue_size)
            self._out = queue.Queue(maxsize=2)
            self._worker = threading.Thread(target=_trainer_loop, args=(self._cmd, self._out) + args,
                                            name=f'trainer-{method_name}', daemon=True)
        self._worker.start()
        self._lock = threading.Lock()
        self._latest = None
        self._replies: queue.Queue = queue.Queue()
        self._closing = False
        self._receiver = threading.Thread(target=self._receive, name=f'trainer-receiver-{method_name}', daemon=True)
        self._receiver.start()

    @property
    def alive(self) -> bool:
        return self._worker.is_alive()

    def state_arrived(self) -> bool:
        """Mark a state's arrival; True if the worker was computing an update at that moment."""
        self.gate.arrived()
        return self.gate.shared[StateGate.COMPUTING] > 0.0

    def state_done(self) -> None:
        self.gate.done()

    def submit(self, s: np.ndarray, s_next: np.ndarray) -> None:
        """Queue one transition locally; :meth:`flush` (called from :meth:`poll`, or when
        ``max_rows`` are waiting) hands them to the worker in one batch."""
        self._rows.append(np.concatenate([s, s_next]))
        if len(self._rows) >= self.max_rows:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        rows = np.asarray(self._rows)
        self._rows = []
        try:
            self._cmd.put_nowait(('data', rows))
            self.sent_rows += len(rows)
        except queue.Full:
            self.dropped_rows += len(rows)

    # Everything the worker sends is read by one receiver thread, blocked in the queue's read (which
    # releases the GIL). Reading in the caller's thread was measured to stall it for up to 2 s: a
    # non-blocking get returns as soon as the first bytes of a 0.5 MB weight message are there and
    # then blocks until the worker, busy training, has written the rest through its pipe.
    def _receive(self):
        while not self._closing:
            try:
                msg = self._out.get(timeout=0.2)
            except queue.Empty:
                if not self._worker.is_alive():
                    try:
                        msg = self._out.get_nowait()
                    except Exception:
                        return
                else:
                    continue
            except (EOFError, OSError, ValueError):
                return
            kind = msg[0]
            if kind == 'state':
                if msg[4]:
                    self.last_stats = msg[4]
                if msg[1] == 'sync':
                    self._replies.put(msg)
                elif msg[2] is not None:
                    with self._lock:
                        self._latest = msg
            elif kind == 'error':
                self.error = msg[1]
                self._replies.put(msg)
            elif kind == 'reset_done':
                self._replies.put(msg)

    def poll(self):
        """Latest ``(config, tensors, stats)`` the worker synced since the last call, or None (never
        blocks: a receiver thread collects them)."""
        with self._lock:
            latest, self._latest = self._latest, None
        if latest is None:
            return None
        return latest[2], latest[3], latest[4]

    def _reply(self, kinds, deadline):
        while time.monotonic() < deadline:
            try:
                msg = self._replies.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                return None
            if msg[0] in kinds:
                return msg
        return None

    def request_state(self, timeout: float = 10.0):
        """Ask for the current weights now and wait for them (for a save); None on timeout."""
        self.flush()
        try:
            self._cmd.put(('sync',), timeout=timeout)
        except queue.Full:
            return None
        msg = self._reply(('state', 'error'), time.monotonic() + timeout)
        if msg is None or msg[0] == 'error' or msg[2] is None:
            return None
        return msg[2], msg[3], msg[4]

    def reset(self, timeout: float = 10.0) -> bool:
        self._rows = []
        with self._lock:
            self._latest = None
        try:
            self._cmd.put(('reset',), timeout=timeout)
        except queue.Full:
            return False
        return self._reply(('reset_done',), time.monotonic() + timeout) is not None

    def stop(self, timeout: float = 5.0) -> None:
        try:
            self._cmd.put(('stop',), timeout=1.0)
        except Exception:
            pass
        self._worker.join(timeout)
        self._closing = True
        self._receiver.join(2.0)
        if self.mode == 'process' and self._worker.is_alive():
            self._worker.terminate()
            self._worker.join(1.0)
        if self.mode == 'process':
            for q in (self._cmd, self._out):
                try:
                    q.cancel_join_thread()
                    q.close()
                except Exception:
                    pass

    @property
    def pid(self) -> Optional[int]:
        return getattr(self._worker, 'pid', None)


# =============================================================================================
# the identifier core
# =============================================================================================
@dataclass
class OnlineConfig:
    dt: float = 0.0                     # s; 0 = median interval of the stream
    warmup_samples: int = 300           # transitions before the agent's scaler is fixed and publishing starts
    updates_per_sample: float = 0.0     # agent updates per transition; 0 = as many as the worker can
    method: str = 'per-ddpg'            # published: per-ddpg (the agent) | rls | best
    agent: str = 'per-ddpg'             # the learning agent trained in the worker ('' = none)
    agent_hyperparameters: dict = field(default_factory=dict)
    rls_hyperparameters: dict = field(default_factory=dict)
    diagnostics_window: int = 600       # transitions in the sliding window
    rudder_timeout: float = 0.0         # s; 0 = 2.5 dt
    max_forward_jump: float = 60.0      # s of stream time: a jump further ahead is a candidate segment
    lr_final_fraction: float = 0.1      # floor of the agent's cosine lr schedule (online: keep adapting)
    seed: int = 0
    trainer_mode: str = 'process'       # process | thread
    trainer_priority: str = 'idle'      # idle (SCHED_IDLE) | background (nice 10) | normal; process mode only
    trainer_duty: float = 1.0           # at most this fraction of wall time (one core) spent training
    trainer_between_states: bool = True  # the worker's updates fall between states (StateGate)
    sync_period_s: float = 1.0
    update_burst: int = 4
    best_margin: float = 0.1
    best_patience: int = 5


@dataclass
class Prediction:
    stamp: float                 # state stamp + dt
    uvr: np.ndarray              # predicted next [u, v, r], SI (core FRD)
    method: str                  # which predictor produced it
    state_stamp: float


class OnlineIdentifier:
    """The identifier's logic between its inputs and its outputs (no ROS)."""

    def __init__(self, config: OnlineConfig, agent_initial=None, rls_initial=None, start_trainer: bool = True):
        from ship_ident.learning.base import MethodError, method_class, method_names
        from ship_ident.learning.rls import RLS
        c = self.config = config
        if c.method not in ('per-ddpg', 'rls', 'best'):
            raise OnlineError(f'method must be per-ddpg, rls or best, got {c.method!r}')
        if c.warmup_samples < 1:
            raise OnlineError(f'warmup_samples must be >= 1, got {c.warmup_samples}')
        self.former = TransitionFormer(dt=c.dt, rudder_timeout=c.rudder_timeout,
                                       max_forward_jump=c.max_forward_jump)
        self.window = WindowMetrics(c.diagnostics_window)
        try:
            self.rls = RLS.from_state(*rls_initial) if rls_initial is not None else RLS(seed=c.seed, **c.rls_hyperparameters)
        except MethodError as exc:
            raise OnlineError(f'rls: {exc}') from None
        self.agent_name = c.agent
        self.agent_status = 'off'
        self.agent = None                 # predict-side copy, rebuilt from the worker's syncs
        self.agent_stats: dict = {}
        self.trainer: Optional[Trainer] = None
        self._agent_cls = None
        if c.agent:
            if c.agent not in method_names():
                raise OnlineError(f'unknown agent {c.agent!r}; choose one of {", ".join(method_names())}')
            self._agent_cls = method_class(c.agent)
            if agent_initial is not None:
                try:
                    self.agent = self._agent_cls.from_state(*agent_initial)
                except MethodError as exc:
                    raise OnlineError(f'{c.agent}: {exc}') from None
            self.agent_status = 'starting' if agent_initial is None else 'resumed'
            hp = dict(c.agent_hyperparameters)
            fields = getattr(getattr(self._agent_cls, 'defaults', None), '__dataclass_fields__', {})
            if 'warmup' in fields:
                hp.setdefault('warmup', c.warmup_samples)   # the agent fits its scaler on the same warm-up
            if 'lr_final_fraction' in fields:
                # the paper's cosine schedule ends at lr 0 after its update budget (~15-20 min online):
                # a node that runs for weeks must keep adapting, so the online default is a floor
                hp.setdefault('lr_final_fraction', c.lr_final_fraction)
            self.agent_hyperparameters = hp
            if self.agent is None:
                # Build one instance now: the first one imports what its optimiser needs (torch's
                # Adam pulls in torch._dynamo: 1.4 s measured), which must not happen later on the
                # subscription path, at the first weight sync. It also validates the hyperparameters.
                try:
                    self._agent_cls(seed=c.seed, **hp)
                except (MethodError, TypeError, ValueError) as exc:
                    raise OnlineError(f'{c.agent}: {exc}') from None
            if start_trainer:
                self.trainer = Trainer(c.agent, seed=c.seed, hyperparameters=hp,
                                       initial=agent_initial, updates_per_sample=c.updates_per_sample,
                                       sync_period_s=c.sync_period_s, burst=c.update_burst,
                                       warmup=c.warmup_samples, mode=c.trainer_mode,
                                       priority=c.trainer_priority, duty=c.trainer_duty,
                                       between_states=c.trainer_between_states)
        self.selector = BestSelector([n for n in (self.agent_label, 'rls') if n], margin=c.best_margin,
                                     patience=c.best_patience)
        self.resumed = agent_initial is not None or rls_initial is not None
        self.n_transitions = 0 if not self.resumed else c.warmup_samples
        self.n_published = 0
        self.n_predictable = 0
        self._pending: Dict[str, np.ndarray] = {}     # predictions made at the current anchor
        self._pending_t: Optional[float] = None
        self._pending_apply = None
        self.metric_scale: Optional[np.ndarray] = None   # MaxAbs of u, v, r over the warm-up (fixed)
        self._maxabs = np.zeros(3)
        self._eval_counter = 0
        self.last_published_method: Optional[str] = None
        self.agent_syncs = 0
        self._agent_weights = None
        self._todo = None
        self.n_arrivals_during_update = 0     # states that came while the worker was computing an update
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

    def on_state(self, t: float, u: float, v: float, r: float, src: Optional[float] = None,
                 defer_learning: bool = False) -> Optional[Prediction]:
        """Judge a state and return the prediction to publish (or None).

        With ``defer_learning`` the transition this state completes is learned (RLS, window, hand-off
        to the worker) only by :meth:`learn_pending`, which the node calls right after publishing, so
        that none of it sits between a state's arrival and its prediction's publication (the
        prediction then comes from the models as they were one sample earlier)."""
        if self._todo is not None:
            self.learn_pending()
        if self.trainer is not None:
            self.n_arrivals_during_update += self.trainer.state_arrived()
        ev = self.former.on_state(t, u, v, r, src)
        if ev.transition is not None:
            s_prev, s = ev.transition
            self._todo = (s_prev, s, self._pending if self._pending_t == ev.prev_t else None)
            if not defer_learning:
                self.learn_pending()
        if not ev.predict:
            return None
        preds = self.predict_all(ev.s)
        if self.former.anchor_t == ev.t:
            self._pending = preds
            self._pending_t = ev.t
        if not self.warm:
            return None
        self.n_predictable += 1
        name = self._published_name(preds)
        if name is None:
            return None
        self.n_published += 1
        self.last_published_method = name
        return Prediction(stamp=ev.t + self.dt, uvr=preds[name], method=name, state_stamp=ev.t)

    def learn_pending(self) -> None:
        """Learn from the transition the last state completed (see :meth:`on_state`)."""
        if self.trainer is not None:
            self.trainer.state_done()         # once per state: the gate ignores a second call
        todo, self._todo = self._todo, None
        if todo is None:
            return
        s_prev, s, preds = todo
        if preds is not None:
            self.window.add(s_prev, s, preds)
        self.rls.observe(s_prev, s)
        if self.trainer is not None:
            self.trainer.submit(s_prev, s)
        self.n_transitions += 1
        if self.metric_scale is None:
            self._maxabs = np.maximum(self._maxabs, np.abs(s_prev[:3]))
            if self.warm:
                self.metric_scale = np.where(self._maxabs > 0, self._maxabs, 1.0)
        self._eval_counter += 1
        if self.config.method == 'best' and self._eval_counter % 10 == 0:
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
        return out

    def _published_name(self, preds) -> Optional[str]:
        m = self.config.method
        want = self.agent_label if m == 'per-ddpg' else ('rls' if m == 'rls' else self.selector.current)
        if want in preds:
            return want
        # fallback while the wanted predictor is not ready: rls, then persistence
        if 'rls' in preds:
            return 'rls'
        return None

    def _update_selector(self):
        scores = {}
        for name in self.selector.candidates:
            r = self.window.rmse(name)
            if r is not None and self.metric_scale is not None:
                scores[name] = float(np.mean(r / self.metric_scale))
        self.selector.update(scores)

    # -- housekeeping (call after publishing, or from a timer) --------------------------------
    def poll_trainer(self) -> bool:
        """Fetch the worker's latest weights and statistics (cheap); True if new weights wait to be
        applied by :meth:`apply_agent_weights`. Also flushes the queued transitions."""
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
        """Rebuild the predict-side agent from the last synced weights (a few ms for per-ddpg:
        call it right after a publication, when the next state is furthest away)."""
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
        self.former.reset_stream()
        self.n_transitions = 0
        self.metric_scale = None
        self._maxabs = np.zeros(3)
        self.resumed = False
        self._pending, self._pending_t = {}, None
        self._todo = None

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

    def diagnostics(self) -> dict:
        """A flat-ish JSON-able summary (the node turns it into DiagnosticStatus key/values)."""
        d = {'states': self.former.n_states, 'rudders': self.former.n_rudders,
             'transitions': self.n_transitions, 'warm': self.warm, 'dt': self.dt,
             'published': self.n_published, 'published_method': self.last_published_method or '',
             'method': self.config.method, 'agent': self.agent_label, 'agent_status': self.agent_status,
             'agent_syncs': self.agent_syncs, 'best_current': self.selector.current or '',
             'best_switches': self.selector.switches, 'rejections': self.rejections(),
             'agent_stats': dict(self.agent_stats), 'window': self.window_metrics(),
             'arrivals_during_update': self.n_arrivals_during_update}
        return d

    def models(self) -> Dict[str, Tuple[dict, dict]]:
        """(config, tensors) of the learned models that can be saved now."""
        out = {}
        if self.rls.ready:
            out['rls'] = self.rls.get_state()
        if self.agent is not None:
            out[self.agent_label] = self.agent.get_state()
        return out
