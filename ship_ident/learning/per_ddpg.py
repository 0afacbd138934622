"""
Improved PER-DDPG ship-dynamics identification (Zhu et al. 2023) and its ablations.

Registered methods (all one agent, :class:`PerDdpg`, configured by :class:`Hyperparameters`):

``per-ddpg-faithful``
    The paper's configuration (section 3): MaxAbs-normalised state (Eq. 21), sigmoid/tanh actor
    head giving the next ``[u, v, r]`` directly, reward ``R = -|u-u'| - |v-v'| - |r-r'|`` (Eq. 8),
    critic target ``y = r`` (Eq. 11, no bootstrapping), PER (Eqs. 14-16, Schaul et al. 2016) with
    the IS-weighted loss (Eq. 17), buffer 1000, batch 128, tau 0.005 (Eq. 13), OU exploration
    (Eq. 9), Lillicrap et al.'s (2015) learning rates. Training sweeps the training data in time
    order, episode after episode, one learning step per interaction (Fig. 3). With
    ``per=False`` it is the paper's "improved DDPG" ablation.

``per-ddpg`` (the default; our configuration, findings 1-8 listed in docs/learner.md)
    Same MDP, reward and ``y = r``, PER kept, but the actor's output, the critic's action input and
    the reward are in units of the typical one-step change ``sigma_delta`` (per DOF, RMS of
    ``s(t+1) - s(t)`` over the training data, MaxAbs units): ``a = s + sigma_delta * f(s)``, the
    critic sees ``(s, (a - s) / sigma_delta)``, ``R = -sum |a - s'| / sigma_delta``. The buffer
    holds the whole history (1e6), every update draws fresh exploratory actions for the sampled
    states and recomputes their reward (the action does not change the next state, so the reward
    of any action on a stored transition is known), the learning rates decay by a cosine over the
    training budget, and predictions use the (slowly averaged) target actor. An offline fit first
    fits a ridge least-squares base b(s) on the manoeuvring equations' quadratic terms
    (:func:`base_features`, ``base_terms``), and the actor learns what it leaves:
    ``a = s + b(s) + sigma_delta * f(s)``, ``sigma_delta`` the RMS of that remainder.

``ddpg``
    ``per-ddpg`` with uniform replay (the PER ablation in our configuration).

Online use (the identifier node): ``observe(s, s_next)`` per transition, ``update(n)`` when asked,
``predict`` once ``ready``. Online, the scaler and ``sigma_delta`` are fitted once, on the first
``warmup`` transitions, with the MaxAbs scale widened by ``scale_margin`` and floored by
``min_scale`` (SI), then frozen so that learned weights stay valid; pass ``scale`` and
``sigma_delta`` as hyperparameters to fix them from prior knowledge instead. The base is fitted at
the warm-up and refitted every ``base_refit_every`` transitions on all of them (summed normal
equations), its inputs clipped to the range it was fitted on.
See docs/learner.md for the measurements behind the choices.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from ship_ident.learning import holdout
from ship_ident.learning.base import Method, MethodError, register
from ship_ident.learning.numpy_nets import NumpyActor, actor_shapes, check_arrays, critic_shapes
from ship_ident.learning.replay import ReplayError, linear_beta, make_replay
from ship_ident.learning.scaler import MaxAbsScaler, ScalerError

STATE_DIM = 4  # [u, v, r, delta]   (Eq. 6)
ACTION_DIM = 3  # [u', v', r']       (Eq. 7)
FORMAT_VERSION = 1
N_BASE = 10  # terms of the quadratic base model (base_features)
BASE_RIDGE = 1e-6  # its ridge, per training transition, on the MaxAbs-normalised terms


def base_features(s_n: np.ndarray) -> np.ndarray:
    """
    Return the base model's terms of states (..., 4) -> (..., N_BASE).

    The state, the second-order terms of the manoeuvring equations (cross-flow drag |v| v, |r| r,
    the coupling v r, the rudder's u delta and |delta| delta: the modular models' hull and rudder
    forces, e.g. Yasukawa & Yoshimura 2015, J. Mar. Sci. Technol. 20, Eqs. 10-11 and 31) and 1.
    One state (shape (4,)) takes a scalar path: it is what a single prediction costs.
    """
    if s_n.size == 4:  # one state, (4,) or (1, 4)
        u, v, r, d = s_n.ravel().tolist()
        f = np.array((u, v, r, d, abs(v) * v, abs(r) * r, v * r, u * d, abs(d) * d, 1.0))
        return f.reshape(s_n.shape[:-1] + (N_BASE,))
    out = np.empty(s_n.shape[:-1] + (N_BASE,))
    out[..., :4] = s_n
    v, r, d = s_n[..., 1], s_n[..., 2], s_n[..., 3]
    out[..., 4] = np.abs(v) * v
    out[..., 5] = np.abs(r) * r
    out[..., 6] = v * r
    out[..., 7] = s_n[..., 0] * d
    out[..., 8] = np.abs(d) * d
    out[..., 9] = 1.0
    return out


def base_si_coefficients(base_W: np.ndarray, scale: np.ndarray, out_mul: np.ndarray) -> np.ndarray:
    """
    Return the base's coefficients on SI terms: base_features(s) @ C = (b(s / scale)) * out_mul.

    The terms are products of at most two state components, so the MaxAbs scale folds into C.
    """
    su, sv, sr, sd = (float(x) for x in scale)
    f = np.array((su, sv, sr, sd, sv * sv, sr * sr, sv * sr, su * sd, sd * sd, 1.0))
    return base_W / f[:, None] * np.asarray(out_mul, dtype=float)[None, :]


# ================================================================================================
# Hyperparameters: every one in one place, with its value and its source.
# ================================================================================================
@dataclass
class Hyperparameters:
    # --- network structure: Zhu et al. 2023, section 3.3 / Fig. 2 ------------------------------
    hidden: int = 128  # "FC layers with 128 neurons"
    actor_hidden_layers: int = 2  # "multiple FC layers": 2, as Lillicrap et al. 2015
    actor_head: str = 'sigmoid_tanh'  # "the output layer employs the sigmoid and tanh functions"
    # between the hidden layers; not stated in the paper: Lillicrap et al.'s (2015) rectifiers.
    # 'tanh': smooth, extrapolates a turn beyond the training rudder angles (docs/closed_loop.md)
    actor_activation: str = 'relu'
    # --- replay and updates: Zhu et al. 2023, section 3.3 ----------------------------------------
    buffer_size: int = 1000  # "replay memory buffer size ... 1000"
    batch_size: int = 128  # "batch update size ... 128"
    tau: float = 0.005  # "soft update factor ... 0.005" (Eq. 13)
    learning_starts: int = (
        128  # Fig. 3: train "once the number of samples reaches a threshold" (one batch)
    )
    # --- optimiser: Lillicrap et al. 2015, section 7 (the paper defers to it) --------------------
    lr_actor: float = 1e-4  # Adam, actor learning rate 1e-4
    lr_critic: float = 1e-3  # Adam, critic learning rate 1e-3
    critic_weight_decay: float = (
        0.0  # Lillicrap used L2 1e-2 on Q; the paper does not: with it the
    )
    # faithful agent diverges (val RMSE ~1.0 after 14 s, docs/learner.md)
    # --- exploration: Lillicrap et al. 2015, section 7; Zhu et al. Eq. 9 -------------------------
    exploration: str = 'ou'  # 'ou': Ornstein-Uhlenbeck (Uhlenbeck & Ornstein 1930); 'gaussian'
    ou_theta: float = 0.15  # Lillicrap: theta = 0.15
    noise_sigma: float = 0.2  # Lillicrap: sigma = 0.2 (OU); std of the Gaussian otherwise
    noise_final_fraction: float = (
        1.0  # noise std at the end of the schedule / at the start (1: constant)
    )
    # --- PER, proportional variant: Schaul et al. 2016, section 4 (their Atari values) ----------
    per: bool = True
    per_alpha: float = 0.6  # proportional variant: alpha = 0.6
    per_beta0: float = 0.4  # proportional variant: beta0 = 0.4, annealed linearly to 1
    per_eps: float = 1e-6  # "small positive constant" (value not given; 1e-6 as OpenAI baselines)
    per_normalise: str = (
        'buffer'  # w / max_j w_j over the whole 'buffer' (Schaul, Alg. 1) or the 'batch'
    )
    # --- the MDP parameterisation ----------------------------------------------------------------
    # 'absolute': actor gives the normalised next state (the paper); 'residual': a = s + f(s);
    # 'scaled_residual': a = s + sigma_delta * f(s), critic sees f, reward in sigma_delta units
    # (ours)
    parameterisation: str = 'absolute'
    actor_is_weights: bool = (
        False  # weight the actor's loss (Eq. 12) by the IS weights too (Eq. 12 does not)
    )
    fresh_actions: bool = False  # redraw exploratory actions for sampled states at every update
    # offline fit: 'episodes' sweeps the data in time order (the paper); 'replay_all'
    interaction: str = 'episodes'
    lr_schedule: str = 'constant'  # 'constant' (Lillicrap) or 'cosine' (Loshchilov & Hutter 2017)
    lr_final_fraction: float = 0.0  # cosine: final lr / initial lr
    predict_with: str = 'online'  # 'online' actor or the soft-updated 'target' actor
    # --- budget, online warm-up, bookkeeping (ours) ----------------------------------------------
    budget_s: float = 120.0  # default offline training budget (wall-clock seconds)
    schedule_steps: int = 200_000  # online: horizon of the lr/beta/noise schedules, in updates
    warmup: int = 500  # online: transitions to fit the scaler and sigma_delta on
    scale_margin: float = 1.5  # online: MaxAbs scale widened by this factor at warm-up
    min_scale: Tuple[float, float, float, float] = (
        0.1,
        0.01,
        1e-3,
        0.01,
    )  # online floors (SI: m/s, m/s, rad/s, rad)
    sigma_delta_floor: float = 1e-6  # sigma_delta floor (MaxAbs units), offline
    online_sigma_delta_floor: float = (
        1e-4  # online floor: a straight-course warm-up has ~0 change in v, r
    )
    scale: Optional[Tuple[float, float, float, float]] = (
        None  # fixed MaxAbs scale (SI), else fitted
    )
    sigma_delta: Optional[Tuple[float, float, float]] = (
        None  # fixed sigma_delta (MaxAbs units), else fitted
    )
    log_every_s: float = 2.0  # fit(): callback period (wall-clock)
    # --- robustness on measured data (ours; docs/learner.md "Measured data") ---------------------
    holdout_fraction: float = (
        0.0  # fit(): the last fraction of every run held out (learning/holdout.py)
    )
    select_steps: int = 0  # > 0: keep the networks of the best held-out score (one step and
    # this many steps rolled out), checked at every log
    shrink: bool = False  # scale the predicted increment toward persistence by the
    # held-out least-squares factor per DOF (never worse one step)
    rollout_steps: int = 0  # > 0: the last rollout_fraction of an offline fit maximises the
    # reward (Eq. 8) summed over a rollout of this many steps of the
    # actor's own predictions, fed the measured rudder
    rollout_fraction: float = 0.3  # share of the budget (time or steps) spent on that objective
    max_epochs: Optional[float] = None  # fit(): stop (and end the schedules) after this many
    # passes over the training transitions (updates x batch / transitions), whatever the budget
    base_terms: str = 'none'  # 'quadratic': an offline fit first fits ridge least squares of the
    # increment on base_features (the terms of the manoeuvring equations) and the actor learns
    # what it leaves (its code the remainder in units of the remainder's RMS); the prediction is
    # the sum. Residual parameterisations only. Online, see base_refit_every
    base_refit_every: int = 10  # online, with base_terms and fresh_actions: the base is refitted
    # every this many transitions on all transitions since the warm-up (normal equations summed),
    # the buffer keeps codes without it; 0: no base online (docs/learner.md "... online")
    base_online_ridge: float = 1e-5  # online: the base's ridge per transition (MaxAbs units), so
    # that the terms a straight run has not excited yet stay near 0
    base_forgetting: float = 1.0  # online: the normal equations' forgetting factor per
    # transition (1: the whole stream; 0.9995: a memory of about 2000 transitions, as rls)
    bc_alpha: Optional[float] = None  # > 0: the actor's loss is TD3+BC's (Fujimoto & Gu 2021,
    # Eq. 3): -alpha Q(s, mu(s)) / mean|Q| + mean (mu(s) - g)^2, g the target code (the action of
    # reward 0); their alpha = 2.5. None: the policy gradient alone (Eq. 12)
    num_threads: Optional[int] = (
        1  # torch threads while training (None: leave as the caller set it)
    )


FAITHFUL = Hyperparameters()

OURS = dataclasses.replace(
    FAITHFUL,
    actor_head='linear',  # finding 2: the squashing head limits precision
    # finding 3 (and 8: the critic's input scaling is essential)
    parameterisation='scaled_residual',
    buffer_size=1_000_000,  # finding 1: a buffer of 1000 forgets a time-ordered stream
    interaction='replay_all',
    fresh_actions=True,  # finding 4
    # fresh i.i.d. actions per sampled state (no trajectory to correlate over)
    exploration='gaussian',
    noise_sigma=1.0,  # in sigma_delta units (the target code has unit RMS); docs/learner.md
    noise_final_fraction=0.1,  # linear decay of the exploration std over the budget
    lr_actor=1e-3,  # finding 4: actor lr 1e-3
    lr_critic=3e-3,  # measured: 3e-3 beats 1e-3 at 10k steps (docs/learner.md)
    lr_schedule='cosine',  # finding 3
    lr_final_fraction=0.0,
    predict_with='target',  # finding 7; measured in docs/learner.md
    per_normalise='batch',  # buffer-wide normalisation stalls learning; docs/learner.md
    holdout_fraction=0.15,  # measured data: select and shrink on the latest 15 % of each run
    select_steps=50,  # 5 s at 10 Hz: a controller's horizon, not one step alone
    shrink=True,
    max_epochs=600.0,  # the sample bags' one-step skill fell 0.60 -> -0.58 from 60 s to 20 min
    # without it (docs/learner.md "The actor's regression term"); the Mariner's 120 s is ~620
    bc_alpha=0.1,  # TD3+BC's actor loss, mostly the regression: measured on KVLCC2, the USV
    # bags and the Mariner (docs/learner.md "The actor's regression term")
    base_terms='quadratic',  # KVLCC2 one step 0.57 -> 0.60, better at every horizon on the
    # smoothed USV bags (docs/learner.md "A least-squares base under the actor")
)


# ================================================================================================
# The agent
# ================================================================================================
class PerDdpg(Method):
    """The improved (PER-)DDPG identifier; see the module docstring."""

    name = 'per-ddpg'
    defaults: Hyperparameters = OURS

    # -- construction ----------------------------------------------------------------------------
    def __init__(self, seed: int = 0, **hyperparameters):
        super().__init__(seed=seed)
        known = {f.name for f in dataclasses.fields(Hyperparameters)}
        bad = sorted(set(hyperparameters) - known)
        if bad:
            raise MethodError(
                f'{self.name}: unknown hyperparameter(s) {", ".join(bad)}; '
                f'known: {", ".join(sorted(known))}'
            )
        for k in ('min_scale', 'scale', 'sigma_delta'):
            if hyperparameters.get(k) is not None:
                hyperparameters[k] = tuple(float(x) for x in hyperparameters[k])
        self.hp = dataclasses.replace(self.defaults, **hyperparameters)
        self._check_hp()
        hp = self.hp
        self.rng = np.random.default_rng(self.seed)
        self._nets = None  # the torch networks and optimisers, built on first training use
        self._arrays: Optional[Dict[str, np.ndarray]] = None  # loaded weights not yet in networks
        self.sigma_delta: Optional[np.ndarray] = None
        self.steps = 0
        self.n_observed = 0
        self.buffer = None
        self._pending: List[Tuple[np.ndarray, np.ndarray]] = []  # online, before warm-up
        self._ou = np.zeros(ACTION_DIM)
        self._np_actor: Optional[NumpyActor] = None
        self._si_actor: Optional[NumpyActor] = None
        self._fraction = 0.0  # schedule position in [0, 1]
        self._out_scale = None
        self.shrink = np.ones(ACTION_DIM)  # held-out shrinkage of the increment toward persistence
        self.base_W: Optional[np.ndarray] = None  # (N_BASE, 3): the base model, normalised units
        self._raw_buffer = False  # online base: the buffer's codes are without the base
        self._base_A: Optional[np.ndarray] = None  # online base: sum of F^T F ...
        self._base_b: Optional[np.ndarray] = None  # ... of F^T d ...
        self._base_n = 0  # ... and the transitions in them
        self._base_w = 0.0  # ... their weight with the forgetting
        self._acc_lo = self._acc_hi = None  # ... and the range of their states
        self.base_lo: Optional[np.ndarray] = None  # online base: its inputs are clipped to the
        self.base_hi: Optional[np.ndarray] = None  # range it was fitted on (normalised; 4 each)
        self._base_clip_si = None  # ... that range in SI units, as predict() uses it
        self._base_si_W: Optional[np.ndarray] = None  # ... on SI terms, as predict() uses it
        if hp.scale is not None:
            self.scaler = MaxAbsScaler(np.asarray(hp.scale, dtype=float))
        if hp.sigma_delta is not None:
            self.sigma_delta = np.asarray(hp.sigma_delta, dtype=float)

    # -- the networks: torch, built on first training use -----------------------------------------
    # A model loaded to predict (from_state) keeps its arrays and predicts with NumPy; torch is
    # imported only when it trains, so a process that serves a model never loads it.
    _NETS = ('actor', 'target_actor', 'critic', 'target_critic')

    def _torch_nets(self):
        if self._nets is None:
            import torch
            from ship_ident.learning.networks import Actor, Critic, load_arrays

            hp = self.hp

            def make_actor():
                return Actor(
                    STATE_DIM,
                    ACTION_DIM,
                    hp.hidden,
                    hp.actor_hidden_layers,
                    hp.actor_head,
                    hp.actor_activation,
                )

            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                actor = make_actor()
                critic = Critic(STATE_DIM, ACTION_DIM, hp.hidden)
            target_actor = make_actor()
            target_critic = Critic(STATE_DIM, ACTION_DIM, hp.hidden)
            target_actor.load_state_dict(actor.state_dict())
            target_critic.load_state_dict(critic.state_dict())
            nets = {
                'actor': actor,
                'target_actor': target_actor,
                'critic': critic,
                'target_critic': target_critic,
            }
            if self._arrays is not None:
                problems = [
                    p for k, mod in nets.items() for p in load_arrays(mod, k, self._arrays)
                ]
                if problems:
                    raise MethodError(
                        f'{self.name}: model tensors do not match the network: '
                        + '; '.join(problems[:5])
                    )
                self._arrays = None
            for p in list(target_actor.parameters()) + list(target_critic.parameters()):
                p.requires_grad_(False)
            nets['opt_actor'] = torch.optim.Adam(actor.parameters(), lr=hp.lr_actor)
            nets['opt_critic'] = torch.optim.Adam(
                critic.parameters(), lr=hp.lr_critic, weight_decay=hp.critic_weight_decay
            )
            nets['online_params'] = list(actor.parameters()) + list(critic.parameters())
            nets['target_params'] = list(target_actor.parameters()) + list(
                target_critic.parameters()
            )
            nets['actor_params'] = list(actor.parameters())
            self._nets = nets
        return self._nets

    actor = property(lambda self: self._torch_nets()['actor'])
    target_actor = property(lambda self: self._torch_nets()['target_actor'])
    critic = property(lambda self: self._torch_nets()['critic'])
    target_critic = property(lambda self: self._torch_nets()['target_critic'])
    opt_actor = property(lambda self: self._torch_nets()['opt_actor'])
    opt_critic = property(lambda self: self._torch_nets()['opt_critic'])

    def _check_hp(self):
        hp = self.hp
        choices = {
            'actor_head': ('sigmoid_tanh', 'linear'),
            'actor_activation': ('relu', 'tanh'),
            'exploration': ('ou', 'gaussian'),
            'parameterisation': ('absolute', 'residual', 'scaled_residual'),
            'interaction': ('episodes', 'replay_all'),
            'lr_schedule': ('constant', 'cosine'),
            'predict_with': ('online', 'target'),
            'per_normalise': ('buffer', 'batch'),
            'base_terms': ('none', 'quadratic'),
        }
        for k, ok in choices.items():
            if getattr(hp, k) not in ok:
                raise MethodError(
                    f'{self.name}: {k} must be one of {", ".join(ok)}, got {getattr(hp, k)!r}'
                )
        if not (0.0 <= hp.holdout_fraction < 0.9):
            raise MethodError(
                f'{self.name}: holdout_fraction must be in [0, 0.9), got {hp.holdout_fraction!r}'
            )
        for k in ('select_steps', 'rollout_steps', 'base_refit_every'):
            v = getattr(hp, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise MethodError(f'{self.name}: {k} must be an integer >= 0, got {v!r}')
        if not (0.0 <= hp.rollout_fraction <= 1.0):
            raise MethodError(
                f'{self.name}: rollout_fraction must be in [0, 1], got {hp.rollout_fraction!r}'
            )
        for k, zero_ok in (('max_epochs', False), ('bc_alpha', True)):  # None: off
            v = getattr(hp, k)
            if v is not None and not (
                isinstance(v, (int, float))
                and not isinstance(v, bool)
                and math.isfinite(v)
                and (v >= 0 if zero_ok else v > 0)
            ):
                raise MethodError(
                    f'{self.name}: {k} must be None or a number {">=" if zero_ok else ">"} 0, '
                    f'got {v!r}'
                )
        if hp.rollout_steps and hp.parameterisation == 'absolute':
            raise MethodError(f'{self.name}: rollout_steps needs a residual parameterisation')
        if hp.base_terms != 'none' and hp.parameterisation == 'absolute':
            raise MethodError(f'{self.name}: base_terms needs a residual parameterisation')
        if hp.base_terms != 'none' and hp.rollout_steps:
            raise MethodError(f'{self.name}: base_terms and rollout_steps do not go together')
        positive = (
            'hidden',
            'actor_hidden_layers',
            'buffer_size',
            'batch_size',
            'lr_actor',
            'lr_critic',
            'budget_s',
            'schedule_steps',
            'warmup',
            'scale_margin',
            'sigma_delta_floor',
            'online_sigma_delta_floor',
            'log_every_s',
            'base_online_ridge',
        )
        for k in positive:
            v = getattr(hp, k)
            if not (
                isinstance(v, (int, float))
                and not isinstance(v, bool)
                and math.isfinite(v)
                and v > 0
            ):
                raise MethodError(f'{self.name}: {k} must be a positive number, got {v!r}')
        if not (0.5 <= hp.base_forgetting <= 1.0):
            raise MethodError(
                f'{self.name}: base_forgetting must be in [0.5, 1], got {hp.base_forgetting!r}'
            )
        if not (0.0 < hp.tau <= 1.0):
            raise MethodError(f'{self.name}: tau must be in (0, 1], got {hp.tau!r}')
        for k in (
            'noise_sigma',
            'critic_weight_decay',
            'lr_final_fraction',
            'noise_final_fraction',
            'ou_theta',
        ):
            if not (math.isfinite(getattr(hp, k)) and getattr(hp, k) >= 0):
                raise MethodError(f'{self.name}: {k} must be >= 0, got {getattr(hp, k)!r}')
        if hp.parameterisation == 'absolute' and hp.actor_head != 'sigmoid_tanh':
            pass  # allowed (an ablation), if unusual
        if hp.parameterisation != 'absolute' and hp.actor_head == 'sigmoid_tanh':
            raise MethodError(
                f'{self.name}: a residual parameterisation needs actor_head="linear"'
            )
        if len(hp.min_scale) != STATE_DIM or min(hp.min_scale) <= 0:
            raise MethodError(f'{self.name}: min_scale must be {STATE_DIM} positive numbers (SI)')
        if hp.scale is not None and (len(hp.scale) != STATE_DIM or min(hp.scale) <= 0):
            raise MethodError(f'{self.name}: scale must be {STATE_DIM} positive numbers (SI)')
        if hp.sigma_delta is not None and (
            len(hp.sigma_delta) != ACTION_DIM or min(hp.sigma_delta) <= 0
        ):
            raise MethodError(f'{self.name}: sigma_delta must be {ACTION_DIM} positive numbers')
        if hp.num_threads is not None and (
            not isinstance(hp.num_threads, int) or hp.num_threads < 1
        ):
            raise MethodError(f'{self.name}: num_threads must be a positive integer or None')

    # -- the MDP in code units --------------------------------------------------------------------
    # The "code" c is what the actor outputs and the critic sees as the action; the target code
    # g(s, s') is the code of the perfect action, so the reward (Eq. 8) is R = -sum |c - g|:
    #   absolute:        c = a (normalised next state),   g = s'
    #   residual:        c = a - s,                        g = s' - s
    #   scaled_residual: c = (a - s) / sigma_delta,        g = (s' - s) / sigma_delta
    # With a base model b(s) (base_terms), a - s and s' - s are taken less b(s) in the residuals.
    def _base(self, s_n: np.ndarray) -> np.ndarray:
        """Return the base model's increment (normalised units), 0 without one."""
        if self.base_W is None:
            return 0.0
        if self.base_lo is not None:
            s_n = np.clip(s_n, self.base_lo, self.base_hi)
        return base_features(s_n) @ self.base_W

    def _target_code(self, s_n: np.ndarray, sn_n: np.ndarray, base: bool = True) -> np.ndarray:
        p = self.hp.parameterisation
        if p == 'absolute':
            return sn_n[..., :ACTION_DIM]
        d = sn_n[..., :ACTION_DIM] - s_n[..., :ACTION_DIM]
        if base:
            d = d - self._base(s_n)
        return d / self.sigma_delta if p == 'scaled_residual' else d

    def _base_code(self, s_n: np.ndarray) -> np.ndarray:
        """Return the base's increment in code units (what a raw-buffer code is less)."""
        b = self._base(s_n)
        return b / self.sigma_delta if self.hp.parameterisation == 'scaled_residual' else b

    # -- the base online: ridge least squares on the normal equations of the whole stream --------
    def _online_base_on(self) -> bool:
        hp = self.hp
        return hp.base_terms != 'none' and hp.fresh_actions and hp.base_refit_every > 0

    def _base_accumulate(self, s_n: np.ndarray, sn_n: np.ndarray) -> None:
        F = base_features(s_n).reshape(-1, N_BASE)
        d = (sn_n[..., :ACTION_DIM] - s_n[..., :ACTION_DIM]).reshape(-1, ACTION_DIM)
        x = s_n.reshape(-1, STATE_DIM)
        if self._base_A is None:
            self._base_A = np.zeros((N_BASE, N_BASE))
            self._base_b = np.zeros((N_BASE, ACTION_DIM))
            self._acc_lo, self._acc_hi = x.min(axis=0), x.max(axis=0)
        else:
            np.minimum(self._acc_lo, x.min(axis=0), out=self._acc_lo)
            np.maximum(self._acc_hi, x.max(axis=0), out=self._acc_hi)
        rho = self.hp.base_forgetting
        if rho < 1.0:
            self._base_A *= rho
            self._base_b *= rho
            self._base_w *= rho
        self._base_A += F.T @ F
        self._base_b += F.T @ d
        self._base_n += F.shape[0]
        self._base_w += F.shape[0]

    def _base_refit(self) -> None:
        """
        Refit the online base on everything accumulated (a failed solve keeps the old one).

        Its inputs are clipped to the range of the states it was fitted on: a quadratic fitted on
        a straight run would otherwise extrapolate to the first turn's rudder, tens of MaxAbs
        units beyond the warm-up's scale, until the next refit.
        """
        A = self._base_A + self.hp.base_online_ridge * self._base_w * np.eye(N_BASE)
        try:
            W = np.linalg.solve(A, self._base_b).astype(np.float32).astype(float)
        except np.linalg.LinAlgError:
            return
        if np.all(np.isfinite(W)):
            self.base_W = W
            self.base_lo = self._acc_lo.astype(np.float32).astype(float)
            self.base_hi = self._acc_hi.astype(np.float32).astype(float)
            self._np_actor = None  # the folded SI coefficients are rebuilt on the next predict
            self._si_actor = None

    def _decode(self, s_n: np.ndarray, c: np.ndarray) -> np.ndarray:
        p = self.hp.parameterisation
        if p == 'absolute':
            return c
        base = s_n[..., :ACTION_DIM] + self._base(s_n)
        if p == 'scaled_residual':
            return base + self.sigma_delta * c
        return base + c

    @staticmethod
    def reward(code: np.ndarray, target_code: np.ndarray) -> np.ndarray:
        """Eq. 8 in code units: R = -sum_i |c_i - g_i| (<= 0, 0 for the perfect prediction)."""
        return -np.sum(np.abs(np.asarray(code) - np.asarray(target_code)), axis=-1)

    # -- scaler and sigma_delta -------------------------------------------------------------------
    def _check_pairs(self, S, S_next) -> Tuple[np.ndarray, np.ndarray]:
        S = np.asarray(S, dtype=float)
        S_next = np.asarray(S_next, dtype=float)
        if (
            S.ndim != 2
            or S.shape[1] != STATE_DIM
            or S_next.ndim != 2
            or S_next.shape[1] < ACTION_DIM
            or S_next.shape[0] != S.shape[0]
        ):
            raise MethodError(
                f'{self.name}: transitions must be (M, 4) -> (M, 4) arrays, '
                f'got {S.shape} -> {S_next.shape}'
            )
        if S.shape[0] == 0:
            raise MethodError(f'{self.name}: no transitions to learn from')
        if not (np.all(np.isfinite(S)) and np.all(np.isfinite(S_next[:, :ACTION_DIM]))):
            raise MethodError(f'{self.name}: transitions hold NaN or infinite values')
        return S, S_next

    def _fit_normalisation(self, S, S_next, online: bool) -> None:
        hp = self.hp
        if hp.scale is None:
            try:
                self.scaler = MaxAbsScaler().fit(S)
            except ScalerError as exc:
                raise MethodError(f'{self.name}: {exc}') from None
            if online:  # (an all-zero column gets its floor, not the scaler's 1)
                self.scaler.scale = np.maximum(
                    np.max(np.abs(S), axis=0) * hp.scale_margin, np.asarray(hp.min_scale)
                )
        s_n = self.scaler.transform(S)
        d = self.scaler.transform(S_next[:, :ACTION_DIM]) - s_n[:, :ACTION_DIM]
        self.base_W = None
        if hp.base_terms == 'quadratic' and not online:
            F = base_features(s_n)
            A = F.T @ F + BASE_RIDGE * F.shape[0] * np.eye(N_BASE)
            # float32 as it is saved, so that a reloaded model predicts the same
            W = np.linalg.solve(A, F.T @ d).astype(np.float32).astype(float)
            if not np.all(np.isfinite(W)):
                raise MethodError(f'{self.name}: the base model could not be fitted')
            self.base_W = W
            d = d - F @ W
        if hp.sigma_delta is None:
            floor = hp.online_sigma_delta_floor if online else hp.sigma_delta_floor
            self.sigma_delta = np.maximum(np.sqrt(np.mean(d**2, axis=0)), floor)
        self._out_scale = self.scaler.scale[:ACTION_DIM].copy()

    def _make_buffer(self) -> None:
        hp = self.hp
        try:
            self.buffer = make_replay(
                hp.per,
                hp.buffer_size,
                {'s': STATE_DIM, 'g': ACTION_DIM, 'a': ACTION_DIM, 'r': 1},
                alpha=hp.per_alpha,
                beta0=hp.per_beta0,
                eps=hp.per_eps,
                normalise=hp.per_normalise,
            )
        except ReplayError as exc:
            raise MethodError(f'{self.name}: {exc}') from None

    # -- exploration ------------------------------------------------------------------------------
    def _noise_std(self) -> float:
        hp = self.hp
        f = self._fraction
        return hp.noise_sigma * (1.0 + (hp.noise_final_fraction - 1.0) * f)

    def _ou_step(self) -> np.ndarray:
        """
        Take one step of the OU process (dt = 1 per interaction).

        x += theta (0 - x) + sigma N(0, 1).
        """
        hp = self.hp
        self._ou = (
            self._ou
            - hp.ou_theta * self._ou
            + self._noise_std() * self.rng.standard_normal(ACTION_DIM)
        )
        return self._ou

    def _act(self, s_n: np.ndarray) -> np.ndarray:
        """Exploratory action code for one normalised state (Eq. 9: a = mu(s) + N)."""
        import torch

        with torch.no_grad():
            c = self.actor(torch.as_tensor(s_n, dtype=torch.float32)).numpy().astype(float)
        if self.hp.exploration == 'ou':
            return c + self._ou_step()
        return c + self._noise_std() * self.rng.standard_normal(ACTION_DIM)

    def _store(self, s_n: np.ndarray, g: np.ndarray) -> None:
        """One interaction (Fig. 3): act, receive the reward, store (s, a, r, s')."""
        if self.hp.fresh_actions:
            a = np.zeros(ACTION_DIM)  # redrawn at every update; not used
            r = np.zeros(1)
        else:
            a = self._act(s_n)
            r = np.atleast_1d(self.reward(a, g))
        self.buffer.add(s=s_n, g=g, a=a, r=r)
        return r

    # -- one learning step ------------------------------------------------------------------------
    def _lr_factor(self) -> float:
        hp = self.hp
        if hp.lr_schedule == 'constant':
            return 1.0
        return hp.lr_final_fraction + (1.0 - hp.lr_final_fraction) * 0.5 * (
            1.0 + math.cos(math.pi * self._fraction)
        )

    def _learn(self) -> Tuple[float, float]:
        """One update of critic, actor and targets; returns (critic loss, mean batch reward)."""
        import torch

        hp = self.hp
        nets = self._torch_nets()
        buf = self.buffer
        buf.beta = linear_beta(self._fraction, hp.per_beta0)
        idx, w = buf.sample(hp.batch_size, self.rng)
        s = torch.from_numpy(buf.data['s'][idx].astype(np.float32))
        g = buf.data['g'][idx]
        if self._raw_buffer and self.base_W is not None:  # online: codes less the current base
            g = g - self._base_code(buf.data['s'][idx])
        c_pi = self.actor(s)  # mu(s), with grad for the actor step
        if hp.fresh_actions:
            noise = self._noise_std() * self.rng.standard_normal((idx.size, ACTION_DIM))
            a = c_pi.detach().numpy().astype(float) + noise
            r = self.reward(a, g)
        else:
            a = buf.data['a'][idx]
            r = buf.data['r'][idx, 0]
        a_t = torch.from_numpy(a.astype(np.float32))
        y = torch.from_numpy(r.astype(np.float32))  # Eq. 11: y = r, no bootstrapping
        w_t = torch.from_numpy(w.astype(np.float32))
        f = self._lr_factor()
        for grp in self.opt_critic.param_groups:
            grp['lr'] = hp.lr_critic * f
        for grp in self.opt_actor.param_groups:
            grp['lr'] = hp.lr_actor * f
        # critic: IS-weighted MSE (Eq. 17)
        q = self.critic(s, a_t)
        td = y - q  # Eq. 14 with y = r
        loss = torch.mean(w_t * td * td)
        self.opt_critic.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_critic.step()
        buf.update_priorities(idx, td.detach().numpy())  # Eq. 15-b
        # actor: deterministic policy gradient (Eq. 12) through the updated critic
        q_pi = self.critic(s, c_pi)
        actor_loss = -(torch.mean(w_t * q_pi) if hp.actor_is_weights else q_pi.mean())
        if hp.bc_alpha is not None:  # TD3+BC: the policy gradient scaled, plus the regression
            lam = hp.bc_alpha / max(float(q_pi.detach().abs().mean()), 1e-6)
            g_t = torch.from_numpy(g.astype(np.float32))
            actor_loss = lam * actor_loss + torch.mean((c_pi - g_t) ** 2)
        grads = torch.autograd.grad(actor_loss, nets['actor_params'])
        for p, gr in zip(nets['actor_params'], grads):
            p.grad = gr
        self.opt_actor.step()
        # soft target updates (Eq. 13): w' <- tau w + (1 - tau) w'
        with torch.no_grad():
            torch._foreach_lerp_(nets['target_params'], nets['online_params'], hp.tau)
        self.steps += 1
        self._np_actor = None  # the NumPy copies are rebuilt on the next predict
        self._si_actor = None
        return float(loss.detach()), float(np.mean(r))

    # -- the rollout objective (offline) ----------------------------------------------------------
    def _rollout_sequences(self, s_n: np.ndarray, S: np.ndarray, S_next: np.ndarray):
        """
        Return the start rows of every ``rollout_steps``-long run of the training transitions.

        With them the normalised states, next states and rudders the rollouts need (None when no
        run is that long).
        """
        k = self.hp.rollout_steps
        starts = [np.arange(a, b - k + 1) for a, b in holdout.segments(S, S_next) if b - a >= k]
        if not starts:
            return None
        sn_next = S_next[:, :ACTION_DIM] / self._out_scale
        return {'starts': np.concatenate(starts), 's': s_n, 'next': sn_next}

    def _learn_rollout(self, seqs) -> float:
        """
        Take one actor step on the reward (Eq. 8, in code units) summed over a rollout.

        The ``rollout_steps``-step rollout is of the actor's own predictions from sampled training
        states, fed the measured rudder; the target networks follow by the soft update (Eq. 13).
        Returns the mean reward per step.
        """
        import torch

        hp = self.hp
        nets = self._torch_nets()
        k = hp.rollout_steps
        st = seqs['starts'][self.rng.integers(0, seqs['starts'].size, size=hp.batch_size)]
        idx = st[:, None] + np.arange(k)[None, :]  # (B, k) rows
        x = torch.from_numpy(seqs['s'][st].astype(np.float32))
        rud = torch.from_numpy(seqs['s'][idx, 3].astype(np.float32))  # delta at each step
        tgt = torch.from_numpy(seqs['next'][idx].astype(np.float32))  # (B, k, 3)
        sd = torch.from_numpy(self.sigma_delta.astype(np.float32))
        scaled = hp.parameterisation == 'scaled_residual'
        for grp in self.opt_actor.param_groups:
            grp['lr'] = hp.lr_actor * self._lr_factor()
        total = 0.0
        y = x[:, :ACTION_DIM]
        for j in range(k):
            if j:
                x = torch.cat([y, rud[:, j: j + 1]], dim=1)
            c = nets['actor'](x)
            y = x[:, :ACTION_DIM] + (sd * c if scaled else c)
            err = (y - tgt[:, j]) / sd if scaled else (y - tgt[:, j])
            total = total + err.abs().sum(dim=1).mean()
        loss = total / k  # minus the mean reward per step
        self.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(nets['actor_params'], 1.0)
        self.opt_actor.step()
        with torch.no_grad():
            torch._foreach_lerp_(nets['target_params'], nets['online_params'], hp.tau)
        self.steps += 1
        self._np_actor = None
        self._si_actor = None
        return -float(loss.detach())

    def _threads(self):
        import torch

        # denormal floats (saturated sigmoid/tanh gradients) slow a CPU update from ~3.5 ms to ~20
        # ms; flush them to zero while training (a per-thread CPU flag; harmless at these
        # magnitudes)
        torch.set_flush_denormal(True)
        n = self.hp.num_threads
        if n is None:
            return None
        old = torch.get_num_threads()
        if old != n:
            torch.set_num_threads(n)
        return old

    def _restore_threads(self, old):
        import torch

        if old is not None and old != torch.get_num_threads():
            torch.set_num_threads(old)

    # -- online API -------------------------------------------------------------------------------
    def observe(self, s: np.ndarray, s_next: np.ndarray) -> None:
        s = np.asarray(s, dtype=float).reshape(-1)
        s_next = np.asarray(s_next, dtype=float).reshape(-1)
        if s.size != STATE_DIM or s_next.size < ACTION_DIM:
            raise MethodError(
                f'{self.name}: observe() takes a state of 4 and a next state of >= 3 values, '
                f'got {s.size} and {s_next.size}'
            )
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(s_next[:ACTION_DIM]))):
            raise MethodError(f'{self.name}: observe() got NaN or infinite values')
        self.n_observed += 1
        if self.buffer is None:
            if self.scaler.fitted and self.sigma_delta is not None:
                # fixed scales, or a resumed model: a loaded base stays as it was fitted
                self._out_scale = self.scaler.scale[:ACTION_DIM].copy()
                self._make_buffer()
                self._raw_buffer = self.base_W is None and self._online_base_on()
            else:
                self._pending.append((s, s_next[:ACTION_DIM]))
                if len(self._pending) < self.hp.warmup:
                    return
                S = np.array([p[0] for p in self._pending])
                Sn = np.array([p[1] for p in self._pending])
                self._pending = []
                self._fit_normalisation(S, Sn, online=True)
                self._make_buffer()
                sn = self.scaler.transform(S)
                snn = self.scaler.transform(Sn)
                self._raw_buffer = self._online_base_on()
                if self._raw_buffer:
                    self._base_accumulate(sn, snn)
                    self._base_refit()
                gn = self._target_code(sn, snn, base=not self._raw_buffer)
                for i in range(S.shape[0]):
                    self._store(sn[i], gn[i])
                return
        s_n = s / self.scaler.scale
        sn_n = s_next[:ACTION_DIM] / self._out_scale
        if self._raw_buffer:
            self._base_accumulate(s_n, sn_n)
            if self._base_n % self.hp.base_refit_every == 0:
                self._base_refit()
        g = self._target_code(s_n, sn_n, base=not self._raw_buffer)
        self._store(s_n, g)

    def update(self, n_steps: int = 1) -> dict:
        n_steps = int(n_steps)
        stats = {'steps': self.steps, 'updated': 0}
        if self.buffer is None or len(self.buffer) < max(
            1, min(self.hp.learning_starts, self.hp.buffer_size)
        ):
            return stats
        old = self._threads()
        try:
            losses, rewards = [], []
            for _ in range(n_steps):
                self._fraction = min(1.0, self.steps / self.hp.schedule_steps)
                loss, rew = self._learn()
                losses.append(loss)
                rewards.append(rew)
        finally:
            self._restore_threads(old)
        stats.update(
            steps=self.steps,
            updated=n_steps,
            critic_loss=float(np.mean(losses)) if losses else None,
            mean_reward=float(np.mean(rewards)) if rewards else None,
            lr_actor=self.hp.lr_actor * self._lr_factor(),
            lr_critic=self.hp.lr_critic * self._lr_factor(),
            beta=self.buffer.beta,
        )
        return stats

    @property
    def ready(self) -> bool:
        return self.scaler.fitted and self.sigma_delta is not None and self.steps > 0

    # -- offline API ------------------------------------------------------------------------------
    def fit(
        self,
        S: np.ndarray,
        S_next: np.ndarray,
        budget_s: Optional[float] = None,
        callback: Optional[Callable[[dict], None]] = None,
        val: Optional[Tuple[np.ndarray, np.ndarray]] = None,
        n_steps: Optional[int] = None,
    ) -> dict:
        """
        Train on transitions for ``budget_s`` seconds or ``n_steps`` updates, whichever ends first.

        Without either, the ``budget_s`` hyperparameter applies; the ``max_epochs`` hyperparameter
        (passes over the training transitions) ends it earlier when reached first. ``val =
        (S_val, S_next_val)`` is only evaluated (RMSE in training-MaxAbs units, logged), never
        trained on. The learning-rate, beta and noise schedules run over the budget: by elapsed
        time, by steps when ``n_steps`` is given, or by the epoch cap, whichever is furthest.
        """
        hp = self.hp
        S, S_next = self._check_pairs(S, S_next)
        keep, held = holdout.split(S, S_next, hp.holdout_fraction)
        S_ho, Sn_ho = S[held], S_next[held]
        S, S_next = S[keep], S_next[keep]
        if val is not None:
            S_val, Sn_val = self._check_pairs(*val)
        if budget_s is None and n_steps is None:
            budget_s = hp.budget_s
        if budget_s is not None and not (budget_s > 0 and math.isfinite(budget_s)):
            raise MethodError(
                f'{self.name}: budget_s must be a positive number of seconds, got {budget_s!r}'
            )
        if n_steps is not None and int(n_steps) < 1:
            raise MethodError(f'{self.name}: n_steps must be >= 1, got {n_steps!r}')
        self._torch_nets()  # torch and the optimisers are imported here, not on the budget
        old = self._threads()
        t0 = time.perf_counter()
        try:
            self._fit_normalisation(S, S_next, online=False)
            self._make_buffer()
            s_n = self.scaler.transform(S)
            g_all = self._target_code(s_n, self.scaler.transform(S_next[:, :ACTION_DIM]))
            log: List[dict] = []
            acc = {'loss': [], 'reward': []}
            state = {'last_log': -1e9, 'episode': 0, 'episode_reward': None, 'best': None}
            self.shrink = np.ones(ACTION_DIM)
            self._si_actor = None

            step0 = self.steps  # a second fit() continues the networks with a fresh schedule

            # the epoch cap in updates: a long budget then gives what the cap gives
            cap = (
                max(1, int(math.ceil(hp.max_epochs * S.shape[0] / hp.batch_size)))
                if hp.max_epochs
                else None
            )

            def fraction():
                f = 0.0
                if budget_s is not None:
                    f = max(f, (time.perf_counter() - t0) / budget_s)
                if n_steps is not None:
                    f = max(f, (self.steps - step0) / int(n_steps))
                if cap is not None:
                    f = max(f, (self.steps - step0) / cap)
                return min(f, 1.0)

            def done():  # the budget, the steps or the cap used up
                return fraction() >= 1.0

            def maybe_log(force=False, select=True):
                now = time.perf_counter() - t0
                if not force and now - state['last_log'] < hp.log_every_s:
                    return
                state['last_log'] = now
                entry = {
                    'step': self.steps,
                    'wall_s': now,
                    'episode': state['episode'],
                    'critic_loss': float(np.mean(acc['loss'])) if acc['loss'] else None,
                    'mean_reward': float(np.mean(acc['reward'])) if acc['reward'] else None,
                    'lr_actor': hp.lr_actor * self._lr_factor(),
                    'lr_critic': hp.lr_critic * self._lr_factor(),
                    'beta': self.buffer.beta,
                    'noise_std': self._noise_std(),
                }
                # the paper's cumulative reward (Fig. 5a): Eq. 8 in MaxAbs units summed over the
                # training transitions, for the deterministic policy
                pred = self._predict_normalised(s_n)
                entry['train_cumulative_reward'] = float(
                    -np.sum(np.abs(pred - self.scaler.transform(S_next[:, :ACTION_DIM])))
                )
                if state['episode_reward'] is not None:
                    entry['episode_reward'] = state['episode_reward']
                if select and S_ho.shape[0] and hp.select_steps:
                    sc = holdout.rollout_score(
                        self.predict, S_ho, Sn_ho, self.scaler.scale, hp.select_steps
                    )
                    entry['holdout_score'] = sc['score']
                    if state['best'] is None or sc['score'] < state['best'][0]:
                        nets = self._torch_nets()
                        state['best'] = (
                            sc['score'],
                            self.steps,
                            {k: copy.deepcopy(nets[k].state_dict()) for k in self._NETS},
                        )
                if val is not None:
                    pv = self._predict_normalised(S_val / self.scaler.scale)
                    err = pv - Sn_val[:, :ACTION_DIM] / self._out_scale
                    rm = np.sqrt(np.mean(err**2, axis=0))
                    entry.update(
                        val_rmse=float(rm.mean()),
                        val_rmse_u=float(rm[0]),
                        val_rmse_v=float(rm[1]),
                        val_rmse_r=float(rm[2]),
                    )
                acc['loss'].clear()
                acc['reward'].clear()
                log.append(entry)
                if callback is not None:
                    callback(dict(entry))

            maybe_log(force=True)
            if hp.interaction == 'replay_all':
                self.buffer.add(
                    s=s_n, g=g_all, a=np.zeros_like(g_all), r=np.zeros((g_all.shape[0], 1))
                )
                if not hp.fresh_actions:
                    # stored actions of the initial policy with exploration noise, as an
                    # interaction would give
                    for i in range(S.shape[0]):
                        a = self._act(s_n[i])
                        self.buffer.data['a'][i % self.buffer.capacity] = a
                        self.buffer.data['r'][i % self.buffer.capacity, 0] = self.reward(
                            a, g_all[i]
                        )
                seqs = self._rollout_sequences(s_n, S, S_next) if hp.rollout_steps else None
                while not done():
                    self._fraction = fraction()
                    if seqs is not None and self._fraction >= 1.0 - hp.rollout_fraction:
                        rew = self._learn_rollout(seqs)
                        acc['reward'].append(rew)
                    else:
                        loss, rew = self._learn()
                        acc['loss'].append(loss)
                        acc['reward'].append(rew)
                    maybe_log()
            else:  # 'episodes': sweep the data in time order, one update per interaction (Fig. 3)
                finished = False
                while not finished:
                    self._ou[:] = 0.0
                    ep_r = 0.0
                    for i in range(S.shape[0]):
                        self._fraction = fraction()
                        ep_r += float(self._store(s_n[i], g_all[i])[0])
                        if len(self.buffer) >= min(hp.learning_starts, hp.buffer_size):
                            loss, rew = self._learn()
                            acc['loss'].append(loss)
                            acc['reward'].append(rew)
                        if done():
                            finished = True
                            break
                        maybe_log()
                    state['episode'] += 1
                    if not finished:
                        state['episode_reward'] = ep_r
            maybe_log(force=True)
            selected = None
            if state['best'] is not None:  # back to the networks of the best held-out score
                score, selected, saved = state['best']
                nets = self._torch_nets()
                for k in self._NETS:
                    nets[k].load_state_dict(saved[k])
                self._np_actor = self._si_actor = None
            if hp.shrink and S_ho.shape[0]:
                self.shrink = holdout.shrink_factors(S_ho, Sn_ho, self.predict(S_ho))
                self._si_actor = None
            if selected is not None or np.any(self.shrink != 1.0):
                maybe_log(force=True, select=False)  # the figures of the model as it is returned
        finally:
            self._restore_threads(old)
        t_time = time.perf_counter() - t0
        return {
            'method': self.name,
            't_time_s': t_time,
            'steps': self.steps,
            'log': log,
            'sigma_delta': [float(x) for x in self.sigma_delta],
            'scaler': self.scaler.to_dict(),
            'held_out': int(S_ho.shape[0]),
            'selected_step': selected,
            'shrink': [float(x) for x in self.shrink],
        }

    # -- prediction -------------------------------------------------------------------------------
    def _predictor(self) -> NumpyActor:
        if self._np_actor is None:
            which = 'target_actor' if self.hp.predict_with == 'target' else 'actor'
            if self._nets is None and self._arrays is not None:  # a loaded model: no torch
                self._np_actor = NumpyActor.from_arrays(
                    self._arrays, which, self.hp.actor_head, self.hp.actor_activation
                )
            else:
                from ship_ident.learning.networks import numpy_actor

                self._np_actor = numpy_actor(self._torch_nets()[which])
        return self._np_actor

    def _predict_normalised(self, s_n: np.ndarray) -> np.ndarray:
        out = self._decode(s_n, self._predictor()(s_n))
        if np.any(self.shrink != 1.0):
            out = s_n[..., :ACTION_DIM] + self.shrink * (out - s_n[..., :ACTION_DIM])
        return out

    def _si_predictor(self) -> NumpyActor:
        """
        Return the actor with the MaxAbs scaling and decoding folded into its first/last layers.

        x_n @ W0 = x @ (W0 / scale); for the residual codes the SI prediction is
        s[:3] + h @ (Wl * c) + bl * c with c = scale[:3] * sigma_delta (or scale[:3]).
        """
        if self._si_actor is None:
            npa = self._predictor()
            fast = copy.copy(npa)
            fast.W = list(npa.W)
            fast.b = list(npa.b)
            fast.W[0] = npa.W[0] / self.scaler.scale[:, None]
            if self.hp.parameterisation != 'absolute':
                c = self._out_scale * (
                    self.sigma_delta if self.hp.parameterisation == 'scaled_residual' else 1.0
                )
                c = c * self.shrink
                fast.W[-1] = npa.W[-1] * c[None, :]
                fast.b[-1] = npa.b[-1] * c
            self._base_si_W = (
                None
                if self.base_W is None
                else base_si_coefficients(
                    self.base_W, self.scaler.scale, self._out_scale * self.shrink
                )
            )
            self._base_clip_si = (
                None
                if self.base_W is None or self.base_lo is None
                else (self.base_lo * self.scaler.scale, self.base_hi * self.scaler.scale)
            )
            self._si_actor = fast
        return self._si_actor

    def predict(self, s: np.ndarray) -> np.ndarray:
        if self._out_scale is None or self.sigma_delta is None:
            raise MethodError(f'{self.name}: predict() before the model was fitted or warmed up')
        s = np.asarray(s, dtype=float)
        if s.shape[-1:] != (STATE_DIM,) or s.ndim > 2:
            raise MethodError(
                f'{self.name}: predict() takes a state (4,) or a batch (N, 4), got shape {s.shape}'
            )
        z = self._si_predictor()(s)
        if self._base_si_W is not None:  # the base, on SI terms, shrunk as the rest
            if self._base_clip_si is not None:  # an online base: within its data's range
                z += base_features(np.clip(s, *self._base_clip_si)) @ self._base_si_W
            else:
                z += base_features(s) @ self._base_si_W
        if self.hp.parameterisation == 'absolute':
            z = z * self._out_scale
            if np.any(self.shrink != 1.0):
                z = s[..., :ACTION_DIM] + self.shrink * (z - s[..., :ACTION_DIM])
            return z
        z += s[..., :ACTION_DIM]
        return z

    # -- persistence ------------------------------------------------------------------------------
    def get_state(self) -> Tuple[dict, Dict[str, np.ndarray]]:
        if not self.scaler.fitted or self.sigma_delta is None:
            raise MethodError(
                f'{self.name}: nothing to save before the model was fitted or warmed up'
            )
        hp = dataclasses.asdict(self.hp)
        for k in ('min_scale', 'scale', 'sigma_delta'):
            if hp[k] is not None:
                hp[k] = [float(x) for x in hp[k]]
        config = {
            'method': self.name,
            'format_version': FORMAT_VERSION,
            'seed': self.seed,
            'hyperparameters': hp,
            'scaler': self.scaler.to_dict(),
            'sigma_delta': [float(x) for x in self.sigma_delta],
            'steps': int(self.steps),
            'shrink': [float(x) for x in self.shrink],
            'base': self.base_W is not None,  # the base model (tensor base.W)
            'base_clip': self.base_W is not None and self.base_lo is not None,  # online: its
            # inputs' range (tensors base.lo, base.hi)
            'n_observed': int(self.n_observed),
            'input_names': ['u', 'v', 'r', 'delta'],
            'output_names': ['u', 'v', 'r'],
        }
        base = {} if self.base_W is None else {'base.W': self.base_W.astype(np.float32)}
        if config['base_clip']:
            base['base.lo'] = self.base_lo.astype(np.float32)
            base['base.hi'] = self.base_hi.astype(np.float32)
        if self._nets is None and self._arrays is not None:  # loaded, never trained here
            return config, dict({k: v.copy() for k, v in self._arrays.items()}, **base)
        from ship_ident.learning.networks import state_arrays

        nets = self._torch_nets()
        tensors = dict(base)
        for k in self._NETS:
            tensors.update(state_arrays(nets[k], k))
        return config, tensors

    @classmethod
    def from_state(cls, config: dict, tensors: Dict[str, np.ndarray]) -> 'PerDdpg':
        if not isinstance(config, dict):
            raise MethodError(f'{cls.name}: model config must be a JSON object')
        if config.get('method') != cls.name:
            raise MethodError(
                f'model was saved by method {config.get("method")!r}, not {cls.name!r}'
            )
        if config.get('format_version') != FORMAT_VERSION:
            raise MethodError(
                f'{cls.name}: model format version {config.get("format_version")!r} is not '
                f'{FORMAT_VERSION}, the one this version reads'
            )
        hp = config.get('hyperparameters')
        if not isinstance(hp, dict):
            raise MethodError(f'{cls.name}: model config lacks its hyperparameters')
        hp = dict(hp)
        hp.setdefault('base_terms', 'none')  # saved before the base model existed
        try:
            obj = cls(seed=int(config.get('seed', 0)), **hp)
        except TypeError as exc:
            raise MethodError(f'{cls.name}: bad hyperparameters in model config: {exc}') from None
        try:
            obj.scaler = MaxAbsScaler.from_dict(config.get('scaler'))
        except ScalerError as exc:
            raise MethodError(f'{cls.name}: {exc}') from None
        if not obj.scaler.fitted or obj.scaler.scale.shape != (STATE_DIM,):
            raise MethodError(f'{cls.name}: model config has no fitted 4-column scaler')
        sd = np.asarray(config.get('sigma_delta', []), dtype=float)
        if sd.shape != (ACTION_DIM,) or not np.all(np.isfinite(sd)) or np.any(sd <= 0):
            raise MethodError(
                f'{cls.name}: model config sigma_delta must be 3 positive numbers, got '
                f'{config.get("sigma_delta")!r:.80}'
            )
        obj.sigma_delta = sd
        obj._out_scale = obj.scaler.scale[:ACTION_DIM].copy()
        lam = np.asarray(
            config.get('shrink', [1.0] * ACTION_DIM), dtype=float
        )  # older models: none
        if lam.shape != (ACTION_DIM,) or not np.all((lam >= 0) & (lam <= 1)):
            raise MethodError(
                f'{cls.name}: model config shrink must be 3 numbers in [0, 1], got '
                f'{config.get("shrink")!r:.80}'
            )
        obj.shrink = lam
        shapes = {
            'actor': actor_shapes(
                STATE_DIM, ACTION_DIM, obj.hp.hidden, obj.hp.actor_hidden_layers
            ),
            'critic': critic_shapes(STATE_DIM, ACTION_DIM, obj.hp.hidden),
        }
        shapes['target_actor'], shapes['target_critic'] = shapes['actor'], shapes['critic']
        problems = [p for k in cls._NETS for p in check_arrays(tensors, k, shapes[k])]
        expected = {f'{k}.{n}' for k in cls._NETS for n in shapes[k]}
        has_base = config.get('base', False)  # older models: none
        clip = config.get('base_clip', False)  # offline bases and older models: none
        base_shapes = {}
        if not isinstance(has_base, bool):
            problems.append(f'config base must be true or false, got {has_base!r:.40}')
        elif has_base:
            base_shapes['W'] = (N_BASE, ACTION_DIM)
        if not isinstance(clip, bool) or (clip and has_base is not True):
            problems.append(
                f'config base_clip must be false, or true with a base, got {clip!r:.40}'
            )
        elif clip:
            base_shapes.update(lo=(STATE_DIM,), hi=(STATE_DIM,))
        bad = check_arrays(tensors, 'base', base_shapes)
        problems += bad
        if base_shapes and not bad:
            obj.base_W = np.asarray(tensors['base.W'], dtype=float).copy()
            if clip:
                lo = np.asarray(tensors['base.lo'], dtype=float).copy()
                hi = np.asarray(tensors['base.hi'], dtype=float).copy()
                if np.any(lo > hi):
                    problems.append('tensors base.lo and base.hi must hold lo <= hi')
                obj.base_lo, obj.base_hi = lo, hi
        known = {f'base.{k}' for k in base_shapes}
        extra = sorted(set(tensors) - expected - known)
        if extra:
            problems.append(f'unexpected tensor(s) {", ".join(extra[:5])}')
        if problems:
            raise MethodError(
                f'{cls.name}: model tensors do not match the network: ' + '; '.join(problems[:5])
            )
        obj._arrays = {
            k: np.asarray(tensors[k], dtype=np.float32).copy() for k in sorted(expected)
        }
        obj.steps = int(config.get('steps', 0))
        obj.n_observed = int(config.get('n_observed', 0))
        obj._fraction = min(1.0, obj.steps / obj.hp.schedule_steps)
        return obj


@register
class PerDdpgOurs(PerDdpg):
    """``per-ddpg``: our configuration (the default method)."""

    name = 'per-ddpg'
    defaults = OURS


@register
class PerDdpgFaithful(PerDdpg):
    """``per-ddpg-faithful``: the paper's configuration; ``per=False`` gives its improved DDPG."""

    name = 'per-ddpg-faithful'
    defaults = FAITHFUL


@register
class Ddpg(PerDdpg):
    """``ddpg``: our configuration with uniform replay (the PER ablation)."""

    name = 'ddpg'
    defaults = dataclasses.replace(OURS, per=False)
