"""The code this package shares with TorchRL, held to TorchRL's own results.

Parity: each loss is run with its categorical critic replaced by TorchRL's plain critic (a
``QValueActor`` / ``ValueOperator``, with an extra head writing logits so that the
cross-entropy has something to train) and compared, on the same parameters and the same seed,
with TorchRL's loss on the plain critic: the Bellman targets, the ``td_error`` priorities and the
actor losses must be exactly TorchRL's (DQN with and without double DQN, SAC, TD3 with target
policy smoothing). Only the critic loss differs, by design.

Helpers: one test per private TorchRL helper this package calls, against a reference
reimplementation, so a change of behaviour in a new TorchRL fails here by name; and the source
hashes of the three TorchRL functions that ``torchrl_ahl/objectives.py`` copies.
"""

from __future__ import annotations

import hashlib
import inspect
import textwrap

import pytest
import torch
from nets import sac_actor, transitions
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, Actor, QValueActor, ValueOperator
from torchrl.objectives import DQNLoss, SACLoss, TD3Loss
from torchrl.objectives.utils import _select_action_value

from torchrl_ahl import AHLGaussianDQNLoss, AHLGaussianSACLoss, AHLGaussianTD3Loss, FixedSupport
from torchrl_ahl.baselines import MSEDQNLoss

B, OBS, ACT, N_ACTIONS, BINS, GAMMA = 8, 3, 2, 3, 11, 0.99
EXACT = {"rtol": 0.0, "atol": 0.0}


class RecordingSupport(FixedSupport):
    """A fixed support that keeps the targets its loss hands to ``update``."""

    def _update(self, target, reward, accept, logits=None):
        self.__dict__.setdefault("seen", []).append(target.clone())


def _record_targets(loss) -> list[torch.Tensor]:
    """Record what ``loss``'s (TorchRL) value estimator returns, without changing it."""
    seen = []
    estimator = loss.value_estimator
    value_estimate = estimator.value_estimate

    def spy(*args, **kwargs):
        out = value_estimate(*args, **kwargs)
        seen.append(out.detach().squeeze(-1).clone())
        return out

    estimator.value_estimate = spy
    return seen


def _data(discrete: bool, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    if discrete:
        action = torch.nn.functional.one_hot(
            torch.randint(N_ACTIONS, (B,), generator=gen), N_ACTIONS
        )
    else:
        action = torch.rand(B, ACT, generator=gen) * 2 - 1
    return transitions(action, OBS, gen, terminated=torch.arange(B).reshape(B, 1) % 3 == 0)


class LogitsHead(torch.nn.Module):
    """Logits of any shape from the concatenated inputs: only the critic loss reads them."""

    def __init__(self, in_features: int, shape: tuple[int, ...]) -> None:
        super().__init__()
        self.shape = shape
        self.linear = torch.nn.Linear(in_features, int(torch.tensor(shape).prod()))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.linear(torch.cat(inputs, -1)).unflatten(-1, self.shape)


def _logits_head(in_keys, in_features, shape, out_key):
    torch.manual_seed(123)
    return TensorDictModule(LogitsHead(in_features, shape), in_keys=in_keys, out_keys=[out_key])


def _perturb_alike(theirs, ours, scale: float, seed: int) -> None:
    """Add the same noise (``scale`` times a standard normal, from ``seed``) to each parameter
    of ``theirs`` and copy the result into ``ours`` (the same parameters, in the same order)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for a, b in zip(theirs.values(True, True), ours.values(True, True), strict=True):
            a.add_(scale * torch.randn(a.shape, generator=gen))
            b.copy_(a)


def _copy_into(ours, theirs, names) -> None:
    """Give ``ours`` (plain critic as module 0 of a sequence) ``theirs``'s critic parameters,
    online and target, and perturb the target ones (identically) so that they differ."""
    gen = torch.Generator().manual_seed(7)
    for name in names:
        mine, other = getattr(ours, name), getattr(theirs, name)
        with torch.no_grad():
            for key, value in other.items(True, True):
                if name.startswith("target_"):
                    value.add_(0.3 * torch.randn(value.shape, generator=gen))
                mine.get(("module", "0", *key)).copy_(value)


def _dqn_pair(double_dqn: bool, categorical: bool, ours_cls=AHLGaussianDQNLoss):
    space = "categorical" if categorical else "one-hot"

    def plain():
        torch.manual_seed(0)
        return QValueActor(
            MLP(in_features=OBS, out_features=N_ACTIONS, num_cells=[16]),
            spec=Categorical(N_ACTIONS) if categorical else OneHot(N_ACTIONS),
            action_space=space,
        )

    theirs = DQNLoss(
        plain(), action_space=space, double_dqn=double_dqn, delay_value=True, loss_function="l2"
    )
    net = plain()
    if ours_cls is AHLGaussianDQNLoss:
        head = _logits_head(["observation"], OBS, (N_ACTIONS, BINS), "action_value_logits")
        net = TensorDictSequential(net, head)
        support = RecordingSupport(-5.0, 5.0, BINS)
        ours = ours_cls(
            net, support=support, action_space=space, double_dqn=double_dqn, delay_value=True
        )
        _copy_into(ours, theirs, ["value_network_params", "target_value_network_params"])
    else:
        support = None
        ours = ours_cls(net, action_space=space, double_dqn=double_dqn, delay_value=True)
        _perturb_alike(
            theirs.target_value_network_params, ours.target_value_network_params, 0.3, seed=7
        )
    return ours, theirs, support


@pytest.mark.parametrize("categorical", [False, True], ids=["one_hot", "categorical"])
@pytest.mark.parametrize("double_dqn", [False, True], ids=["dqn", "double_dqn"])
def test_dqn_targets_and_priorities_are_dqnloss(double_dqn, categorical):
    ours, theirs, support = _dqn_pair(double_dqn, categorical)
    expected_targets = _record_targets(theirs)
    data = _data(discrete=True)
    if categorical:
        data["action"] = data["action"].argmax(-1)
    mine, other = data.clone(), data.clone()
    ours(mine)
    theirs(other)
    torch.testing.assert_close(support.seen[0], expected_targets[0], **EXACT)
    torch.testing.assert_close(mine["td_error"], other["td_error"], **EXACT)
    assert len(support.seen) == 1 and len(expected_targets) == 1


@pytest.mark.parametrize("double_dqn", [False, True], ids=["dqn", "double_dqn"])
def test_mse_dqn_loss_and_priorities_are_dqnloss(double_dqn):
    ours, theirs, _ = _dqn_pair(double_dqn, categorical=False, ours_cls=MSEDQNLoss)
    expected_targets = _record_targets(theirs)
    data = _data(discrete=True)
    mine, other = data.clone(), data.clone()
    out, ref = ours(mine), theirs(other)
    torch.testing.assert_close(out["loss"], ref["loss"], **EXACT)
    torch.testing.assert_close(mine["td_error"], other["td_error"], **EXACT)
    torch.testing.assert_close(out["target_max"], expected_targets[0].max(), **EXACT)


def _plain_critic():
    torch.manual_seed(1)
    return ValueOperator(
        MLP(in_features=OBS + ACT, out_features=1, num_cells=[16]),
        in_keys=["observation", "action"],
    )


def _critic_with_logits():
    head = _logits_head(["observation", "action"], OBS + ACT, (BINS,), "state_action_value_logits")
    return TensorDictSequential(_plain_critic(), head)


def _run_both(ours, theirs, data: TensorDict) -> tuple[TensorDict, ...]:
    """Both losses on copies of ``data`` from the same seed: ``(mine, other, out, ref)``, the
    copies (with their ``td_error``) and the outputs."""
    mine, other = data.clone(), data.clone()
    torch.manual_seed(5)
    out = ours(mine)
    torch.manual_seed(5)
    ref = theirs(other)
    return mine, other, out, ref


def _actor():
    torch.manual_seed(0)
    return sac_actor(OBS, ACT)


def test_sac_targets_priorities_and_actor_loss_are_sacloss():
    actor, spec = _actor()
    theirs = SACLoss(actor, _plain_critic(), action_spec=spec, loss_function="l2")
    actor, spec = _actor()
    support = RecordingSupport(-5.0, 5.0, BINS)
    ours = AHLGaussianSACLoss(actor, _critic_with_logits(), support=support, action_spec=spec)
    _copy_into(ours, theirs, ["qvalue_network_params", "target_qvalue_network_params"])
    torch.testing.assert_close(
        ours.actor_network_params.to_tensordict(), theirs.actor_network_params.to_tensordict()
    )
    expected_targets = _record_targets(theirs)
    mine, other, out, ref = _run_both(ours, theirs, _data(discrete=False))
    torch.testing.assert_close(support.seen[0], expected_targets[0], **EXACT)
    torch.testing.assert_close(mine["td_error"], other["td_error"], **EXACT)
    for key in ("loss_actor", "loss_alpha", "alpha", "entropy"):
        torch.testing.assert_close(out[key], ref[key], **EXACT, msg=key)


def test_td3_targets_priorities_and_actor_loss_are_td3loss():
    def actor():
        torch.manual_seed(0)
        return Actor(MLP(in_features=OBS, out_features=ACT, num_cells=[16]), spec=spec)

    spec = Bounded(-1.0, 1.0, (ACT,))
    kwargs = {"action_spec": spec, "policy_noise": 0.4, "noise_clip": 0.3}
    theirs = TD3Loss(actor(), _plain_critic(), loss_function="l2", **kwargs)
    support = RecordingSupport(-5.0, 5.0, BINS)
    ours = AHLGaussianTD3Loss(actor(), _critic_with_logits(), support=support, **kwargs)
    _copy_into(ours, theirs, ["qvalue_network_params", "target_qvalue_network_params"])
    # the target actor matters in TD3's target: make it differ
    _perturb_alike(
        theirs.target_actor_network_params, ours.target_actor_network_params, 0.1, seed=9
    )
    data = _data(discrete=False)
    mine, other, out, ref = _run_both(ours, theirs, data)
    torch.testing.assert_close(support.seen[0], ref["target_value"], **EXACT)
    torch.testing.assert_close(mine["td_error"], other["td_error"], **EXACT)
    for key in ref.keys():
        if key != "loss_qvalue":
            torch.testing.assert_close(out[key], ref[key], **EXACT, msg=key)
    # the noise mattered: without it the targets differ
    theirs.policy_noise = 0.0
    torch.manual_seed(5)
    assert not torch.equal(theirs(data.clone())["target_value"], ref["target_value"])


# -- private TorchRL helpers, one test each ------------------------------------------------------


def test_helper_select_action_value():
    values = torch.randn(B, N_ACTIONS)
    index = torch.randint(N_ACTIONS, (B,))
    one_hot = torch.nn.functional.one_hot(index, N_ACTIONS)
    expected = values[torch.arange(B), index]
    for space, action in (("categorical", index), ("categorical", index[:, None])):
        torch.testing.assert_close(_select_action_value(space, action, values), expected)
    torch.testing.assert_close(_select_action_value("one_hot", one_hot, values), expected)
    torch.testing.assert_close(
        _select_action_value("one_hot", one_hot, values, keepdim=True), expected[:, None]
    )


def _small_dqn(**kwargs) -> DQNLoss:
    torch.manual_seed(0)
    net = QValueActor(MLP(in_features=OBS, out_features=N_ACTIONS), spec=OneHot(N_ACTIONS))
    return DQNLoss(net, action_space="one-hot", **kwargs)


def test_helper_maybe_get_priority_weight():
    weight = torch.rand(B)
    data = TensorDict(priority_weight=weight, batch_size=[B])
    for setting in (True, "auto"):
        loss = _small_dqn(use_prioritized_weights=setting)
        assert loss._maybe_get_priority_weight(data) is weight
        assert loss._maybe_get_priority_weight(TensorDict(batch_size=[B])) is None
    assert _small_dqn(use_prioritized_weights=False)._maybe_get_priority_weight(data) is None


def test_helper_reduce_loss():
    values, weight = torch.rand(B), torch.rand(B) + 0.1
    cases = {
        ("mean", False): values.mean(),
        ("sum", False): values.sum(),
        ("none", False): values,
        ("mean", True): (values * weight).sum() / weight.sum(),
        ("sum", True): (values * weight).sum(),
        ("none", True): values * weight,
    }
    for (reduction, weighted), expected in cases.items():
        loss = _small_dqn(reduction=reduction)
        out = loss._reduce_loss(values, weights=weight if weighted else None)
        torch.testing.assert_close(out, expected, msg=f"{reduction}, weighted={weighted}")


def _sac(**kwargs) -> SACLoss:
    actor, spec = _actor()
    return SACLoss(actor, _plain_critic(), action_spec=spec, **kwargs)


def _members(params):
    return [params[i] for i in range(params.batch_size[0])]


def test_helper_compute_target_v2():
    """r + gamma (1 - terminated) min_i [Q'_i(s', a') - alpha log pi(a' | s')], a' ~ pi(s')."""
    loss = _sac()
    with torch.no_grad():
        loss.log_alpha.fill_(-1.0)
    data = _data(discrete=False)
    torch.manual_seed(3)
    target = loss._compute_target_v2(data.clone())
    torch.manual_seed(3)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        dist = loss.actor_network.get_dist(data["next"].clone())
        action = dist.rsample()
        log_prob = dist.log_prob(action)
        nxt = data["next"].clone().set("action", action)
        values = []
        for params in _members(loss.target_qvalue_network_params):
            with params.to_module(loss.qvalue_network):
                values.append(loss.qvalue_network(nxt.clone())["state_action_value"].squeeze(-1))
        soft = torch.stack(values).min(0).values - torch.exp(torch.tensor(-1.0)) * log_prob
    not_terminal = (~data["next", "terminated"]).float().squeeze(-1)
    expected = data["next", "reward"].squeeze(-1) + GAMMA * not_terminal * soft
    torch.testing.assert_close(target, expected)


def _loop_members(loss, data, params):
    out = []
    for member in _members(params):
        with member.to_module(loss.qvalue_network):
            out.append(loss.qvalue_network(data.clone())["state_action_value"])
    return torch.stack(out)


def test_helper_vmap_qnetwork_n0():
    loss = _sac()
    data = _data(discrete=False).select("observation", "action")
    out = loss._vmap_qnetworkN0(data, loss.qvalue_network_params)["state_action_value"]
    torch.testing.assert_close(out, _loop_members(loss, data, loss.qvalue_network_params))


def test_helper_vmap_qvalue_network00():
    spec = Bounded(-1.0, 1.0, (ACT,))
    actor = Actor(MLP(in_features=OBS, out_features=ACT, num_cells=[8]), spec=spec)
    loss = TD3Loss(actor, _plain_critic(), action_spec=spec)
    data = _data(discrete=False).select("observation", "action")
    params = loss.qvalue_network_params
    out = loss._vmap_qvalue_network00(data.expand(params.batch_size[0], B), params)
    expected = _loop_members(loss, data, params)
    torch.testing.assert_close(out["state_action_value"], expected)


def test_helper_clear_weakrefs_is_a_no_op_outside_compile():
    loss = _small_dqn()
    data = _data(discrete=True)
    before = data.clone()
    loss._clear_weakrefs(data, "value_network_params", "target_value_network_params")
    assert (data == before).all()


# the TorchRL functions that torchrl_ahl/objectives.py copies (see the comments there)
COPIED_SOURCES = {
    "DQNLoss.forward": (
        DQNLoss.forward,
        "4fee5b9908347105b897df3fa749bdbc00eb0bdd2999d33ecd7cb45328d74c7a",
    ),
    "SACLoss.qvalue_v2_loss": (
        SACLoss.qvalue_v2_loss,
        "bc396e7a5801a2a4cae60dcac0916033d966be24111ebc15b8bffd764c5d682f",
    ),
    "TD3Loss.value_loss": (
        TD3Loss.value_loss,
        "4bb0342cb49d39472186c95a309a8e91119263f420fa8446e7ac05cf8a8723bd",
    ),
}


def _source_hash(function) -> str:
    function = inspect.unwrap(function)
    return hashlib.sha256(textwrap.dedent(inspect.getsource(function)).encode()).hexdigest()


@pytest.mark.parametrize("name", sorted(COPIED_SOURCES))
def test_copied_torchrl_source_is_unchanged(name):
    function, expected = COPIED_SOURCES[name]
    assert _source_hash(function) == expected, (
        f"TorchRL's {name} changed: torchrl_ahl/objectives.py holds a modified copy of the "
        "torchrl 0.15.0 version; port the change there, then update this hash"
    )


def test_the_copied_output_keys_are_torchrls():
    """TD3's and SAC's outputs before the diagnostics are literals (TensorDict turns
    ``TD3Loss.out_keys`` into a property once a TD3Loss is built, so reading it at import time
    broke importing this package afterwards): they must be what TorchRL's losses write."""
    import subprocess
    import sys

    from torchrl_ahl.objectives import SAC_LOSS_KEYS, TD3_LOSS_KEYS

    spec = Bounded(-1.0, 1.0, (ACT,))
    critic = ValueOperator(
        MLP(in_features=OBS + ACT, out_features=1), in_keys=["observation", "action"]
    )
    td3 = TD3Loss(
        Actor(MLP(in_features=OBS, out_features=ACT), spec=spec), critic, action_spec=spec
    )
    assert list(TD3_LOSS_KEYS) == list(td3.out_keys)
    actor, spec = sac_actor(OBS, ACT)
    assert list(SAC_LOSS_KEYS) == list(SACLoss(actor, critic, action_spec=spec).out_keys)
    script = "from torchrl.objectives import TD3Loss; TD3Loss.__new__(TD3Loss); import torchrl_ahl"
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr[-1000:]
