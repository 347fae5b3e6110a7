"""The baselines (TorchRL's own MSE and C51 losses) and the diagnostics they report."""

from __future__ import annotations

import pytest
import torch
from nets import sac_actor
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, OneHot
from torchrl.modules import (
    MLP,
    Actor,
    DistributionalQValueActor,
    QValueActor,
)
from torchrl.objectives import DistributionalDQNLoss, DQNLoss, SACLoss, TD3Loss

from torchrl_ahl import DIAGNOSTIC_KEYS, TARGET_KEYS, baselines
from torchrl_ahl.baselines import C51DQNLoss, MSEDQNLoss, MSESACLoss, MSETD3Loss

B, OBS, ACT, N_ACTIONS, ATOMS = 16, 5, 3, 4, 51
GAMMA = 0.99


def _data(discrete: bool, reward: torch.Tensor | None = None, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    if discrete:
        action = torch.nn.functional.one_hot(
            torch.randint(N_ACTIONS, (B,), generator=gen), N_ACTIONS
        )
    else:
        action = torch.rand(B, ACT, generator=gen) * 2 - 1
    if reward is None:
        reward = torch.randn(B, 1, generator=gen) * 3
    return TensorDict(
        {
            "observation": torch.randn(B, OBS, generator=gen),
            "action": action,
            "next": {
                "observation": torch.randn(B, OBS, generator=gen),
                "reward": reward,
                "done": torch.zeros(B, 1, dtype=torch.bool),
                "terminated": torch.arange(B).reshape(B, 1) % 4 == 0,
            },
        },
        [B],
    )


# -- MSE ------------------------------------------------------------------------------------------


def _dqn_actor():
    torch.manual_seed(0)
    return QValueActor(
        MLP(in_features=OBS, out_features=N_ACTIONS, num_cells=[16]), spec=OneHot(N_ACTIONS)
    )


def test_mse_dqn_is_dqnloss_plus_the_hand_computed_target_range():
    ours = MSEDQNLoss(_dqn_actor(), action_space="one_hot", delay_value=True)
    theirs = DQNLoss(_dqn_actor(), action_space="one_hot", delay_value=True, loss_function="l2")
    ours.make_value_estimator(gamma=GAMMA)
    theirs.make_value_estimator(gamma=GAMMA)
    data = _data(discrete=True)
    out, ref = ours(data.clone()), theirs(data.clone())
    torch.testing.assert_close(out["loss"], ref["loss"])
    # r + gamma (1 - terminated) max_a Q_target(s', a), by hand
    with ours.target_value_network_params.to_module(ours.value_network):
        next_q = ours.value_network(data["next"].clone())["action_value"].max(-1).values
    not_terminal = (~data["next", "terminated"].squeeze(-1)).float()
    target = data["next", "reward"].squeeze(-1) + GAMMA * not_terminal * next_q
    torch.testing.assert_close(out["target_min"], target.min())
    torch.testing.assert_close(out["target_max"], target.max())
    assert not out["target_max"].requires_grad


def _sac_parts():
    torch.manual_seed(0)
    actor, spec = sac_actor(OBS, ACT)
    critic = TensorDictModule(
        MLP(in_features=OBS + ACT, out_features=1, num_cells=[16]),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )
    return actor, critic, spec


def test_mse_sac_is_sacloss_plus_the_range_of_its_own_targets(monkeypatch):
    seen = []
    compute = SACLoss._compute_target_v2

    def spy(self, tensordict):
        target = compute(self, tensordict)
        seen.append(target.detach().clone())
        return target

    monkeypatch.setattr(SACLoss, "_compute_target_v2", spy)
    actor, critic, spec = _sac_parts()
    ours = MSESACLoss(actor, critic, action_spec=spec)
    actor, critic, spec = _sac_parts()
    theirs = SACLoss(actor, critic, action_spec=spec, loss_function="l2")
    data = _data(discrete=False)
    torch.manual_seed(1)
    out = ours(data.clone())
    torch.manual_seed(1)
    ref = theirs(data.clone())
    for key in ref.keys():
        torch.testing.assert_close(out[key], ref[key])
    assert len(seen) == 2
    torch.testing.assert_close(seen[0], seen[1])
    torch.testing.assert_close(out["target_min"], seen[0].min())
    torch.testing.assert_close(out["target_max"], seen[0].max())


def _mse_td3():
    torch.manual_seed(0)
    spec = Bounded(-1.0, 1.0, (ACT,))
    actor = Actor(MLP(in_features=OBS, out_features=ACT, num_cells=[16]), spec=spec)
    critic = TensorDictModule(
        MLP(in_features=OBS + ACT, out_features=1, num_cells=[16]),
        in_keys=["observation", "action"],
        out_keys=["state_action_value"],
    )
    return MSETD3Loss(actor, critic, action_spec=spec)


def test_mse_td3_reports_the_range_of_tds_target_value():
    """The range of the targets TD3's value estimator returned in that forward, read by a spy
    on the estimator (comparing with the loss's own ``target_value`` output, which the range is
    computed from, could not fail)."""
    loss = _mse_td3()
    assert isinstance(loss, TD3Loss)
    seen = []
    estimate = loss.value_estimator.value_estimate

    def spy(*args, **kwargs):
        target = estimate(*args, **kwargs)
        seen.append(target.detach().clone())
        return target

    loss.value_estimator.value_estimate = spy
    out = loss(_data(discrete=False))
    (target,) = seen
    torch.testing.assert_close(out["target_min"], target.min())
    torch.testing.assert_close(out["target_max"], target.max())


def test_mse_sac_refuses_sac_v1s_value_network():
    actor, critic, spec = _sac_parts()
    value = TensorDictModule(
        MLP(in_features=OBS, out_features=1, num_cells=[16]),
        in_keys=["observation"],
        out_keys=["state_value"],
    )
    with pytest.raises(ValueError, match="MSESACLoss does not take value_network"):
        MSESACLoss(actor, critic, value_network=value, action_spec=spec)


def test_mse_tensordict_free_call_and_reduction_none():
    loss = MSEDQNLoss(_dqn_actor(), action_space="one_hot", reduction="none")
    data = _data(discrete=True)
    out = loss(data.clone())
    assert out["loss"].shape == (B,) and out["target_max"].shape == (B,)
    loss = MSEDQNLoss(_dqn_actor(), action_space="one_hot")
    kwargs = {
        "observation": data["observation"],
        "action": data["action"],
        "next_observation": data["next", "observation"],
        "next_reward": data["next", "reward"],
        "next_done": data["next", "done"],
        "next_terminated": data["next", "terminated"],
    }
    values = loss(**kwargs)
    assert len(values) == len(loss.out_keys) == 1 + len(TARGET_KEYS)
    ref = loss(data.clone())
    for key, value in zip(loss.out_keys, values, strict=True):
        torch.testing.assert_close(value, ref[key])


# -- C51 ------------------------------------------------------------------------------------------


def _c51_actor(uniform_target: bool = False):
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        MLP(in_features=OBS, out_features=ATOMS * N_ACTIONS, num_cells=[16]),
        torch.nn.Unflatten(-1, (ATOMS, N_ACTIONS)),
    )
    if uniform_target:  # every logit 0: uniform atom probabilities for every action
        last = net[0][-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)
    return DistributionalQValueActor(
        net, support=torch.linspace(-10.0, 10.0, ATOMS), spec=OneHot(N_ACTIONS)
    )


def test_c51_loss_is_distributional_dqn_loss():
    ours = C51DQNLoss(_c51_actor(), gamma=GAMMA, delay_value=True)
    theirs = DistributionalDQNLoss(_c51_actor(), gamma=GAMMA, delay_value=True)
    data = _data(discrete=True)
    out, ref = ours(data.clone()), theirs(data.clone())
    torch.testing.assert_close(out["loss"], ref["loss"])
    for key in (*DIAGNOSTIC_KEYS, *TARGET_KEYS):
        assert key in out.keys() and out[key].shape == () and not out[key].requires_grad


def test_c51_diagnostics_hand_worked():
    """Uniform next-state probabilities p_j = 1/51, atoms -10 + 0.4 j, reward 15, gamma 0.99:
    Tz_j = 15 + 0.99 z_j spans [5.1, 24.9]. The target is 15 (outside [-10, 10]); the atoms
    with Tz_j > 10 are those with z_j > -5.05, j = 13..50: 38 of 51; the projected mean is
    (sum_j min(Tz_j, 10)) / 51. Terminal transitions have Tz_j = 15 for every atom."""
    loss = C51DQNLoss(_c51_actor(uniform_target=True), gamma=GAMMA, delay_value=True)
    data = _data(discrete=True, reward=torch.full((B, 1), 15.0))
    out = loss(data.clone())
    z = [-10.0 + 0.4 * j for j in range(ATOMS)]
    clipped_mean = sum(min(15.0 + GAMMA * zj, 10.0) for zj in z) / ATOMS
    terminal = data["next", "terminated"].squeeze(-1)
    n_terminal = int(terminal.sum())
    # terminal: every atom at 15 -> all mass clipped to 10, error 5
    expected_error = ((B - n_terminal) * (15.0 - clipped_mean) + n_terminal * 5.0) / B
    expected_mass = ((B - n_terminal) * 38 / 51 + n_terminal * 1.0) / B
    assert out["out_of_range_fraction"].item() == pytest.approx(1.0)
    assert out["truncated_mass"].item() == pytest.approx(expected_mass, rel=1e-5)
    assert out["projection_error"].item() == pytest.approx(expected_error, rel=1e-5)
    assert out["target_min"].item() == pytest.approx(15.0, rel=1e-5)
    assert out["target_max"].item() == pytest.approx(15.0, rel=1e-5)
    assert (out["v_min"].item(), out["v_max"].item()) == (-10.0, 10.0)


def test_c51_diagnostics_hand_worked_below_the_support():
    """The mirror case, reward -15: Tz_j = -15 + 0.99 z_j spans [-24.9, -5.1]; the atoms with
    Tz_j < -10 are those with z_j < 5.05, j = 0..37: 38 of 51, clipped at the lower end."""
    loss = C51DQNLoss(_c51_actor(uniform_target=True), gamma=GAMMA, delay_value=True)
    data = _data(discrete=True, reward=torch.full((B, 1), -15.0))
    out = loss(data.clone())
    z = [-10.0 + 0.4 * j for j in range(ATOMS)]
    clipped_mean = sum(max(-15.0 + GAMMA * zj, -10.0) for zj in z) / ATOMS
    n_terminal = int(data["next", "terminated"].sum())
    expected_error = ((B - n_terminal) * (clipped_mean + 15.0) + n_terminal * 5.0) / B
    expected_mass = ((B - n_terminal) * 38 / 51 + n_terminal * 1.0) / B
    assert out["out_of_range_fraction"].item() == pytest.approx(1.0)
    assert out["truncated_mass"].item() == pytest.approx(expected_mass, rel=1e-5)
    assert out["projection_error"].item() == pytest.approx(expected_error, rel=1e-5)
    assert out["target_max"].item() == pytest.approx(-15.0, rel=1e-5)


def test_c51_diagnostics_inside_the_support_use_the_double_dqn_action():
    """Reward 0.05: every Tz_j inside [-10, 10], no mass clipped; the target is the expected
    Tz of the target network's distribution at the online network's greedy next action."""
    loss = C51DQNLoss(_c51_actor(), gamma=GAMMA, delay_value=True)
    with torch.no_grad():  # make the target network differ from the online one
        for p in loss.target_value_network_params.values(True, True):
            p.add_(0.1 * torch.randn_like(p))
    data = _data(discrete=True, reward=torch.full((B, 1), 0.05))
    out = loss(data.clone())
    z = torch.linspace(-10.0, 10.0, ATOMS)
    with torch.no_grad():
        online = loss.value_network(data["next"].clone())
        action = online["action"].argmax(-1)
        with loss.target_value_network_params.to_module(loss.value_network):
            log_p = loss.value_network(data["next"].clone())["action_value"]
        p = log_p.exp()[torch.arange(B), :, action]
        not_terminal = (~data["next", "terminated"]).float()
        target = (p * (0.05 + GAMMA * not_terminal * z)).sum(-1)
    torch.testing.assert_close(out["target_min"], target.min())
    torch.testing.assert_close(out["target_max"], target.max())
    assert out["out_of_range_fraction"].item() == 0.0
    assert out["truncated_mass"].item() == 0.0
    assert out["projection_error"].item() < 1e-5


# -- tied action values ---------------------------------------------------------------------------


def test_break_ties_picks_the_first_of_tied_actions_and_otherwise_matches_torchrl():
    """TorchRL's one-hot marks every tied maximum; after break_ties exactly one action is taken
    (the lowest index, as argmax), and untied values give TorchRL's own action and value."""
    from torchrl_ahl import break_ties

    theirs, ours = _dqn_actor(), break_ties(_dqn_actor())
    tied = TensorDict(
        action_value=torch.tensor([[1.0, 3.0, 3.0, 0.0], [2.0, 2.0, 2.0, 2.0]]), batch_size=[2]
    )
    ref = theirs[-1](tied.clone())
    assert ref["action"].sum(-1).tolist() == [2, 4]  # the behaviour being fixed
    out = ours[-1](tied.clone())
    assert out["action"].tolist() == [[0, 1, 0, 0], [1, 0, 0, 0]]
    assert out["chosen_action_value"].squeeze(-1).tolist() == [3.0, 2.0]
    data = _data(discrete=True)
    for key in ("action", "action_value", "chosen_action_value"):
        torch.testing.assert_close(ours(data.clone())[key], theirs(data.clone())[key])


def test_break_ties_lets_c51_train_on_actions_of_a_saturated_critic():
    """Every logit 0: all actions have the same distribution, hence equal values. TorchRL's
    actor then writes an all-ones action, on which DistributionalDQNLoss fails (a view error);
    with break_ties the actor takes action 0, and the loss equals TorchRL's on that action."""
    from torchrl_ahl import break_ties

    data = _data(discrete=True)
    saturated = _c51_actor(uniform_target=True)
    with pytest.raises(RuntimeError):
        C51DQNLoss(saturated, gamma=GAMMA)(saturated(data.clone()))
    actor = break_ties(_c51_actor(uniform_target=True))
    acted = actor(data.clone())
    assert acted["action"].tolist() == [[1, 0, 0, 0]] * B
    out = C51DQNLoss(actor, gamma=GAMMA, delay_value=True)(acted.clone())
    ref = DistributionalDQNLoss(_c51_actor(uniform_target=True), gamma=GAMMA, delay_value=True)(
        acted.clone()
    )
    torch.testing.assert_close(out["loss"], ref["loss"])
    untied = _data(discrete=True, seed=1)
    torch.testing.assert_close(
        break_ties(_c51_actor())(untied.clone())["action"], _c51_actor()(untied.clone())["action"]
    )


def test_categorical_actor_takes_one_action_when_decoded_values_tie():
    """Identical logits for every action decode to equal values: the categorical actor takes
    exactly one (the first), so the loss selects one action's logits, never a sum of two."""
    from torchrl_ahl import CategoricalQValueActor, FixedSupport

    support = FixedSupport(-10.0, 10.0, num_bins=ATOMS)
    net = MLP(in_features=OBS, out_features=N_ACTIONS * ATOMS, num_cells=[16])
    torch.nn.init.zeros_(net[-1].weight)
    torch.nn.init.zeros_(net[-1].bias)
    out = CategoricalQValueActor(net, support, OneHot(N_ACTIONS))(_data(discrete=True))
    assert out["action"].tolist() == [[1, 0, 0, 0]] * B


# -- the loss mask --------------------------------------------------------------------------------


BASELINES = {
    "mse_dqn": (lambda: MSEDQNLoss(_dqn_actor(), action_space="one_hot"), True),
    "mse_sac": (lambda: MSESACLoss(*_sac_parts()[:2], action_spec=_sac_parts()[2]), False),
    "mse_td3": (_mse_td3, False),
    "c51": (lambda: C51DQNLoss(_c51_actor(), gamma=GAMMA), True),
}


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baselines_report_the_target_range_of_the_positions_the_loss_mask_keeps(name, monkeypatch):
    # as for the categorical losses: what a masked position holds changes neither the loss
    # nor any diagnostic, and the range is that of the valid positions' targets
    make, discrete = BASELINES[name]
    valid = torch.arange(B) % 3 != 0
    data = _data(discrete)
    outs = []
    # TorchRL's DistributionalDQNLoss refuses non-finite atoms, masked or not
    for garbage in (None, 1e4) if name == "c51" else (None, 1e4, float("nan")):
        masked = data.clone()
        if garbage is not None:
            reward = masked["next", "reward"]
            masked["next", "reward"] = torch.where(valid.unsqueeze(-1), reward, garbage)
        masked["collector", "mask"] = valid.unsqueeze(-1)
        torch.manual_seed(1)
        outs.append(make()(masked))
    # the scalar entries (TorchRL's per-sample metadata, e.g. TD3's target_value, is the batch's)
    keys = [k for k in outs[0].keys() if outs[0][k].ndim == 0]
    assert {"target_min", "target_max"} <= set(keys)
    for out in outs[1:]:
        for key in keys:
            assert torch.equal(out[key], outs[0][key]), key
    # an independent truth: the per-position targets the same loss computes on the same batch
    # without any mask (caught on their way into the diagnostics; same seed, same sampled
    # actions), reduced over the valid positions by hand
    seen = []
    summarise = baselines.summarise_diagnostics
    monkeypatch.setattr(
        baselines,
        "summarise_diagnostics",
        lambda values, per_target, target, *args, **kwargs: (
            seen.append(target.detach().reshape(-1).clone())
            or summarise(values, per_target, target, *args, **kwargs)
        ),
    )
    torch.manual_seed(1)
    make()(data.clone())
    (targets,) = seen
    assert outs[0]["target_max"] == targets[valid].max()
    assert outs[0]["target_min"] == targets[valid].min()


def test_mse_dqn_reduction_none_keeps_the_batch_shape():
    # a 2-D batch: every per-sample entry has the loss's shape, as AHLGaussianDQNLoss's do
    loss = MSEDQNLoss(_dqn_actor(), action_space="one_hot", reduction="none")
    data = _data(discrete=True).reshape(4, 4)
    out = loss(data)
    assert out["loss"].shape == out["target_min"].shape == out["target_max"].shape == (4, 4)


def test_a_copied_critic_decodes_on_the_live_interval_and_a_composite_spec_is_accepted():
    # TorchRL's loss.get_stateful_net deep-copies the network: the copy must decode with the
    # loss's support as it moves, not with the interval of the moment it was copied
    import copy

    from torchrl.data import Composite

    from torchrl_ahl import CategoricalQValueActor, CategoricalQValueCritic, TwoSidedAdaptiveSupport

    support = TwoSidedAdaptiveSupport(-1.0, 1.0, ATOMS)
    critic = CategoricalQValueCritic(MLP(in_features=OBS + 1, out_features=ATOMS), support)
    twin = copy.deepcopy(critic)
    assert twin.support is support
    support.update(torch.linspace(-50.0, 80.0, 64))
    data = TensorDict(observation=torch.randn(B, OBS), action=torch.randn(B, 1), batch_size=[B])
    assert torch.equal(twin(data.clone())["state_action_value"],
                       critic(data.clone())["state_action_value"])
    # env.full_action_spec is a Composite with the action's spec under "action"
    net = MLP(in_features=OBS, out_features=N_ACTIONS * ATOMS, num_cells=[16])
    actor = CategoricalQValueActor(net, support, Composite(action=OneHot(N_ACTIONS)))
    assert actor(_data(discrete=True))["action"].shape == (B, N_ACTIONS)


@pytest.mark.parametrize("algo", ["dqn", "sac"])
def test_a_copied_loss_is_independent_and_its_critic_decodes_with_its_own_support(algo):
    # copy.deepcopy of a whole loss: a new support (moving the copy's leaves the original's
    # where it was), and the copied critic decodes with the copy's support, not the original's
    import copy

    from torchrl_ahl import (
        AHLGaussianDQNLoss,
        AHLGaussianSACLoss,
        CategoricalQValueActor,
        CategoricalQValueCritic,
        TwoSidedAdaptiveSupport,
    )
    from torchrl_ahl.modules import find_support

    support = TwoSidedAdaptiveSupport(-1.0, 1.0, ATOMS)
    if algo == "dqn":
        net = MLP(in_features=OBS, out_features=N_ACTIONS * ATOMS, num_cells=[16])
        loss = AHLGaussianDQNLoss(CategoricalQValueActor(net, support, OneHot(N_ACTIONS)),
                                  action_space="one_hot")
        network = "value_network"
    else:
        actor, _, spec = _sac_parts()
        critic = CategoricalQValueCritic(MLP(in_features=OBS + ACT, out_features=ATOMS), support)
        loss = AHLGaussianSACLoss(actor, critic, action_spec=spec)
        network = "qvalue_network"
    twin = copy.deepcopy(loss)
    assert twin.support is not support
    assert find_support(getattr(twin, network)) is twin.support
    twin.support.update(torch.linspace(-50.0, 80.0, 64))
    assert (support.v_min.item(), support.v_max.item()) == (-1.0, 1.0)
    if algo != "dqn":  # the ensemble call the loss uses decodes on the copy's own support
        td = TensorDict(
            observation=torch.randn(2, 5, OBS), action=torch.rand(2, 5, ACT), batch_size=[2, 5]
        )
        out = twin._vmap_qnetworkN0(td[0], twin.qvalue_network_params)
        decoded = twin.support.decode(out["state_action_value_logits"])
        torch.testing.assert_close(out["state_action_value"].squeeze(-1), decoded)
