"""The losses' contract beyond TorchRL's: where the support moves, non-finite targets, empty
batches, and a trained critic saved and loaded with its support."""

from __future__ import annotations

import pytest
import torch
from test_objectives import ACT, BINS, CRITIC_LOSS, LOSSES, N_ACTIONS, OBS, B, _call, _critic, _data
from torchrl.data import OneHot
from torchrl.modules import MLP

from torchrl_ahl import (
    DIAGNOSTIC_KEYS,
    AdaptiveSupport,
    CategoricalQValueActor,
    CategoricalQValueCritic,
    FixedSupport,
)
from torchrl_ahl.baselines import C51DQNLoss, MSEDQNLoss, MSESACLoss, MSETD3Loss

ALGOS = sorted(LOSSES)


def _estimator_call(algo, loss, data):
    """A target computed by hand through the loss's own value estimator, as for logging."""
    data = data.clone()
    if algo == "dqn":
        return loss.value_estimator.value_estimate(
            data, target_params=loss.target_value_network_params
        )
    data.set(("next", loss.value_estimator.tensor_keys.value), torch.zeros(B, 1))
    return loss.value_estimator.value_estimate(data)


# -- 1. the support moves in one place ------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_the_estimator_alone_never_moves_the_support(algo):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    data = _data(discrete=algo == "dqn", reward_scale=100.0)
    state = {k: v.clone() for k, v in support.state_dict().items()}
    for _ in range(2):
        _estimator_call(algo, loss, data)
    for key, value in support.state_dict().items():
        assert torch.equal(value, state[key]), key
    _call(loss, data)
    assert support.num_updates.item() == 1
    assert support.v_max.item() > 1.0
    _estimator_call(algo, loss, data)
    assert support.num_updates.item() == 1


@pytest.mark.parametrize("algo", ALGOS)
def test_each_forward_steps_the_support_exactly_once(algo):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    data = _data(discrete=algo == "dqn", reward_scale=100.0)
    for calls in (1, 2, 3):
        _call(loss, data)
        assert support.num_updates.item() == calls


def test_two_losses_sharing_an_estimator_step_only_their_own_support():
    first, second = AdaptiveSupport(-1.0, 1.0, BINS), AdaptiveSupport(-1.0, 1.0, BINS)
    a, b = LOSSES["dqn"](first), LOSSES["dqn"](second)
    b.value_estimator = a.value_estimator  # one TorchRL estimator, two losses
    assert b.value_estimator is a.value_estimator  # (nn.Module's setattr had kept b's own)
    data = _data(discrete=True, reward_scale=100.0)
    _call(a, data)
    _call(a, data)
    _call(b, data)
    assert (first.num_updates.item(), second.num_updates.item()) == (2, 1)


# -- 3. non-finite targets and empty batches ------------------------------------------------------


def _poisoned(algo, value, data=None):
    data = _data(discrete=algo == "dqn") if data is None else data.clone()
    data["next", "reward"][3] = value
    return data


@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
@pytest.mark.parametrize("algo", ALGOS)
def test_one_non_finite_reward_leaves_every_parameter_finite(algo, value):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    data = _poisoned(algo, value)
    torch.manual_seed(0)
    out = loss(data)
    total = sum(v for k, v in out.items() if k.startswith("loss_") or k == "loss")
    assert torch.isfinite(total)
    total.backward()
    optim.step()
    for name, param in loss.named_parameters():
        assert torch.isfinite(param).all(), name
    for key in DIAGNOSTIC_KEYS:
        assert torch.isfinite(out[key]), key
    assert out["nonfinite_target_fraction"].item() == pytest.approx(1 / B)
    assert torch.isfinite(out["target_min"]) and torch.isfinite(out["target_max"])
    assert support.num_skipped_updates.item() == 1 and support.num_updates.item() == 0
    assert torch.isfinite(data["td_error"]).all() and data["td_error"][3].item() == 0.0


@pytest.mark.parametrize("algo", ALGOS)
def test_a_non_finite_target_weighs_zero_in_the_critic_loss(algo):
    """Per sample, the poisoned sample's critic loss is 0 and the others are unchanged."""
    support = FixedSupport(-5.0, 5.0, BINS)
    extra = {"scalar_output_mode": "exclude"} if algo == "sac" else {}
    loss = LOSSES[algo](support, reduction="none", **extra)
    key = CRITIC_LOSS[algo]
    data = _data(discrete=algo == "dqn")
    clean = _call(loss, data)
    poisoned = _call(loss, _poisoned(algo, float("nan"), data))
    assert poisoned[key][3].item() == 0.0
    keep = torch.arange(B) != 3
    torch.testing.assert_close(poisoned[key][keep], clean[key][keep])
    expected = torch.zeros(B)
    expected[3] = 1.0
    torch.testing.assert_close(poisoned["nonfinite_target_fraction"], expected)


@pytest.mark.parametrize("algo", ALGOS)
def test_an_empty_batch_is_a_clear_error(algo):
    loss = LOSSES[algo](AdaptiveSupport(-1.0, 1.0, BINS))
    with pytest.raises(ValueError, match="empty batch"):
        loss(_data(discrete=algo == "dqn")[:0])
    assert loss.support.num_updates.item() == 0


def test_the_baselines_reject_an_empty_batch_too():
    from test_baselines import _c51_actor, _dqn_actor, _sac_parts
    from test_baselines import _data as baseline_data

    empty = baseline_data(discrete=True)[:0]
    for loss in (
        MSEDQNLoss(_dqn_actor(), action_space="one_hot"),
        C51DQNLoss(_c51_actor(), gamma=0.9),
    ):
        with pytest.raises(ValueError, match="empty batch"):
            loss(empty.clone())
    actor, critic, spec = _sac_parts()
    for cls in (MSESACLoss, MSETD3Loss):
        with pytest.raises(ValueError, match="empty batch"):
            cls(actor, critic, action_spec=spec)(baseline_data(discrete=False)[:0])


# -- 4. a trained critic, saved and loaded with its support ---------------------------------------


def _train(loss, algo, steps=3):
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for i in range(steps):
        out = _call(loss, _data(discrete=algo == "dqn", reward_scale=50.0, seed=i))
        out[CRITIC_LOSS[algo]].backward()
        optim.step()
        optim.zero_grad()


def _fresh_critic(algo):
    support = AdaptiveSupport(-3.0, 7.0, BINS)  # another interval: loading must replace it
    torch.manual_seed(99)
    if algo == "dqn":
        net = MLP(in_features=OBS, out_features=N_ACTIONS * BINS, num_cells=[16])
        return CategoricalQValueActor(net, support, OneHot(N_ACTIONS)), "action_value"
    return _critic(support), "state_action_value"


@pytest.mark.parametrize("algo", ALGOS)
def test_a_trained_critic_round_trips_with_its_support(algo, tmp_path):
    support = AdaptiveSupport(-1.0, 1.0, BINS, lr=0.05)
    loss = LOSSES[algo](support)
    _train(loss, algo)
    assert support.v_max.item() > 1.0
    member = 1 if algo != "dqn" else 0
    torch.save(loss.critic_state_dict(member), tmp_path / "critic.pt")

    critic, value_key = _fresh_critic(algo)
    critic.load_state_dict(torch.load(tmp_path / "critic.pt"))
    assert torch.equal(critic.support.v_min, support.v_min)
    assert torch.equal(critic.support.v_max, support.v_max)
    data = _data(discrete=algo == "dqn", seed=11)
    trained = loss.value_network if algo == "dqn" else loss.qvalue_network
    params = loss.value_network_params if algo == "dqn" else loss.qvalue_network_params[member]
    with torch.no_grad(), params.to_module(trained):
        expected = trained(data.clone())[value_key]
    torch.testing.assert_close(critic(data.clone())[value_key], expected, rtol=0, atol=0)


def test_loading_a_critic_without_its_support_is_reported():
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    critic = _critic(support)
    state = {k: v for k, v in critic.state_dict().items() if ".support." not in k}
    assert any(".support." in k for k in critic.state_dict())
    with pytest.raises(RuntimeError, match=r"Missing key\(s\).*support\.num_updates"):
        _critic(AdaptiveSupport(-1.0, 1.0, BINS)).load_state_dict(state)
    other = _critic(FixedSupport(-1.0, 1.0, BINS))
    with pytest.raises(RuntimeError, match="Unexpected key"):
        other.load_state_dict(critic.state_dict())


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_the_support_stays_out_of_the_loss_parameters(algo):
    """The decoder saves its support, but TorchRL's functional parameters (online, target, one
    per ensemble member) must still not contain it."""
    loss = LOSSES[algo](AdaptiveSupport(-1.0, 1.0, BINS))
    for name in ("qvalue_network_params", "target_qvalue_network_params"):
        keys = [".".join(k) for k in getattr(loss, name).keys(True, True)]
        assert not any("support" in k or "num_updates" in k for k in keys), name
    support_keys = [k for k in loss.state_dict() if "num_updates" in k]
    assert support_keys == ["support.num_updates"]


def test_critic_state_dict_names_a_wrong_member():
    loss = LOSSES["td3"](FixedSupport(-1.0, 1.0, BINS))
    with pytest.raises(IndexError, match="member"):
        loss.critic_state_dict(2)
    with pytest.raises(IndexError, match="member must be 0"):
        LOSSES["dqn"](FixedSupport(-1.0, 1.0, BINS)).critic_state_dict(1)


def test_a_critic_module_state_dict_includes_the_support():
    support = FixedSupport(-2.0, 3.0, BINS)
    critic = CategoricalQValueCritic(MLP(in_features=OBS + ACT, out_features=BINS), support)
    state = critic.state_dict()
    lower = [v for k, v in state.items() if k.endswith("support.lower")]
    assert len(lower) == 1 and lower[0].item() == -2.0
