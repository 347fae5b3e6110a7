"""``log_diagnostics``: every loss of the package without its diagnostics computes the same
losses, gradients, priorities and support updates, bitwise, and returns exactly its
``out_keys``."""

from __future__ import annotations

import functools
import operator

import pytest
import torch
from nets import categorical_critic, dqn_actor, plain_critic, sac_actor, td3_actor, transitions
from torchrl.data import OneHot
from torchrl.modules import MLP, DistributionalQValueActor, QValueActor

from torchrl_ahl import (
    DIAGNOSTIC_KEYS,
    TARGET_KEYS,
    AdaptiveSupport,
    AHLGaussianDQNLoss,
    AHLGaussianSACLoss,
    AHLGaussianTD3Loss,
)
from torchrl_ahl.baselines import C51DQNLoss, MSEDQNLoss, MSESACLoss, MSETD3Loss

B, OBS, ACT, N_ACTIONS, BINS = 16, 5, 3, 4, 21


def _ahl_dqn(**kwargs):
    support = AdaptiveSupport(-1.0, 1.0, BINS)  # targets outside: the interval moves each step
    actor, spec = dqn_actor(support, OBS, N_ACTIONS)
    return AHLGaussianDQNLoss(actor, action_space=spec, **kwargs)


def _ahl_sac(**kwargs):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    actor, spec = sac_actor(OBS, ACT)
    critic = categorical_critic(support, OBS, ACT)
    return AHLGaussianSACLoss(actor, critic, action_spec=spec, **kwargs)


def _ahl_td3(**kwargs):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    actor, spec = td3_actor(OBS, ACT)
    critic = categorical_critic(support, OBS, ACT)
    return AHLGaussianTD3Loss(actor, critic, action_spec=spec, **kwargs)


def _mse_dqn(**kwargs):
    actor = QValueActor(
        MLP(in_features=OBS, out_features=N_ACTIONS, num_cells=[16]), spec=OneHot(N_ACTIONS)
    )
    return MSEDQNLoss(actor, action_space="one_hot", **kwargs)


def _mse_sac(**kwargs):
    actor, spec = sac_actor(OBS, ACT)
    return MSESACLoss(actor, plain_critic(OBS, ACT), action_spec=spec, **kwargs)


def _mse_td3(**kwargs):
    actor, spec = td3_actor(OBS, ACT)
    return MSETD3Loss(actor, plain_critic(OBS, ACT), action_spec=spec, **kwargs)


def _c51(**kwargs):
    net = torch.nn.Sequential(
        MLP(in_features=OBS, out_features=51 * N_ACTIONS, num_cells=[16]),
        torch.nn.Unflatten(-1, (51, N_ACTIONS)),
    )
    actor = DistributionalQValueActor(
        net, support=torch.linspace(-10.0, 10.0, 51), spec=OneHot(N_ACTIONS)
    )
    return C51DQNLoss(actor, gamma=0.99, **kwargs)


#: name -> (builder, discrete actions, the keys log_diagnostics adds)
LOSSES = {
    "ahl_dqn": (_ahl_dqn, True, (*DIAGNOSTIC_KEYS, *TARGET_KEYS)),
    "ahl_sac": (_ahl_sac, False, (*DIAGNOSTIC_KEYS, *TARGET_KEYS)),
    "ahl_td3": (_ahl_td3, False, (*DIAGNOSTIC_KEYS, *TARGET_KEYS)),
    "mse_dqn": (_mse_dqn, True, TARGET_KEYS),
    "mse_sac": (_mse_sac, False, TARGET_KEYS),
    "mse_td3": (_mse_td3, False, TARGET_KEYS),
    "c51": (_c51, True, (*DIAGNOSTIC_KEYS, *TARGET_KEYS)),
}


def _build(name, **kwargs):
    torch.manual_seed(0)  # the same initial weights for every copy
    return LOSSES[name][0](**kwargs)


def _data(discrete: bool, seed: int):
    gen = torch.Generator().manual_seed(seed)
    if discrete:
        action = OneHot(N_ACTIONS).rand((B,))
    else:
        action = torch.rand(B, ACT, generator=gen) * 2 - 1
    # rewards of size 10: AdaptiveSupport's [-1, 1] grows at every update
    return transitions(action, OBS, gen, reward_scale=10.0)


def _step(loss, data, seed):
    """One forward and backward on a copy of ``data``: the output, the priorities written into
    the batch, and every parameter's gradient."""
    batch = data.clone()
    torch.manual_seed(seed)
    out = loss(batch)
    terms = [out[k] for k in out.keys() if k.startswith("loss")]
    functools.reduce(operator.add, terms).backward()
    grads = {name: p.grad.clone() for name, p in loss.named_parameters() if p.grad is not None}
    loss.zero_grad(set_to_none=True)
    return out, batch.get("td_error", None), grads


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_without_diagnostics_every_loss_computes_the_same_update(name):
    _, discrete, added = LOSSES[name]
    on, off = _build(name), _build(name, log_diagnostics=False)
    assert on.log_diagnostics and not off.log_diagnostics
    for seed in range(3):  # with AdaptiveSupport the interval moves: it must move alike
        data = _data(discrete, seed)
        out_on, priority_on, grads_on = _step(on, data, seed)
        out_off, priority_off, grads_off = _step(off, data, seed)
        assert set(out_on.keys()) == set(on.out_keys)
        assert set(out_off.keys()) == set(off.out_keys)
        assert set(out_on.keys()) - set(out_off.keys()) == set(added)
        assert len(on.out_keys) == len(off.out_keys) + len(added)
        for key in out_off.keys():
            assert torch.equal(out_on[key], out_off[key]), key
        if priority_on is not None:
            assert torch.equal(priority_on, priority_off)
        assert grads_on.keys() == grads_off.keys() and grads_on
        for key, grad in grads_on.items():
            assert torch.equal(grad, grads_off[key]), key
        state_on, state_off = on.state_dict(), off.state_dict()
        for key, value in state_on.items():
            assert torch.equal(value, state_off[key]), key
    if name.startswith("ahl"):
        assert on.support.num_updates.item() == 3
        assert on.support.v_max.item() > 1.0  # it did move


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_the_switch_can_be_turned_and_only_takes_a_bool(name):
    _, discrete, added = LOSSES[name]
    loss = _build(name)
    with_all = list(loss.out_keys)
    loss.log_diagnostics = False
    assert loss.out_keys == [k for k in with_all if k not in added]
    out, _, _ = _step(loss, _data(discrete, 0), 0)
    assert not set(added) & set(out.keys())
    loss.log_diagnostics = True
    assert loss.out_keys == with_all
    out, _, _ = _step(loss, _data(discrete, 1), 1)
    assert set(added) <= set(out.keys())
    with pytest.raises(TypeError, match="log_diagnostics must be True or False, got 1"):
        loss.log_diagnostics = 1
    with pytest.raises(TypeError, match="log_diagnostics must be True or False, got 'no'"):
        _build(name, log_diagnostics="no")


@pytest.mark.parametrize("name", ["ahl_sac", "ahl_dqn", "mse_td3"])
def test_the_tensordict_free_call_returns_the_out_keys_without_diagnostics(name):
    _, discrete, _ = LOSSES[name]
    data = _data(discrete, 0)
    first = _build(name, log_diagnostics=False)
    torch.manual_seed(0)
    expected = first(data.clone())
    loss = _build(name, log_diagnostics=False)  # a fresh copy: the first call moved its support
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: data.get(k) for k in loss.in_keys}
    torch.manual_seed(0)
    values = loss(**kwargs)
    values = values if isinstance(values, tuple) else (values,)
    assert len(values) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, values, strict=True):
        torch.testing.assert_close(value, expected[key], msg=key)


def test_c51_computes_its_loss_before_the_diagnostics_run_its_network():
    """C51's diagnostics run its network twice: after the loss, so that a network drawing
    random numbers (dropout, in training mode) computes the same loss with or without them."""
    losses = []
    for log in (True, False):
        torch.manual_seed(0)
        net = torch.nn.Sequential(
            MLP(in_features=OBS, out_features=51 * N_ACTIONS, num_cells=[16], dropout=0.5),
            torch.nn.Unflatten(-1, (51, N_ACTIONS)),
        )
        actor = DistributionalQValueActor(
            net, support=torch.linspace(-10.0, 10.0, 51), spec=OneHot(N_ACTIONS)
        )
        loss = C51DQNLoss(actor, gamma=0.99, log_diagnostics=log)
        torch.manual_seed(1)
        losses.append(loss(_data(True, 0))["loss"])
    assert torch.equal(losses[0], losses[1])


@pytest.mark.parametrize("name", ["ahl_dqn", "mse_sac", "ahl_td3"])
def test_out_keys_follow_the_switch_again_after_a_selection_is_reset(name):
    _, discrete, added = LOSSES[name]
    loss = _build(name)
    full = list(loss.out_keys)
    assert loss.out_keys_source == full
    loss.select_out_keys(full[0])
    assert loss.out_keys == [full[0]] and loss.out_keys_source == full
    loss.reset_out_keys()
    assert loss.out_keys == full
    loss.log_diagnostics = False  # the reset wrote the full list back: no selection is left
    assert loss.out_keys == loss.out_keys_source == [k for k in full if k not in added]
    data = _data(discrete, 0)
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: data.get(k) for k in loss.in_keys}
    values = loss(**kwargs)  # the tensordict-free call returns the out_keys it has now
    assert len(values if isinstance(values, tuple) else (values,)) == len(loss.out_keys)
