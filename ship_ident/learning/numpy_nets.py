"""
The agent's networks as NumPy arrays: shapes, checks and the actor's forward pass (no torch).

Serving a model (the ``predictor`` node, the ``identifier``'s predict-side copy, ``ship-ident
evaluate``) needs only the actor's forward pass; it runs here on the saved arrays, so a process
that serves a ``per-ddpg`` model never imports torch. The array names are those of
:mod:`ship_ident.learning.networks`' torch modules (``<prefix>.body.0.weight``,
``<prefix>.out.bias``, …); ``test/learning/test_networks.py`` checks that the shapes below are the
modules' own.
"""

from __future__ import annotations

from typing import Dict, List, Tuple

import numpy as np

HEADS = ('sigmoid_tanh', 'linear')


def _relu(h: np.ndarray) -> np.ndarray:
    np.maximum(h, 0.0, out=h)
    return h


def _tanh(h: np.ndarray) -> np.ndarray:
    np.tanh(h, out=h)
    return h


# between the actor's hidden layers, in place (also the ensemble's stacked forward pass)
ACTIVATION_FNS = {'relu': _relu, 'tanh': _tanh}
ACTIVATIONS = tuple(ACTIVATION_FNS)


def actor_shapes(n_in: int, n_out: int, hidden: int, n_hidden: int) -> Dict[str, Tuple[int, ...]]:
    """Parameter shapes of :class:`ship_ident.learning.networks.Actor` (torch layout: out × in)."""
    shapes: Dict[str, Tuple[int, ...]] = {}
    w = n_in
    for i in range(n_hidden):
        shapes[f'body.{2 * i}.weight'] = (hidden, w)
        shapes[f'body.{2 * i}.bias'] = (hidden,)
        w = hidden
    shapes['out.weight'] = (n_out, w)
    shapes['out.bias'] = (n_out,)
    return shapes


def critic_shapes(n_state: int, n_action: int, hidden: int) -> Dict[str, Tuple[int, ...]]:
    """Parameter shapes of :class:`ship_ident.learning.networks.Critic`."""
    return {
        'state_branch.0.weight': (hidden, n_state),
        'state_branch.0.bias': (hidden,),
        'state_branch.2.weight': (hidden, hidden),
        'state_branch.2.bias': (hidden,),
        'action_branch.0.weight': (hidden, n_action),
        'action_branch.0.bias': (hidden,),
        'joint.0.weight': (hidden, 2 * hidden),
        'joint.0.bias': (hidden,),
        'out.weight': (1, hidden),
        'out.bias': (1,),
    }


def check_arrays(
    tensors: Dict[str, np.ndarray], prefix: str, shapes: Dict[str, Tuple[int, ...]]
) -> List[str]:
    """Problems (empty when fine) with the arrays ``prefix.<name>`` against the expected shapes."""
    problems = []
    for k, shape in shapes.items():
        name = f'{prefix}.{k}'
        if name not in tensors:
            problems.append(f'missing tensor {name!r}')
            continue
        arr = np.asarray(tensors[name])
        if tuple(arr.shape) != tuple(shape):
            problems.append(
                f'tensor {name!r} has shape {tuple(arr.shape)}, expected {tuple(shape)}'
            )
        elif not np.all(np.isfinite(arr)):
            problems.append(f'tensor {name!r} holds NaN or infinite values')
    return problems


class NumpyActor:
    """
    Run the actor's forward pass in float64 NumPy.

    It is a cheap single-state prediction, ~5-10 µs a call; a torch forward costs ~30-60 µs of
    dispatch overhead (``benchmarks/learner_speed.py``).

    ``W[i]`` are (in, out) matrices, ``b[i]`` the biases; ``activation`` (ReLU or tanh) between
    the layers, then the head.
    """

    def __init__(
        self, W: List[np.ndarray], b: List[np.ndarray], head: str, activation: str = 'relu'
    ):
        if head not in HEADS:
            raise ValueError(f'unknown actor head {head!r}; choose one of {HEADS}')
        if activation not in ACTIVATIONS:
            raise ValueError(
                f'unknown actor activation {activation!r}; choose one of {ACTIVATIONS}'
            )
        self.W, self.b, self.head, self.activation = W, b, head, activation
        self._act = ACTIVATION_FNS[activation]

    @classmethod
    def from_arrays(
        cls, tensors: Dict[str, np.ndarray], prefix: str, head: str, activation: str = 'relu'
    ) -> 'NumpyActor':
        """From the arrays ``prefix.body.<2i>.weight`` … ``prefix.out.bias`` (torch's layout)."""
        n_hidden = sum(
            1 for k in tensors if k.startswith(f'{prefix}.body.') and k.endswith('.weight')
        )
        names = [f'{prefix}.body.{2 * i}' for i in range(n_hidden)] + [f'{prefix}.out']
        W = [np.asarray(tensors[n + '.weight'], dtype=np.float64).T.copy() for n in names]
        b = [np.asarray(tensors[n + '.bias'], dtype=np.float64).copy() for n in names]
        return cls(W, b, head, activation)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = x
        n = len(self.W) - 1
        for i in range(n):
            h = h @ self.W[i]
            h += self.b[i]
            self._act(h)
        z = h @ self.W[n] + self.b[n]
        if self.head == 'sigmoid_tanh':
            # one tanh call: sigmoid(x) = (1 + tanh(x / 2)) / 2
            z[..., 0] *= 0.5
            np.tanh(z, out=z)
            z[..., 0] = 0.5 * (1.0 + z[..., 0])
        return z
