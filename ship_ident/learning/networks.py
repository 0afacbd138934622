"""
Actor and critic networks of the improved PER-DDPG (Zhu et al. 2023, section 3.3 and Fig. 2).

Actor ``mu(s)``: 4 inputs ``[u, v, r, delta]`` -> ``n_hidden`` fully connected layers of 128 units
with ReLU (Lillicrap et al. 2015; ``activation='tanh'``: tanh) -> 3 outputs. The paper says "the
hidden layer consists of multiple FC layers with 128 neurons"; we use two hidden layers
(``ACTOR_HIDDEN_LAYERS``), the depth of Lillicrap et al.'s (2015) low-dimensional DDPG networks,
which the paper defers to for unstated details.

Output heads:

* ``'sigmoid_tanh'`` (the paper's: "the output layer employs the sigmoid and tanh functions"):
  sigmoid on u' and tanh on v', r'. In MaxAbs units (Eq. 21) the surge speed of a ship under way is
  positive, u/|u|max in (0, 1], the range of a sigmoid; sway and yaw rate change sign and lie in
  [-1, 1], the range of tanh. That is the only assignment that covers the data.
* ``'linear'``: no squashing, for the residual parameterisations (the agent forms
  ``a = s + f(s)`` or ``a = s + sigma_delta * f(s)`` around it).

Critic ``Q(s, a)``: 7 inputs. The state passes two FC layers (4 -> 128 -> 128), the action one
(3 -> 128); the two features are concatenated (256) and pass two FC layers (256 -> 128 -> 1): five
FC layers, as the paper's "state and action information are separately processed by two FC layers
and one FC layer ... then concatenated ... passed through two FC layers to produce the final Q".

Initialisation: PyTorch's default for hidden layers, the last layer of both networks uniform in
``[-3e-3, 3e-3]`` (Lillicrap et al. 2015, section 7, "to ensure the initial outputs ... were near
zero").

:func:`numpy_actor` makes a float64 NumPy copy of an actor for prediction
(:class:`ship_ident.learning.numpy_nets.NumpyActor`, torch-free: serving never imports torch).
"""

from __future__ import annotations

from typing import Dict, List

import numpy as np
import torch
from torch import nn

from ship_ident.learning.numpy_nets import ACTIVATIONS, HEADS, NumpyActor, check_arrays

HIDDEN = 128  # Zhu et al. 2023, section 3.3: FC layers of 128 neurons
ACTOR_HIDDEN_LAYERS = 2  # "multiple FC layers"; 2 as Lillicrap et al. 2015
FINAL_INIT = 3e-3  # Lillicrap et al. 2015, section 7


def _final_init(layer: nn.Linear) -> None:
    nn.init.uniform_(layer.weight, -FINAL_INIT, FINAL_INIT)
    nn.init.uniform_(layer.bias, -FINAL_INIT, FINAL_INIT)


class Actor(nn.Module):
    def __init__(
        self,
        n_in: int = 4,
        n_out: int = 3,
        hidden: int = HIDDEN,
        n_hidden: int = ACTOR_HIDDEN_LAYERS,
        head: str = 'sigmoid_tanh',
        activation: str = 'relu',
    ):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f'unknown actor head {head!r}; choose one of {HEADS}')
        if activation not in ACTIVATIONS:
            raise ValueError(
                f'unknown actor activation {activation!r}; choose one of {ACTIVATIONS}'
            )
        self.head, self.activation = head, activation
        act = nn.ReLU if activation == 'relu' else nn.Tanh
        layers: List[nn.Module] = []
        w = n_in
        for _ in range(n_hidden):
            layers += [nn.Linear(w, hidden), act()]
            w = hidden
        self.body = nn.Sequential(*layers)
        self.out = nn.Linear(w, n_out)
        _final_init(self.out)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        z = self.out(self.body(s))
        if self.head == 'sigmoid_tanh':
            return torch.cat([torch.sigmoid(z[..., :1]), torch.tanh(z[..., 1:])], dim=-1)
        return z


class Critic(nn.Module):
    def __init__(self, n_state: int = 4, n_action: int = 3, hidden: int = HIDDEN):
        super().__init__()
        self.state_branch = nn.Sequential(
            nn.Linear(n_state, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.action_branch = nn.Sequential(nn.Linear(n_action, hidden), nn.ReLU())
        self.joint = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU())
        self.out = nn.Linear(hidden, 1)
        _final_init(self.out)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        h = torch.cat([self.state_branch(s), self.action_branch(a)], dim=-1)
        return self.out(self.joint(h)).squeeze(-1)


def state_arrays(module: nn.Module, prefix: str) -> Dict[str, np.ndarray]:
    """Return the module's parameters as float32 numpy arrays named ``prefix.<param>``."""
    return {
        f'{prefix}.{k}': v.detach().cpu().numpy().astype(np.float32).copy()
        for k, v in module.state_dict().items()
    }


def load_arrays(module: nn.Module, prefix: str, tensors: Dict[str, np.ndarray]) -> List[str]:
    """Load ``prefix.<param>`` arrays into ``module``; return the problems found (none if fine)."""
    sd = module.state_dict()
    problems = check_arrays(tensors, prefix, {k: tuple(v.shape) for k, v in sd.items()})
    if not problems:
        module.load_state_dict(
            {
                k: torch.as_tensor(np.asarray(tensors[f'{prefix}.{k}']), dtype=v.dtype)
                for k, v in sd.items()
            }
        )
    return problems


def numpy_actor(actor: Actor) -> NumpyActor:
    """Return a float64 NumPy copy of an :class:`Actor`'s forward pass (see :mod:`.numpy_nets`)."""
    return NumpyActor.from_arrays(
        state_arrays(actor, 'actor'), 'actor', actor.head, actor.activation
    )
