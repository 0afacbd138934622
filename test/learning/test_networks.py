"""Actor / critic structure of Zhu et al. (2023), section 3.3, and the NumPy forward."""

import numpy as np
import pytest
import torch
from torch import nn

from ship_ident.learning.networks import Actor, Critic, load_arrays, numpy_actor, state_arrays
from ship_ident.learning.numpy_nets import NumpyActor, actor_shapes, critic_shapes


def _linears(module):
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def test_actor_structure_and_sigmoid_tanh_head():
    torch.manual_seed(0)
    actor = Actor(head='sigmoid_tanh')
    lin = _linears(actor)
    assert [(m.in_features, m.out_features) for m in lin] == [(4, 128), (128, 128), (128, 3)]
    # push the pre-activations far out: u' stays in (0, 1), v', r' in (-1, 1)
    with torch.no_grad():
        actor.out.weight.mul_(1e4)
    y = actor(torch.randn(256, 4) * 10)
    assert y.shape == (256, 3)
    assert torch.all((y[:, 0] >= 0) & (y[:, 0] <= 1))
    assert torch.all((y[:, 1:] >= -1) & (y[:, 1:] <= 1))
    assert (y[:, 1:] < 0).any()  # tanh outputs take both signs, the sigmoid one cannot
    lin_actor = Actor(head='linear')
    with torch.no_grad():
        lin_actor.out.weight.mul_(1e4)
    assert lin_actor(torch.randn(64, 4) * 10).abs().max() > 1


def test_critic_structure():
    critic = Critic()
    shapes = {n: tuple(p.shape) for n, p in critic.named_parameters() if n.endswith('weight')}
    # state branch 2 FC, action branch 1 FC, concatenation, 2 FC -> Q: five FC layers, 7 inputs
    assert shapes == {
        'state_branch.0.weight': (128, 4),
        'state_branch.2.weight': (128, 128),
        'action_branch.0.weight': (128, 3),
        'joint.0.weight': (128, 256),
        'out.weight': (1, 128),
    }
    q = critic(torch.randn(10, 4), torch.randn(10, 3))
    assert q.shape == (10,)


def test_final_layers_start_near_zero():
    actor = Actor(head='linear')
    assert actor(torch.randn(100, 4)).abs().max() < 0.05
    assert Critic()(torch.randn(100, 4), torch.randn(100, 3)).abs().max() < 0.05


def test_numpy_actor_matches_torch():
    torch.manual_seed(1)
    for head in ('sigmoid_tanh', 'linear'):
        for activation in ('relu', 'tanh'):
            actor = Actor(head=head, activation=activation)
            with torch.no_grad():
                actor.out.weight.mul_(100)
            x = np.random.default_rng(0).normal(size=(50, 4))
            ref = actor(torch.as_tensor(x, dtype=torch.float32)).detach().numpy()
            npa = numpy_actor(actor)
            assert npa.activation == activation
            assert np.allclose(npa(x), ref, atol=1e-5)
            assert np.allclose(npa(x[3]), ref[3], atol=1e-5)  # a single state (4,)


def test_tanh_actor_has_tanh_hidden_units_and_an_unknown_activation_is_refused():
    actor = Actor(activation='tanh')
    assert [type(m) for m in actor.body] == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh]
    assert [type(m) for m in Actor().body] == [nn.Linear, nn.ReLU, nn.Linear, nn.ReLU]
    with pytest.raises(ValueError, match='activation'):
        Actor(activation='sigmoid')
    with pytest.raises(ValueError, match='activation'):
        NumpyActor([np.zeros((4, 3))], [np.zeros(3)], 'linear', activation='silu')


def test_state_arrays_round_trip_and_shape_check():
    a, b = Actor(), Actor()
    arrays = state_arrays(a, 'actor')
    assert all(v.dtype == np.float32 for v in arrays.values())
    assert load_arrays(b, 'actor', arrays) == []
    x = torch.randn(5, 4)
    assert torch.allclose(a(x), b(x))
    bad = dict(arrays)
    bad['actor.out.weight'] = np.zeros((3, 64), np.float32)
    problems = load_arrays(b, 'actor', bad)
    assert problems and 'shape (3, 64)' in problems[0]
    del bad['actor.out.bias']
    assert any('missing' in p for p in load_arrays(b, 'actor', bad))


def test_numpy_shapes_are_the_torch_modules_own():
    """
    Check that the numpy shapes are the torch modules' own.

    Serving checks a model's arrays against these shapes without torch: they must be the modules'.
    """
    for hidden, layers in ((128, 2), (32, 3)):
        actor = Actor(hidden=hidden, n_hidden=layers, head='linear')
        assert {k: tuple(v.shape) for k, v in actor.state_dict().items()} == actor_shapes(
            4, 3, hidden, layers
        )
        critic = Critic(hidden=hidden)
        assert {k: tuple(v.shape) for k, v in critic.state_dict().items()} == critic_shapes(
            4, 3, hidden
        )
