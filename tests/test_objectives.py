"""The losses against TorchRL's conventions, in the style of TorchRL's test/objectives."""

from __future__ import annotations

import copy

import pytest
import torch
from nets import (
    categorical_critic,
    dqn_actor,
    mlp,
    plain_critic,
    sac_actor,
    td3_actor,
    transitions,
)
from torchrl.data import LazyTensorStorage, OneHot, TensorDictPrioritizedReplayBuffer
from torchrl.objectives import HardUpdate, SoftUpdate, ValueEstimators

from torchrl_ahl import (
    DIAGNOSTIC_KEYS,
    AdaptiveSupport,
    AHLGaussianDQNLoss,
    AHLGaussianSACLoss,
    AHLGaussianTD3Loss,
    CategoricalQValueActor,
    DySELSupport,
    FixedSupport,
    RewardRangeSupport,
    SupportDecoder,
)

B, OBS, ACT, N_ACTIONS, BINS = 16, 5, 3, 4, 21


def _data(batch=B, discrete=False, reward_scale=1.0, seed=0):
    gen = torch.Generator().manual_seed(seed)
    if discrete:
        action = OneHot(N_ACTIONS).rand((batch,))
    else:
        action = torch.rand(batch, ACT, generator=gen) * 2 - 1
    return transitions(action, OBS, gen, reward_scale=reward_scale)


def _dqn(support, **kwargs):
    torch.manual_seed(0)
    actor, spec = dqn_actor(support, OBS, N_ACTIONS)
    return AHLGaussianDQNLoss(actor, support=support, action_space=spec, **kwargs)


def _critic(support, out_features=None, logits_key="state_action_value_logits"):
    return categorical_critic(support, OBS, ACT, out_features=out_features, logits_key=logits_key)


def _sac(support, **kwargs):
    torch.manual_seed(0)
    actor, spec = sac_actor(OBS, ACT)
    kwargs.setdefault("critic", _critic(support))
    critic = kwargs.pop("critic")
    return AHLGaussianSACLoss(actor, critic, support=support, action_spec=spec, **kwargs)


def _td3(support, **kwargs):
    torch.manual_seed(0)
    actor, spec = td3_actor(OBS, ACT)
    kwargs.setdefault("critic", _critic(support))
    critic = kwargs.pop("critic")
    return AHLGaussianTD3Loss(actor, critic, support=support, action_spec=spec, **kwargs)


LOSSES = {"dqn": _dqn, "sac": _sac, "td3": _td3}
CRITIC_LOSS = {"dqn": "loss", "sac": "loss_qvalue", "td3": "loss_qvalue"}
CRITIC_PARAMS = {
    "dqn": "value_network_params",
    "sac": "qvalue_network_params",
    "td3": "qvalue_network_params",
}


def _call(loss, data, seed=0):
    torch.manual_seed(seed)
    return loss(data.clone())


def _grads(params):
    return [p.grad for p in params.values(True, True) if isinstance(p, torch.Tensor)]


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_output_has_losses_and_diagnostics(algo):
    loss = LOSSES[algo](FixedSupport(-5.0, 5.0, BINS))
    out = _call(loss, _data(discrete=algo == "dqn"))
    for key in DIAGNOSTIC_KEYS:
        assert key in out.keys(), key
        assert out[key].shape == () and not out[key].requires_grad
    assert out["v_min"].item() == -5.0 and out["v_max"].item() == 5.0
    assert out[CRITIC_LOSS[algo]].requires_grad and torch.isfinite(out[CRITIC_LOSS[algo]])


class RecordingSupport(FixedSupport):
    """A fixed support that remembers the targets (and rewards) its loss handed it."""

    uses_rewards = True

    def _update(self, target, reward, accept, logits=None):
        self.__dict__["seen"] = (target.clone(), None if reward is None else reward.clone())


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_diagnostics_match_the_support_on_the_targets(algo):
    support = RecordingSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    data = _data(discrete=algo == "dqn", reward_scale=3.0)
    out = _call(loss, data)
    target, reward = support.seen
    torch.testing.assert_close(reward, data["next", "reward"])
    assert target.shape == (B,)
    if algo == "td3":
        torch.testing.assert_close(out["target_value"], target)
    diag = support.diagnostics(target)
    torch.testing.assert_close(out["out_of_range_fraction"], diag["out_of_range"].mean())
    torch.testing.assert_close(out["truncated_mass"], diag["truncated_mass"].mean())
    torch.testing.assert_close(out["projection_error"], diag["projection_error"].mean())
    assert 0 < out["out_of_range_fraction"] < 1  # rewards of scale 3 on [-1, 1]
    torch.testing.assert_close(out["target_min"], target.min())
    torch.testing.assert_close(out["target_max"], target.max())


@pytest.mark.parametrize("reduction", ["mean", "none"])
@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_a_kept_output_keeps_the_interval_of_its_own_update(algo, reduction):
    # an output stored aside (to log later, or stacked over updates) must not follow the
    # support as it moves on: every diagnostic is a copy, not a view of the strategy's state
    support = AdaptiveSupport(-1.0, 1.0, BINS, lr=0.5)  # targets of scale 30 widen it each step
    loss = LOSSES[algo](support, reduction=reduction)
    data = _data(discrete=algo == "dqn", reward_scale=30.0)
    out = _call(loss, data)
    kept = {key: out[key].clone() for key in DIAGNOSTIC_KEYS}
    assert torch.equal(out["v_max"].reshape(-1)[0], support.upper)
    for seed in range(1, 4):
        _call(loss, data, seed=seed)
    assert support.upper > kept["v_max"].reshape(-1)[0]  # the support did move on
    for key in DIAGNOSTIC_KEYS:
        assert torch.equal(out[key], kept[key]), key
    for bound in (support.v_min, support.v_max):  # the properties are copies too
        before = bound.clone()
        _call(loss, data, seed=9)
        assert torch.equal(bound, before)


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_set_keys_and_unknown_keys(algo):
    support = FixedSupport(-5.0, 5.0, BINS)
    if algo == "dqn":
        loss = LOSSES[algo](support)
        assert loss.tensor_keys.action_value_logits == "action_value_logits"
    else:
        loss = LOSSES[algo](support, critic=_critic(support, logits_key="my_logits"))
        loss.set_keys(state_action_value_logits="my_logits")
        assert loss.tensor_keys.state_action_value_logits == "my_logits"
        out = _call(loss, _data())
        assert torch.isfinite(out["loss_qvalue"])
    with pytest.raises(ValueError, match="state_action_value|action_value"):
        loss.set_keys(not_a_key="x")


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_tensordict_free_call_matches(algo):
    loss = LOSSES[algo](FixedSupport(-5.0, 5.0, BINS))
    data = _data(discrete=algo == "dqn")
    expected = _call(loss, data)
    kwargs = {}
    for key in loss.in_keys:
        name = "_".join(key) if isinstance(key, tuple) else key
        kwargs[name] = data.get(key)
    torch.manual_seed(0)
    values = loss(**kwargs)
    values = values if isinstance(values, tuple) else (values,)
    out_keys = loss.out_keys
    assert len(values) == len(out_keys)
    for key, value in zip(out_keys, values, strict=True):
        torch.testing.assert_close(value, expected[key], msg=key)


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_reductions(algo):
    support = FixedSupport(-5.0, 5.0, BINS)
    data = _data(discrete=algo == "dqn")
    key = CRITIC_LOSS[algo]
    kwargs = {"scalar_output_mode": "exclude"} if algo == "sac" else {}
    per_sample = _call(LOSSES[algo](support, reduction="none", **kwargs), data)
    assert per_sample[key].shape == (B,)
    assert per_sample["projection_error"].shape == (B,) and per_sample["v_max"].shape == (B,)
    mean = _call(LOSSES[algo](support, reduction="mean"), data)
    total = _call(LOSSES[algo](support, reduction="sum"), data)
    torch.testing.assert_close(mean[key], per_sample[key].mean())
    torch.testing.assert_close(total[key], per_sample[key].sum())


@pytest.mark.parametrize("moving", [False, True])
def test_dqn_cross_entropy_is_against_the_encoded_target(moving):
    """The critic loss is -sum p(y) log softmax(logits), y the TD target, recomputed from the
    networks directly. (For SAC and TD3 the targets are TorchRL's; the diagnostics test checks
    they reach the support.) With a support that moves in the forward (``moving``: AHL with a
    large step, targets far outside), the target is encoded on the updated interval, the one
    the support holds after the forward, not on the one it started from."""
    support = AdaptiveSupport(-1.0, 1.0, BINS, lr=0.5) if moving else FixedSupport(-2.0, 2.0, BINS)
    start = AdaptiveSupport(-1.0, 1.0, BINS) if moving else None
    loss = _dqn(support, reduction="none", delay_value=True)
    data = _data(discrete=True, reward_scale=1.5 if moving else 1.0)
    pre = copy.deepcopy(support.state_dict())
    out = _call(loss, data)
    post = copy.deepcopy(support.state_dict())
    support.load_state_dict(pre)  # the target was decoded on the interval before the update
    with torch.no_grad():
        with loss.target_value_network_params.to_module(loss.value_network):
            nxt = loss.value_network(data["next"].clone())
        target = data["next", "reward"].squeeze(-1) + 0.99 * nxt["chosen_action_value"].squeeze(-1)
        with loss.value_network_params.to_module(loss.value_network):
            cur = loss.value_network(data.clone())
        logits = (cur["action_value_logits"] * data["action"].unsqueeze(-1)).sum(-2)
        support.load_state_dict(post)  # and encoded on the one after it
        expected = -(support.encode(target) * torch.log_softmax(logits, -1)).sum(-1)
    torch.testing.assert_close(out["loss"], expected)
    if moving:  # the step was large: the initial interval's encoding is measurably another
        assert support.v_max > 1.1
        before = -(start.encode(target) * torch.log_softmax(logits, -1)).sum(-1)
        assert not torch.allclose(out["loss"], before, rtol=1e-2)


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_priorities_and_priority_weights(algo):
    support = FixedSupport(-5.0, 5.0, BINS)
    extra = {"scalar_output_mode": "exclude"} if algo == "sac" else {}
    loss = LOSSES[algo](support, reduction="none", use_prioritized_weights=False, **extra)
    weighted = LOSSES[algo](support)
    rb = TensorDictPrioritizedReplayBuffer(
        alpha=0.7,
        beta=0.5,
        storage=LazyTensorStorage(64),
        batch_size=B,
        priority_key="td_error",
    )
    rb.extend(_data(batch=64, discrete=algo == "dqn"))
    sample = rb.sample()
    assert "priority_weight" in sample.keys()
    sample["priority_weight"] = torch.rand(B) + 0.5
    torch.manual_seed(0)
    out = weighted(sample)
    assert sample["td_error"].shape[0] == B and (sample["td_error"] >= 0).all()
    rb.update_tensordict_priority(sample)
    per_sample = _call(loss, sample)[CRITIC_LOSS[algo]]
    weight = sample["priority_weight"]
    # TorchRL's importance-weighted mean: sum(w * l) / sum(w)
    torch.testing.assert_close(out[CRITIC_LOSS[algo]], (per_sample * weight).sum() / weight.sum())


def _params_with_grad(params):
    return [p for p in params.values(True, True) if p.grad is not None and p.grad.abs().sum() > 0]


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_gradients_reach_only_the_right_parameters(algo):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    # the interval as leaves that would receive a gradient if any loss term reached them
    support.lower.requires_grad_(True)
    support.upper.requires_grad_(True)
    out = _call(loss, _data(discrete=algo == "dqn", reward_scale=10.0))
    critic = getattr(loss, CRITIC_PARAMS[algo])
    target = getattr(loss, f"target_{CRITIC_PARAMS[algo]}")
    out[CRITIC_LOSS[algo]].backward(retain_graph=True)
    assert len(_params_with_grad(critic)) == len(list(critic.values(True, True)))
    assert not _params_with_grad(target)
    assert support.lower.grad is None and support.upper.grad is None
    if algo == "dqn":
        return
    assert not _params_with_grad(loss.actor_network_params)
    loss.zero_grad()
    out["loss_actor"].backward()
    assert _params_with_grad(loss.actor_network_params)
    assert not _params_with_grad(critic) and not _params_with_grad(target)
    assert support.lower.grad is None and support.upper.grad is None


@pytest.mark.parametrize("algo", sorted(LOSSES))
@pytest.mark.parametrize("updater", ["soft", "hard"])
def test_target_updaters_move_targets_only_when_stepped(algo, updater):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    up = (
        SoftUpdate(loss, tau=0.5)
        if updater == "soft"
        else HardUpdate(loss, value_network_update_interval=1)
    )
    critic = getattr(loss, CRITIC_PARAMS[algo])
    target = getattr(loss, f"target_{CRITIC_PARAMS[algo]}")
    before = target.clone()
    optim = torch.optim.SGD(loss.parameters(), lr=0.1)
    out = _call(loss, _data(discrete=algo == "dqn", reward_scale=10.0))
    out[CRITIC_LOSS[algo]].backward()
    optim.step()
    assert (target == before).all()
    assert not (critic.detach() == before).all()
    support_state = copy.deepcopy(support.state_dict())
    up.step()
    assert not (target == before).all()
    if updater == "hard":
        assert (target == critic.detach()).all()
    for k, v in support.state_dict().items():
        assert torch.equal(v, support_state[k])


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_support_is_held_once(algo):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    _call(loss, _data(discrete=algo == "dqn"))
    assert loss.support is support
    critic = loss.value_network if algo == "dqn" else loss.qvalue_network
    decoders = [m for m in critic.modules() if isinstance(m, SupportDecoder)]
    assert decoders and all(d.support is support for d in decoders)
    keys = [k for k in loss.state_dict() if k.endswith(("lower", "upper"))]
    assert keys == ["support.lower", "support.upper"]
    assert all(
        "support" not in ".".join(k)
        for k in getattr(loss, f"target_{CRITIC_PARAMS[algo]}").keys(True, True)
    )
    assert not [name for name, _ in loss.named_parameters() if "support" in name]


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_adaptive_support_is_updated_once_per_forward_and_expands(algo):
    support = AdaptiveSupport(-1.0, 1.0, BINS, lr=0.05)
    loss = LOSSES[algo](support)
    data = _data(discrete=algo == "dqn", reward_scale=100.0)
    for i in range(5):
        out = _call(loss, data, seed=i)
    assert support.num_updates.item() == 5
    assert support.v_max.item() > 1.2
    assert out["v_max"].item() == pytest.approx(support.v_max.item())
    loss.eval()
    _call(loss, data)
    assert support.num_updates.item() == 5


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_state_dict_round_trip(algo):
    support = AdaptiveSupport(-1.0, 1.0, BINS, lr=0.05)
    loss = LOSSES[algo](support)
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    for i in range(3):
        out = _call(loss, _data(discrete=algo == "dqn", reward_scale=50.0, seed=i))
        out[CRITIC_LOSS[algo]].backward()
        optim.step()
        optim.zero_grad()
    state = loss.state_dict()
    fresh = LOSSES[algo](AdaptiveSupport(-1.0, 1.0, BINS, lr=0.05))
    fresh.load_state_dict(state)
    for key, value in fresh.state_dict().items():
        assert torch.equal(value, state[key]), key
    data = _data(discrete=algo == "dqn", seed=9)
    a, b = _call(loss, data), _call(fresh, data)
    torch.testing.assert_close(a[CRITIC_LOSS[algo]], b[CRITIC_LOSS[algo]], rtol=0, atol=0)


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_wrong_number_of_bins_names_both_sizes(algo):
    support = FixedSupport(-1.0, 1.0, BINS)
    if algo == "dqn":
        net = mlp(OBS, N_ACTIONS * (BINS - 1), hidden=8)
        actor = CategoricalQValueActor(net, support, OneHot(N_ACTIONS))
        with pytest.raises(
            ValueError, match=rf"{N_ACTIONS * (BINS - 1)} features.*{N_ACTIONS} \* {BINS}"
        ):
            loss = AHLGaussianDQNLoss(actor, action_space="one-hot")
            _call(loss, _data(discrete=True))
        return
    loss = LOSSES[algo](support, critic=_critic(support, out_features=BINS + 4))
    with pytest.raises(ValueError, match=rf"outputs {BINS + 4} logits.*num_bins={BINS}"):
        _call(loss, _data())


def test_mismatched_support_is_rejected():
    critic_support, loss_support = FixedSupport(-1.0, 1.0, BINS), FixedSupport(-1.0, 1.0, BINS)
    with pytest.raises(ValueError, match="different support"):
        _sac(loss_support, critic=_critic(critic_support))
    plain = plain_critic(OBS, ACT, hidden=8)
    actor, spec = td3_actor(OBS, ACT, hidden=8)
    with pytest.raises(ValueError, match="needs a support"):
        AHLGaussianTD3Loss(actor, plain, action_spec=spec)


@pytest.mark.parametrize(
    "value_type", [ValueEstimators.TD0, ValueEstimators.TD1, ValueEstimators.TDLambda]
)
def test_every_value_estimator_feeds_the_support(value_type):
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = _dqn(support)
    loss.make_value_estimator(value_type, gamma=0.9)
    _call(loss, _data(discrete=True).unsqueeze(0))  # TD(1) and TD(lambda) need a time dim
    assert support.num_updates.item() == 1


def test_n_step_targets_use_steps_to_next_obs():
    """MultiStep writes the discounted n-step reward and steps_to_next_obs; the target must be
    r + gamma^n V(s_{t+n}), checked against the formula."""
    support = RewardRangeSupport(-1.0, 1.0, BINS, gamma=0.9)
    loss = _dqn(support)
    loss.make_value_estimator(gamma=0.9)
    data = _data(discrete=True)
    data["steps_to_next_obs"] = torch.full((B, 1), 3)
    with torch.no_grad():
        with loss.target_value_network_params.to_module(loss.value_network):
            nxt = loss.value_network(data["next"].clone())["chosen_action_value"]
    target = loss.value_estimator.value_estimate(
        data.clone(), target_params=loss.target_value_network_params
    )
    torch.testing.assert_close(target, data["next", "reward"] + 0.9**3 * nxt)
    assert support.reward_max.item() == 0.0  # the estimator alone moves nothing
    # the loss hands the rewards to the support with the targets, each n-step reward as its
    # per-step equivalent R (1 - gamma) / (1 - gamma^n), so that r / (1 - gamma) bounds them
    _call(loss, data)
    r = data["next", "reward"] * (1 - 0.9) / (1 - 0.9**3)
    assert support.reward_max.item() == pytest.approx(max(r.max().item(), 0.0))


@pytest.mark.parametrize("name", ["reward_range", "reward_norm"])
def test_reward_heuristics_bound_n_step_values_by_the_per_step_reward(name):
    # a reward of 1 at every step, 3-step returns: R = 1 + g + g^2 and every value is at most
    # 1 / (1 - g) = 100; R / (1 - g) would have put the interval's end at 297
    from torchrl_ahl import NormalisedRewardSupport

    gamma = 0.99
    make = RewardRangeSupport if name == "reward_range" else NormalisedRewardSupport
    support = make(-1.0, 1.0, BINS, gamma=gamma)
    loss = _dqn(support)
    loss.make_value_estimator(gamma=gamma)
    data = _data(discrete=True)
    data["next", "reward"] = torch.full((B, 1), 1 + gamma + gamma**2)
    data["steps_to_next_obs"] = torch.full((B, 1), 3)
    _call(loss, data)
    assert support.v_max.item() == pytest.approx(1 / (1 - gamma), rel=1e-4)


def test_double_dqn_uses_online_argmax_and_target_values():
    support = FixedSupport(-3.0, 3.0, BINS)
    loss = _dqn(support, double_dqn=True, reduction="none")
    # make target and online networks differ
    with torch.no_grad():
        for p in loss.target_value_network_params.values(True, True):
            p.add_(torch.randn_like(p) * 0.5)
    data = _data(discrete=True)
    out = _call(loss, data)
    with torch.no_grad():
        with loss.value_network_params.to_module(loss.value_network):
            greedy = loss.value_network(data["next"].clone())["action"]
        with loss.target_value_network_params.to_module(loss.value_network):
            values = loss.value_network(data["next"].clone())["action_value"]
        target = data["next", "reward"].squeeze(-1) + 0.99 * (values * greedy).sum(-1)
        with loss.value_network_params.to_module(loss.value_network):
            cur = loss.value_network(data.clone())
        logits = (cur["action_value_logits"] * data["action"].unsqueeze(-1)).sum(-2)
        expected = -(support.encode(target) * torch.log_softmax(logits, -1)).sum(-1)
    torch.testing.assert_close(out["loss"], expected)


ENSEMBLE_CALL = {"sac": "_vmap_qnetworkN0", "td3": "_vmap_qvalue_network00"}


def _ensemble_calls(loss, algo):
    """Our loss's vmapped ensemble call and TorchRL's vmapped call of the whole critic, on the
    same data, with whether each call's decoder got batched (per-member) logits."""
    from torchrl.objectives.utils import _vmap_func

    critic, params = loss.qvalue_network, loss.qvalue_network_params
    data = _data().select(*critic.in_keys)
    in_dims = (None, 0) if algo == "sac" else (0, 0)
    if algo == "td3":
        data = data.expand(loss.num_qvalue_nets, *data.batch_size)
    torchrl_call = _vmap_func(
        critic, in_dims, randomness=loss.vmap_randomness, pseudo_vmap=loss.deactivate_vmap
    )
    decoder = critic.module[1].module
    batched, original = [], type(decoder).forward

    def recording(self, logits):
        batched.append(torch._C._functorch.is_batchedtensor(logits))
        return original(self, logits)

    type(decoder).forward = recording
    try:
        ours = getattr(loss, ENSEMBLE_CALL[algo])(data.clone(), params)
        ours_batched = list(batched)
        torchrl = torchrl_call(data.clone(), params)
    finally:
        type(decoder).forward = original
    return ours, torchrl, ours_batched


@pytest.mark.parametrize("variant", ["default", "randomness_reset", "deactivate_vmap"])
@pytest.mark.parametrize("algo", sorted(ENSEMBLE_CALL))
def test_ensemble_logits_are_decoded_outside_vmap_to_the_same_entries(algo, variant):
    """SAC and TD3 call their critic ensemble through a vmapped function; with a
    CategoricalQValueCritic only the network runs under vmap and the stacked logits are decoded
    after it. The entries must be those of TorchRL's own vmapped call of the whole critic:
    bitwise under vmap, to rounding with TorchRL's loop instead of vmap (``deactivate_vmap``,
    where TorchRL decodes each member's logits on its own)."""
    kwargs = {"deactivate_vmap": True} if variant == "deactivate_vmap" else {}
    loss = LOSSES[algo](FixedSupport(-3.0, 3.0, BINS), **kwargs)
    if variant == "randomness_reset":  # TorchRL rebuilds its vmapped calls (_make_vmap)
        loss.set_vmap_randomness("different")
    ours, torchrl, ours_batched = _ensemble_calls(loss, algo)
    assert ours_batched == [False]  # one decoder call, on the plain stacked logits
    tol = {} if variant == "deactivate_vmap" else {"rtol": 0, "atol": 0}
    for key in ("state_action_value_logits", "state_action_value"):
        assert ours[key].shape[0] == loss.num_qvalue_nets
        torch.testing.assert_close(ours[key], torchrl[key], **tol)


@pytest.mark.parametrize("change", ["inplace_false", "forward_hook", "partial_tolerant"])
def test_a_critic_whose_call_is_not_its_two_halves_is_called_whole_under_vmap(change):
    loss = _sac(FixedSupport(-3.0, 3.0, BINS))
    critic = loss.qvalue_network
    seen = []
    if change == "inplace_false":
        critic.inplace = False
    elif change == "forward_hook":
        critic.register_forward_hook(lambda module, args, out: seen.append(out))
    else:
        critic.partial_tolerant = True
    ours, torchrl, ours_batched = _ensemble_calls(loss, "sac")
    assert ours_batched == [True]  # TorchRL's call: the decoder ran per member, under vmap
    assert len(seen) == (2 if change == "forward_hook" else 0)  # in our call and TorchRL's
    for key in ("state_action_value_logits", "state_action_value"):
        torch.testing.assert_close(ours[key], torchrl[key], rtol=0, atol=0)


def test_a_critic_of_another_class_keeps_torchrls_vmapped_call():
    support = FixedSupport(-3.0, 3.0, BINS)
    net = mlp(OBS + ACT, BINS, 16)
    from tensordict.nn import TensorDictModule, TensorDictSequential

    critic = TensorDictSequential(
        TensorDictModule(net, ["observation", "action"], ["state_action_value_logits"]),
        TensorDictModule(
            SupportDecoder(support, keepdim=True),
            ["state_action_value_logits"],
            ["state_action_value"],
        ),
    )
    loss = _sac(support, critic=critic)
    assert loss._decoded_after_vmap(loss._vmap_qnetworkN0, (None, 0)) is loss._vmap_qnetworkN0
    out = _call(loss, _data())
    assert torch.isfinite(out["loss_qvalue"])


@pytest.mark.parametrize("kind", ["critic", "dqn_actor"])
def test_moving_a_critic_moves_its_support(kind):
    # the support is held by reference, not registered, yet .to() / .double() of the critic
    # alone (as TorchRL's examples move their networks before building the loss) must carry it
    # along as it would a buffer; "meta" stands in for a GPU (the same device-mismatch path)
    support = FixedSupport(-5.0, 5.0, BINS)
    if kind == "critic":
        net = _critic(support)
        data = _data()
    else:
        net, _ = dqn_actor(support, OBS, N_ACTIONS)
        data = _data(discrete=True)
    expected = net(data.clone())
    value_key = "state_action_value" if kind == "critic" else "action_value"
    net.double()
    assert support.lower.dtype == support.centres.dtype == torch.float64
    doubled = net(data.clone().apply(lambda x: x.double() if x.is_floating_point() else x))
    assert doubled[value_key].dtype == torch.float64
    torch.testing.assert_close(doubled[value_key].float(), expected[value_key])
    net.to("meta")
    assert support.lower.device.type == "meta" and support.centres.device.type == "meta"
    out = net(data.clone().to("meta").apply(lambda x: x.double() if x.is_floating_point() else x))
    assert out[value_key].device.type == "meta"


def _masked(data, key, valid, garbage):
    # the same batch with a validity mask under ``key``; where it is False the rewards are
    # replaced by ``garbage`` (a mask hides positions whose content must not matter)
    data = data.clone()
    reward = data["next", "reward"]
    data["next", "reward"] = torch.where(valid.unsqueeze(-1), reward, garbage)
    data.set(key, valid.unsqueeze(-1) if key == ("collector", "mask") else valid)
    return data


@pytest.mark.parametrize("key", [("collector", "mask"), "shifted_valid"])
@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_the_loss_mask_hides_positions_from_the_support_and_the_diagnostics(algo, key):
    # TorchRL's _reduce_loss drops the positions its loss mask marks invalid; the support
    # update and the diagnostics must ignore them as well: whatever they hold (here rewards
    # of 1e4, or NaN), the support's state and every diagnostic are those of the valid rows
    from torchrl_ahl import TwoSidedAdaptiveSupport

    valid = torch.arange(B) % 3 != 0
    data = _data(discrete=algo == "dqn", reward_scale=2.0)
    outs, states = [], []
    for garbage in (0.0, 1e4, float("nan")):
        support = TwoSidedAdaptiveSupport(-1.0, 1.0, BINS)
        loss = LOSSES[algo](support)
        outs.append(_call(loss, _masked(data, key, valid, garbage)))
        states.append(support.state_dict())
    for out, state in zip(outs[1:], states[1:], strict=True):
        for name, value in states[0].items():
            assert torch.equal(state[name], value), name
        assert state["num_skipped_updates"] == 0
        for name in (*DIAGNOSTIC_KEYS, "target_min", "target_max"):
            assert torch.equal(out[name], outs[0][name]), name
    # the support saw exactly the valid rows' targets, and the diagnostics are theirs
    full = RecordingSupport(-1.0, 1.0, BINS)
    _call(LOSSES[algo](full), data)
    seen = RecordingSupport(-1.0, 1.0, BINS)
    out = _call(LOSSES[algo](seen), _masked(data, key, valid, float("nan")))
    torch.testing.assert_close(seen.seen[0], full.seen[0][valid])
    diag = seen.diagnostics(seen.seen[0])
    torch.testing.assert_close(out["projection_error"], diag["projection_error"].mean())
    torch.testing.assert_close(out["out_of_range_fraction"], diag["out_of_range"].mean())
    torch.testing.assert_close(out["target_max"], full.seen[0][valid].max())
    assert out["nonfinite_target_fraction"] == 0
    # a NaN reward in one valid row: 1 of the 10 valid targets (not of the 16 rows) is not finite
    one_nan = _masked(data, key, valid, 0.0)
    one_nan["next", "reward"][1] = float("nan")
    out = _call(LOSSES[algo](FixedSupport(-1.0, 1.0, BINS)), one_nan)
    torch.testing.assert_close(out["nonfinite_target_fraction"], torch.tensor(1 / 10))


class LogitsRecordingSupport(FixedSupport):
    """A fixed support that reads the critic's logits, as DySEL does, and remembers them."""

    uses_logits = True

    def _update(self, target, reward, accept, logits=None):
        self.__dict__["logits"] = logits.clone()


def _member_logits(loss, data):
    critic, params = loss.qvalue_network, loss.qvalue_network_params
    members = []
    for i in range(params.shape[0]):
        with torch.no_grad(), params[i].to_module(critic):
            members.append(critic(data.clone())["state_action_value_logits"])
    return members


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_the_support_reads_the_ensembles_mean_log_probabilities(algo):
    # the ensemble's logits are (critics, batch, bins); a support that reads logits gets the
    # members' mean log-probabilities, each member computed here with its own parameters
    support = LogitsRecordingSupport(-5.0, 5.0, BINS)
    loss = LOSSES[algo](support)
    data = _data()
    _call(loss, data)
    members = _member_logits(loss, data)
    assert not torch.allclose(members[0], members[1])
    expected = (members[0].log_softmax(-1) + members[1].log_softmax(-1)) / 2
    torch.testing.assert_close(support.logits, expected)


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_dysels_critic_term_is_the_mean_of_the_members_terms(algo):
    """DySEL's critic gradient from what the loss hands it is the mean of the gradients it
    takes from each member's own logits (the critic term is linear in the log-probabilities,
    and blind to the per-row constant that the log-softmax of their mean adds)."""
    support = LogitsRecordingSupport(-5.0, 5.0, BINS)
    loss = LOSSES[algo](support)
    data = _data(reward_scale=3.0)
    _call(loss, data)
    members = _member_logits(loss, data)
    target = torch.randn(B) * 4.0
    dysel = DySELSupport(-5.0, 5.0, BINS)
    handed = dysel.support_grad(target, support.logits)[0][1]
    each = [dysel.support_grad(target, member)[0][1] for member in members]
    assert not torch.allclose(each[0], each[1])
    torch.testing.assert_close(handed, (each[0] + each[1]) / 2, rtol=1e-5, atol=1e-7)


def _keyed_loss(algo, support, logits_key):
    # a loss whose critic writes its logits under ``logits_key``, no set_keys called
    if algo == "dqn":
        torch.manual_seed(0)
        spec = OneHot(N_ACTIONS)
        actor = CategoricalQValueActor(
            mlp(OBS, N_ACTIONS * BINS), support, spec, logits_key=logits_key
        )
        return AHLGaussianDQNLoss(actor, action_space=spec)
    torch.manual_seed(1)
    return LOSSES[algo](support, critic=_critic(support, logits_key=logits_key))


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_the_critics_logits_key_is_read_without_set_keys(algo):
    # a critic of this package names its logits key: the loss reads it, and trains exactly as
    # the same loss pointed at the key by hand
    field = "action_value_logits" if algo == "dqn" else "state_action_value_logits"
    data = _data(discrete=algo == "dqn")
    adopted = _keyed_loss(algo, FixedSupport(-5.0, 5.0, BINS), "my_logits")
    assert getattr(adopted.tensor_keys, field) == "my_logits"
    by_hand = _keyed_loss(algo, FixedSupport(-5.0, 5.0, BINS), "my_logits")
    by_hand.set_keys(**{field: "my_logits"})
    out, expected = _call(adopted, data), _call(by_hand, data)
    torch.testing.assert_close(out[CRITIC_LOSS[algo]], expected[CRITIC_LOSS[algo]])


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_logits_under_another_key_name_both_keys_and_the_fix(algo):
    field = "action_value_logits" if algo == "dqn" else "state_action_value_logits"
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = _keyed_loss(algo, support, "my_logits")
    loss.set_keys(**{field: "elsewhere"})
    with pytest.raises(KeyError, match=rf"'elsewhere'.*set_keys\({field}='my_logits'\)"):
        _call(loss, _data(discrete=algo == "dqn", reward_scale=10.0))
    assert support.num_updates.item() == 0  # refused before the support moved


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_an_unknown_reduction_is_refused_at_construction(algo):
    from torchrl_ahl.baselines import MSEDQNLoss, MSESACLoss, MSETD3Loss

    with pytest.raises(ValueError, match=r"reduction='avg'.*'mean', 'sum', 'none'"):
        LOSSES[algo](FixedSupport(-5.0, 5.0, BINS), reduction="avg")
    mse = {"dqn": MSEDQNLoss, "sac": MSESACLoss, "td3": MSETD3Loss}[algo]
    if algo == "dqn":
        args = (dqn_actor(FixedSupport(-5.0, 5.0, BINS), OBS, N_ACTIONS)[0],)
    else:
        actor = (sac_actor if algo == "sac" else td3_actor)(OBS, ACT)[0]
        args = (actor, plain_critic(OBS, ACT))
    with pytest.raises(ValueError, match=r"MSE\w+Loss got reduction='avg'"):
        mse(*args, reduction="avg")


@pytest.mark.parametrize("algo", ["sac", "td3"])
@pytest.mark.parametrize("count", [0, -1, 1.5, True])
def test_a_critic_count_below_one_is_refused(algo, count):
    with pytest.raises(ValueError, match=rf"num_qvalue_nets={count!r}: it must be an integer"):
        LOSSES[algo](FixedSupport(-5.0, 5.0, BINS), num_qvalue_nets=count)
    # the MSE baselines too
    from torchrl_ahl.baselines import MSESACLoss, MSETD3Loss

    mse = {"sac": MSESACLoss, "td3": MSETD3Loss}[algo]
    actor = (sac_actor if algo == "sac" else td3_actor)(OBS, ACT)[0]
    with pytest.raises(ValueError, match=rf"num_qvalue_nets={count!r}: it must be an integer"):
        mse(actor, plain_critic(OBS, ACT), num_qvalue_nets=count)


def test_multi_discrete_action_spaces_are_refused():
    # the value of a multi-discrete action is a sum over its sub-actions, not one histogram
    from torchrl.data import Binary, MultiOneHot

    support = FixedSupport(-5.0, 5.0, BINS)
    actor, _ = dqn_actor(support, OBS, N_ACTIONS)
    with pytest.raises(ValueError, match=r"action_space='mult_one_hot'.*'one_hot', 'categorical'"):
        AHLGaussianDQNLoss(actor, action_space="mult_one_hot")
    for spec in (MultiOneHot([2, 3]), Binary(3)):
        with pytest.raises(ValueError, match=rf"{type(spec).__name__} spec.*OneHot or Categorical"):
            CategoricalQValueActor(mlp(OBS, 5 * BINS), support, spec)


def test_the_actor_never_picks_a_masked_action():
    from tensordict import TensorDict

    support = FixedSupport(-5.0, 5.0, BINS)
    torch.manual_seed(0)
    spec = OneHot(N_ACTIONS)
    actor = CategoricalQValueActor(
        mlp(OBS, N_ACTIONS * BINS), support, spec, action_mask_key="action_mask"
    )
    obs = torch.randn(64, OBS)
    unmasked = actor(
        TensorDict(
            observation=obs,
            action_mask=torch.ones(64, N_ACTIONS, dtype=torch.bool),
            batch_size=[64],
        )
    )
    greedy = unmasked["action_value"].argmax(-1)
    # forbid each row's greedy action: the choice is the best of the others
    mask = torch.ones(64, N_ACTIONS, dtype=torch.bool)
    mask[torch.arange(64), greedy] = False
    out = actor(TensorDict(observation=obs, action_mask=mask, batch_size=[64]))
    best_allowed = unmasked["action_value"].masked_fill(~mask, -float("inf")).argmax(-1)
    assert torch.equal(out["action"].argmax(-1), best_allowed)
    assert not (out["action"].bool() & ~mask).any()


@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_a_reward_support_refuses_another_discount_than_the_targets(algo):
    # RewardRangeSupport's interval is r / (1 - gamma): under targets discounted by 0.9 a
    # support built for 0.99 would put most bins above any reachable value
    data = _data(discrete=algo == "dqn")
    loss = LOSSES[algo](RewardRangeSupport(-1.0, 1.0, BINS, gamma=0.99))
    with pytest.raises(ValueError, match=r"gamma=0\.9 but its RewardRangeSupport.*gamma=0\.99"):
        loss.make_value_estimator(gamma=0.9)
    loss.make_value_estimator(gamma=0.99)  # the same discount: accepted
    assert torch.isfinite(_call(loss, data)[CRITIC_LOSS[algo]])
    # TorchRL's default estimator (gamma 0.99), built lazily on the first forward
    lazy = LOSSES[algo](RewardRangeSupport(-1.0, 1.0, BINS, gamma=0.9))
    with pytest.raises(ValueError, match=r"gamma=0\.99 but its RewardRangeSupport.*gamma=0\.9\b"):
        _call(lazy, data)
    # an estimator assigned directly (TorchRL's value_estimator setter) is checked too
    other = LOSSES[algo](RewardRangeSupport(-1.0, 1.0, BINS, gamma=0.99))
    estimator = copy.copy(loss.value_estimator)
    estimator.gamma = 0.9 if not isinstance(estimator.gamma, torch.Tensor) else torch.tensor(0.9)
    with pytest.raises(ValueError, match=r"gamma=0\.9 but its RewardRangeSupport.*gamma=0\.99"):
        other.value_estimator = estimator


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_a_list_of_critics_is_refused_naming_the_argument(algo):
    """TorchRL's SAC and TD3 take a list of critics; a categorical ensemble decodes once for all
    its members on one support, so these losses take one critic and say so (they failed with
    AttributeError: 'list' object has no attribute 'modules')."""
    support = AdaptiveSupport(-1.0, 1.0, BINS)
    loss = LOSSES[algo](support)
    critic = loss.qvalue_network
    cls = type(loss)
    with pytest.raises(TypeError, match="takes one critic module .* not a list of critics"):
        cls(loss.actor_network, [critic, critic], support=support)


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_the_cpu_path_of_a_finite_batch_computes_what_the_masked_path_does(
    algo, reduction, monkeypatch
):
    """Eagerly on the CPU a batch whose targets are all finite skips the masking of non-finite
    ones in the cross-entropy and the diagnostics (one host sync, 15 fewer operator calls); the
    masked path (what GPUs and ``torch.compile`` run, forced here) computes every output entry
    and every gradient of the same loss on the same batch: bitwise the same."""
    import torchrl_ahl.objectives as objectives

    outs, grads = [], []
    for host in (True, False):
        loss = LOSSES[algo](FixedSupport(-2.0, 2.0, BINS), reduction=reduction)
        with monkeypatch.context() as m:
            if not host:
                m.setattr(objectives, "_on_host", lambda x: False)
            out = _call(loss, _data(discrete=algo == "dqn", reward_scale=3.0))
        total = sum(out[k].sum() for k in out.keys() if k.startswith("loss"))
        total.backward()
        outs.append(out)
        grads.append([p.grad for p in loss.parameters() if p.grad is not None])
    assert set(outs[0].keys()) == set(outs[1].keys())
    for key in outs[1].keys():
        assert torch.equal(outs[0][key], outs[1][key]), key
        assert outs[0][key].dtype == outs[1][key].dtype, key
    assert 0 < outs[0]["out_of_range_fraction"].float().mean() < 1  # targets on both sides
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("host", [True, False])
@pytest.mark.parametrize("algo", sorted(LOSSES))
def test_a_two_dimensional_batch_reduces_to_the_flat_batchs_diagnostics(algo, host, monkeypatch):
    """A (4, 4) batch holds the same 16 transitions as a (16,) one: its diagnostics are the
    same scalars (they were averaged over the last dimension only, into 4 values, and the
    masked path divided those sums by all 16), on the CPU path and on the masked one."""
    import torchrl_ahl.objectives as objectives

    if not host:
        monkeypatch.setattr(objectives, "_on_host", lambda x: False)
    data = _data(discrete=algo == "dqn", reward_scale=3.0)
    flat = _call(LOSSES[algo](FixedSupport(-2.0, 2.0, BINS)), data)
    square = _call(LOSSES[algo](FixedSupport(-2.0, 2.0, BINS)), data.reshape(4, 4))
    for key in (*DIAGNOSTIC_KEYS, "target_min", "target_max"):
        assert square[key].shape == (), key
        torch.testing.assert_close(square[key], flat[key], rtol=1e-6, atol=1e-7, msg=key)
    assert 0 < flat["out_of_range_fraction"] < 1


def test_half_precision_logits_reach_the_support_as_float32_log_probabilities():
    """The ensemble's log-probabilities are taken in at least float32, as the support reads
    logits: averaged in bfloat16 they put DySEL's critic gradient about 6% off."""
    support = LogitsRecordingSupport(-5.0, 5.0, BINS)
    loss = LOSSES["sac"](support)
    logits = (torch.randn(2, B, BINS) * 3).to(torch.bfloat16)
    loss._ensemble_critic_loss(_data(), logits, torch.randn(B), None)
    assert support.logits.dtype == torch.float32
    expected = torch.log_softmax(logits.float(), -1).mean(0)
    assert torch.equal(support.logits, expected)
