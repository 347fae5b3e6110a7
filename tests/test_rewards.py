"""The reward scalings against independent computations of their statistics.

SimbaV2's: the running discounted return by a plain loop, its variance from raw moments (not
the parallel merge the transform uses), the divisor's two branches, episode resets, resumption.
BRC's: every finished trajectory's returns from the closed-form discounted sums (not the
backward recursion the transform uses), truncation's bootstrap, the entropy term, the unscaled
start, and resumption."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ahl.rewards import (
    BRCReturnNormalization,
    RunningRewardScaling,
    SimbaV2RewardScaling,
)


def batch(reward, done, truncated=None) -> TensorDict:
    """A collected batch; with ``truncated``, also ``terminated = done & ~truncated``."""
    reward = torch.as_tensor(reward, dtype=torch.float32)
    done = torch.as_tensor(done, dtype=torch.bool)
    entries = {"reward": reward.unsqueeze(-1), "done": done.unsqueeze(-1)}
    if truncated is not None:
        truncated = torch.as_tensor(truncated, dtype=torch.bool)
        entries["truncated"] = truncated.unsqueeze(-1)
        entries["terminated"] = (done & ~truncated).unsqueeze(-1)
    return TensorDict({"next": entries}, reward.shape)


def expected_statistics(rewards, dones, gamma):
    """Running returns by a loop over (env, t) as SimbaV2's ``RewardNormalizer`` writes them
    (``G = gamma * (1 - done) * G + r``, done and r of one transition), and their mean and
    variance pooled with the transform's prior (mean 0, variance 1, weight 1e-4) from first and
    second raw moments."""
    envs, steps = rewards.shape
    returns = []
    for e in range(envs):
        g = 0.0
        for t in range(steps):
            g = gamma * (1.0 - dones[e, t]) * g + rewards[e, t]
            returns.append(g)
    returns = np.array(returns)
    w0 = 1e-4
    total = w0 + returns.size
    mean = returns.sum() / total
    second = (w0 * 1.0 + (returns**2).sum()) / total
    return returns, mean, second - mean**2


@pytest.mark.parametrize("envs,chunks", [(1, 1), (1, 4), (3, 5)])
def test_statistics_match_a_loop_and_raw_moments(envs, chunks):
    rng = np.random.default_rng(envs * 10 + chunks)
    steps = 60
    # float32 like collected rewards, so that the loop below sees the same numbers
    rewards = rng.normal(1.0, 2.0, size=(envs, steps)).astype(np.float32).astype(np.float64)
    dones = rng.random((envs, steps)) < 0.05
    scaling = SimbaV2RewardScaling(gamma=0.9, v_max=5.0, num_envs=envs)
    # the same stream cut into batches: the running return carries over from batch to batch
    for part in np.array_split(np.arange(steps), chunks):
        b = batch(rewards[:, part], dones[:, part])
        scaling.observe(b if envs > 1 else b.reshape(-1))
    returns, mean, var = expected_statistics(rewards, dones, 0.9)
    assert scaling.return_mean.item() == pytest.approx(mean, rel=1e-9, abs=1e-12)
    assert scaling.return_var.item() == pytest.approx(var, rel=1e-9)
    assert scaling.return_max.item() == pytest.approx(np.abs(returns).max(), rel=1e-6)
    expected_scale = max(np.sqrt(var + 1e-8), np.abs(returns).max() / 5.0)
    assert scaling.scale.item() == pytest.approx(expected_scale, rel=1e-6)


def test_each_branch_of_the_divisor():
    # constant rewards, no resets: G climbs to 1 / (1 - gamma) with little spread, so the
    # G_max / v_max branch decides; alternating signs give spread with a small maximum
    climbing = SimbaV2RewardScaling(gamma=0.99, v_max=5.0)
    climbing.observe(batch(torch.ones(2000), torch.zeros(2000)))
    g_max = (1 - 0.99**2000) / (1 - 0.99)
    assert climbing.scale.item() == pytest.approx(g_max / 5.0, rel=1e-5)
    assert climbing.return_var.sqrt().item() < g_max / 5.0
    swinging = SimbaV2RewardScaling(gamma=0.0, v_max=5.0)  # G = r
    swinging.observe(batch(torch.tensor([3.0, -3.0] * 500), torch.zeros(1000)))
    assert swinging.scale.item() == pytest.approx(3.0, rel=1e-3)  # std 3 > max |G| / 5 = 0.6


def test_an_episode_end_restarts_the_running_return():
    """SimbaV2's order: the terminal transition's return is its reward alone, and the next
    episode goes on from it (gamma 0.5, rewards 4, 4, 4 with the second terminal: G = 4, 4, 6)."""
    scaling = SimbaV2RewardScaling(gamma=0.5, v_max=1.0)
    scaling.observe(batch([4.0, 4.0], [False, True]))
    assert scaling.running_return.item() == 4.0
    scaling.observe(batch([4.0], [False]))  # across batches: 0.5 * 4 + 4
    assert scaling.running_return.item() == 6.0
    assert scaling.return_max.item() == 6.0


def test_nonfinite_rewards_are_left_out_of_the_statistics():
    clean = SimbaV2RewardScaling(gamma=0.0)
    clean.observe(batch([1.0, 2.0], [False, False]))
    dirty = SimbaV2RewardScaling(gamma=0.0)
    dirty.observe(batch([1.0, float("nan"), 2.0], [False, False, False]))
    assert torch.isfinite(dirty.scale)
    assert dirty.return_var.item() == pytest.approx(clean.return_var.item())


def test_a_sampled_batch_is_divided_and_the_stored_one_is_not():
    scaling = SimbaV2RewardScaling(gamma=0.0, v_max=1.0)
    data = batch(torch.tensor([2.0, -4.0, 2.0, -4.0]), torch.zeros(4))
    scaling.observe(data)  # G = r: max |G| / 1 = 4 beats the std of 3
    scaled = scaling(data)
    torch.testing.assert_close(scaled["next", "reward"], data["next", "reward"] / 4.0)
    assert data["next", "reward"][1].item() == -4.0  # the input is not modified
    # as a TorchRL replay buffer's transform: storage keeps the collected rewards
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(4), batch_size=4, transform=scaling
    )
    buffer.extend(data)
    assert buffer.storage[:]["next", "reward"].abs().max().item() == 4.0
    assert buffer.sample()["next", "reward"].abs().max().item() == 1.0


def test_state_dict_resumes_the_statistics():
    a = SimbaV2RewardScaling(gamma=0.9, num_envs=2)
    a.observe(batch(torch.arange(10.0).reshape(2, 5), torch.zeros(2, 5)))
    b = SimbaV2RewardScaling(gamma=0.9, num_envs=2)
    b.load_state_dict(a.state_dict())
    nxt = batch(torch.ones(2, 3), torch.zeros(2, 3))
    a.observe(nxt)
    b.observe(nxt)
    assert a.scale.item() == b.scale.item()
    torch.testing.assert_close(a.running_return, b.running_return)


@pytest.mark.parametrize("kwargs,message", [
    ({"gamma": 1.0}, "gamma"),
    ({"gamma": 0.9, "v_max": 0.0}, "v_max"),
    ({"gamma": 0.9, "num_envs": 0}, "num_envs"),
])
def test_bad_arguments_name_themselves(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SimbaV2RewardScaling(**kwargs)


def test_a_batch_of_another_number_of_environments_is_refused():
    scaling = SimbaV2RewardScaling(gamma=0.9, num_envs=2)
    with pytest.raises(ValueError, match="num_envs=2"):
        scaling.observe(batch(torch.ones(3, 4), torch.zeros(3, 4)))


def test_a_batch_without_dones_or_with_wider_rewards_is_refused_naming_the_entry():
    """A missing done entry (it failed with 'NoneType' has no attribute 'reshape') and a reward
    of two values per transition (an invalid-shape error) are refused naming the entry."""
    scaling = SimbaV2RewardScaling(gamma=0.9, num_envs=1)
    no_done = TensorDict({"next": {"reward": torch.ones(4, 1)}}, [4])
    with pytest.raises(KeyError, match=r"observe needs the batch.*next.*done.* entry"):
        scaling.observe(no_done)
    wide = TensorDict(
        {"next": {"reward": torch.ones(4, 2), "done": torch.zeros(4, 1, dtype=torch.bool)}}, [4]
    )
    with pytest.raises(ValueError, match=r"one reward per transition: .* has shape \(4, 2\)"):
        scaling.observe(wide)
    assert scaling.running_return.item() == 0.0  # nothing was observed


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA: statistics on the GPU")
def test_statistics_on_the_gpu_take_batches_stored_on_the_cpu():
    scaling = SimbaV2RewardScaling(gamma=0.9).to("cuda")
    data = batch(torch.arange(1.0, 5.0), torch.zeros(4))  # collectors store on the CPU
    scaling.observe(data)
    cpu = SimbaV2RewardScaling(gamma=0.9)
    cpu.observe(data)
    assert scaling.scale.item() == pytest.approx(cpu.scale.item())
    out = scaling(data.to("cuda"))
    torch.testing.assert_close(out["next", "reward"].cpu(), cpu(data)["next", "reward"])


# BRC's return normalisation


def closed_form_returns(rewards: np.ndarray, gamma: float, truncated: bool) -> np.ndarray:
    """``v_i = sum_{k >= i} gamma^(k - i) r_k + gamma^(n - i) b`` for every step ``i`` of one
    trajectory of ``n`` rewards, ``b = mean(r) / (1 - gamma)`` where truncated, else 0."""
    n = rewards.size
    tail = rewards.mean() / (1 - gamma) if truncated else 0.0
    powers = gamma ** np.arange(n)
    return np.array(
        [(powers[: n - i] * rewards[i:]).sum() + gamma ** (n - i) * tail for i in range(n)]
    )


def largest_finished_return(rewards, dones, truncs, gamma) -> float:
    """G, the largest |v_i| over every trajectory that ended (the last unfinished one of each
    environment left out)."""
    largest = -np.inf
    for env in range(rewards.shape[0]):
        start = 0
        for t in np.flatnonzero(dones[env]):
            values = closed_form_returns(rewards[env, start : t + 1], gamma, truncs[env, t])
            largest = max(largest, np.abs(values).max())
            start = t + 1
    return largest


@pytest.mark.parametrize("envs,chunks", [(1, 1), (1, 7), (3, 4)])
def test_brc_scale_is_the_largest_finished_return_over_v_max(envs, chunks):
    """Random rewards of both signs, episodes ending by termination or truncation, the stream
    cut into batches (trajectories span several): G from the closed-form sums."""
    rng = np.random.default_rng(100 + envs * 10 + chunks)
    steps, gamma = 120, 0.9
    rewards = rng.normal(0.3, 2.0, size=(envs, steps)).astype(np.float32).astype(np.float64)
    dones = rng.random((envs, steps)) < 0.06
    truncs = dones & (rng.random((envs, steps)) < 0.5)
    norm = BRCReturnNormalization(gamma=gamma, v_max=10.0, num_envs=envs)
    for part in np.array_split(np.arange(steps), chunks):
        b = batch(rewards[:, part], dones[:, part], truncs[:, part])
        norm.observe(b if envs > 1 else b.reshape(-1))
    expected = largest_finished_return(rewards, dones, truncs, gamma)
    assert np.isfinite(expected) and truncs.any() and (dones & ~truncs).any()
    assert norm.scale.item() == pytest.approx(expected / 10.0, rel=1e-9)


def test_brc_bootstraps_a_truncated_trajectory_with_its_mean_reward():
    """Rewards 1, 3 (mean 2), gamma 0.5: truncated, v_1 = 3 + 0.5 * 2 / 0.5 = 5 and
    v_0 = 1 + 0.5 * 5 = 3.5; terminated, v = 3, 2.5. A step both terminated and truncated is a
    termination, and without a truncated entry every end is."""
    cases = {
        "truncated": (batch([1.0, 3.0], [False, True], [False, True]), 5.0),
        "terminated": (batch([1.0, 3.0], [False, True], [False, False]), 3.0),
        "no truncated entry": (batch([1.0, 3.0], [False, True]), 3.0),
    }
    both = batch([1.0, 3.0], [False, True])
    both["next", "truncated"] = torch.tensor([[False], [True]])
    both["next", "terminated"] = torch.tensor([[False], [True]])
    cases["terminated and truncated"] = (both, 3.0)
    for name, (data, largest) in cases.items():
        norm = BRCReturnNormalization(gamma=0.5, v_max=1.0)
        norm.observe(data)
        assert norm.scale.item() == pytest.approx(largest), name


def test_brc_reads_the_magnitude_of_negative_returns():
    norm = BRCReturnNormalization(gamma=0.0, v_max=2.0)  # v_i = r_i
    norm.observe(batch([-6.0, -1.0, -3.0], [False, False, True]))
    assert norm.scale.item() == 3.0  # |-6| / 2


class _Temperature(torch.nn.Module):
    """What :meth:`BRCReturnNormalization.track` reads of a TorchRL SACLoss."""

    def __init__(self, alpha: float, target_entropy: float) -> None:
        super().__init__()
        self.log_alpha = torch.nn.Parameter(torch.tensor(alpha).log())
        self.register_buffer("target_entropy", torch.tensor(target_entropy))


def test_brc_adds_half_of_sacs_entropy_bonus_and_nothing_without_a_temperature():
    """G = 8 (gamma 0.5: rewards 4, 2, 8 give v = 7, 6, 8); alpha 0.2, target entropy -3:
    (8 + 0.2 * 3 / (2 * 0.5)) / 10 = 0.86. A loss without log_alpha (DQN, TD3): 0.8."""
    data = batch([4.0, 2.0, 8.0], [False, False, True])
    norm = BRCReturnNormalization(gamma=0.5, v_max=10.0)
    norm.observe(data)
    norm.track(torch.nn.Linear(1, 1))
    assert norm.scale.item() == pytest.approx(0.8)
    norm.track(_Temperature(0.2, -3.0))
    assert norm.scale.item() == pytest.approx(0.86)
    torch.testing.assert_close(norm(data)["next", "reward"], data["next", "reward"] / 0.86)


def test_brc_passes_rewards_unscaled_until_a_positive_scale_exists():
    """No trajectory finished (the reference divides by infinity) or every finished return 0
    (it divides by 0): scale 1."""
    norm = BRCReturnNormalization(gamma=0.9, v_max=10.0)
    norm.observe(batch([5.0, 5.0], [False, False]))  # a trajectory in progress only
    assert norm.scale.item() == 1.0
    zeros = BRCReturnNormalization(gamma=0.9, v_max=10.0)
    zeros.observe(batch([0.0, 0.0], [False, True]))
    assert zeros.scale.item() == 1.0


def test_brc_refuses_a_positive_target_entropy_naming_discrete_sac():
    """A discrete SAC's target entropy is positive: (G - alpha * H / (2 (1 - gamma))) / v_max
    would fall to 0 as alpha grows (at G = 1, H = 5, gamma 0.5: 0.1 at alpha 0.18) and blow the
    rewards up, so the loss is refused before anything is set."""
    norm = BRCReturnNormalization(gamma=0.5, v_max=10.0)
    norm.observe(batch([1.0], [True]))
    with pytest.raises(ValueError, match=r"target entropy <= 0 .* got 5 .* discrete SAC"):
        norm.track(_Temperature(0.18, 5.0))
    assert norm.temperature.item() == 0.0 and norm.scale.item() == pytest.approx(0.1)


def test_brc_keeps_its_own_copy_of_a_trajectory_in_progress():
    """A collector may hand out the same tensors batch after batch: overwriting the batch
    after observe must not change the rewards of the trajectory in progress."""
    norm = BRCReturnNormalization(gamma=0.5, v_max=1.0)
    reward = torch.tensor([[4.0]], dtype=torch.float64)
    data = TensorDict({"next": {"reward": reward, "done": torch.tensor([[False]])}}, [1])
    norm.observe(data)
    reward.fill_(1000.0)
    norm.observe(batch([2.0], [True]))  # v = 2, 4 + 1 = 5
    assert norm.scale.item() == 5.0


def test_brc_leaves_nonfinite_returns_out():
    """gamma 0.5, rewards 2, inf, 3: v = inf, inf, 3, so G = 3 (the finite one)."""
    norm = BRCReturnNormalization(gamma=0.5, v_max=1.0)
    norm.observe(batch([2.0, float("inf"), 3.0], [False, False, True]))
    assert norm.scale.item() == 3.0


def test_brc_resumes_its_statistics_with_another_number_of_environments():
    """``state_dict`` carries G and the temperature; ``load_statistics`` takes them into a
    transform of other ``num_envs`` and starts new trajectories (a resumed collector does)."""
    a = BRCReturnNormalization(gamma=0.5, v_max=1.0, num_envs=2)
    a.observe(batch([[4.0, 1.0], [2.0, 9.0]], [[True, False], [False, False]]))
    a.track(_Temperature(0.5, -1.0))
    b = BRCReturnNormalization(gamma=0.5, v_max=1.0, num_envs=3)
    b.load_statistics(a.state_dict())
    assert b.ready
    assert b.scale.item() == a.scale.item() == pytest.approx(4.0 + 0.5 * 1.0 / 1.0)


def test_brc_load_statistics_drops_the_trajectories_in_progress():
    """Resumed in place (the same object, as a run that reloads its checkpoint would), the
    trajectory in progress goes: env 0's pending 100 would make G = 100.5 when it ends."""
    norm = BRCReturnNormalization(gamma=0.5, v_max=1.0, num_envs=2)
    norm.observe(batch([[100.0], [4.0]], [[False], [True]]))
    norm.load_statistics(norm.state_dict())
    norm.observe(batch([[1.0], [0.0]], [[True], [False]]))
    assert norm.scale.item() == 4.0
    kept = BRCReturnNormalization(gamma=0.5, v_max=1.0, num_envs=2)  # without it: 100.5
    kept.observe(batch([[100.0], [4.0]], [[False], [True]]))
    kept.observe(batch([[1.0], [0.0]], [[True], [False]]))
    assert kept.scale.item() == 100.5


def test_brc_leaves_the_observed_batch_as_collected():
    """A step both terminated and truncated stays so in the batch the replay buffer stores."""
    data = batch([1.0, 3.0], [False, True], [False, True])
    data["next", "terminated"] = torch.tensor([[False], [True]])
    before = data.clone()
    BRCReturnNormalization(gamma=0.5).observe(data)
    assert (data == before).all()


def test_brc_is_ready_once_a_trajectory_has_ended():
    """And a state_dict carries it both ways: loaded into a fresh transform and, loading an
    earlier state, back to not ready."""
    norm = BRCReturnNormalization(gamma=0.5)
    assert not norm.ready
    before = {k: v.clone() for k, v in norm.state_dict().items()}
    norm.observe(batch([1.0, 2.0], [False, False]))
    assert not norm.ready
    norm.observe(batch([0.0], [True]))
    assert norm.ready and SimbaV2RewardScaling(gamma=0.5).ready
    fresh = BRCReturnNormalization(gamma=0.5)
    fresh.load_state_dict(norm.state_dict())
    assert fresh.ready
    norm.load_state_dict(before)
    assert not norm.ready


def test_brc_reads_the_temperature_within_sacs_bounds():
    """TorchRL's SACLoss clamps log_alpha to [min_log_alpha, max_log_alpha] when it reads
    alpha; an optimizer step can leave the parameter outside until then."""
    loss = _Temperature(5.0, -1.0)
    loss.register_buffer("min_log_alpha", torch.tensor(0.1).log())
    loss.register_buffer("max_log_alpha", torch.tensor(2.0).log())
    norm = BRCReturnNormalization(gamma=0.5)
    norm.track(loss)
    assert norm.temperature.item() == pytest.approx(2.0)
    assert loss.log_alpha.exp().item() == pytest.approx(5.0)  # the parameter is left as it is


@pytest.mark.parametrize("cls", [SimbaV2RewardScaling, BRCReturnNormalization])
@pytest.mark.parametrize("kwargs,message", [
    ({"gamma": 1.0}, "gamma"),
    ({"gamma": 0.9, "v_max": -1.0}, "v_max"),
    ({"gamma": 0.9, "num_envs": True}, "num_envs"),
])
def test_both_scalings_refuse_bad_arguments_by_name(cls, kwargs, message):
    with pytest.raises(ValueError, match=message):
        cls(**kwargs)


def test_the_interface_itself_is_refused_naming_its_implementations():
    with pytest.raises(TypeError, match="SimbaV2RewardScaling or BRCReturnNormalization"):
        RunningRewardScaling(gamma=0.9, v_max=1.0)


def test_simba_v2_ignores_done_flags_it_does_not_read():
    """SimbaV2 reads ("next", "done") only: a truncated entry of another shape is not its
    business."""
    data = batch([1.0, 2.0], [False, True])
    data["next", "truncated"] = torch.zeros(2, 3, dtype=torch.bool)
    scaling = SimbaV2RewardScaling(gamma=0.5)
    scaling.observe(data)
    assert scaling.return_max.item() == 2.0


def test_brc_refuses_a_truncated_entry_of_another_shape_before_observing():
    norm = BRCReturnNormalization(gamma=0.5)
    data = batch([1.0, 2.0], [False, True])
    data["next", "truncated"] = torch.zeros(2, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"one truncated per transition: \('next', 'truncated'\)"):
        norm.observe(data)
    assert norm.return_max.item() == -np.inf


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA: statistics on the GPU")
def test_brc_statistics_on_the_gpu_take_batches_stored_on_the_cpu():
    data = batch([4.0, 2.0, 8.0], [False, False, True])  # collectors store on the CPU
    gpu = BRCReturnNormalization(gamma=0.5, v_max=10.0).to("cuda")
    gpu.observe(data)
    gpu.track(_Temperature(0.2, -3.0).to("cuda"))
    cpu = BRCReturnNormalization(gamma=0.5, v_max=10.0)
    cpu.observe(data)
    cpu.track(_Temperature(0.2, -3.0))
    assert gpu.scale.item() == pytest.approx(cpu.scale.item()) == pytest.approx(0.86)
    out = gpu(data.to("cuda"))
    torch.testing.assert_close(out["next", "reward"].cpu(), cpu(data)["next", "reward"])


def test_numpy_scalars_are_taken_as_the_numbers_they_are():
    """np.float32 is no Python float and np.int64 no int: both were refused, gamma with
    "must be a real number, got float32"."""
    for cls in (SimbaV2RewardScaling, BRCReturnNormalization):
        scaling = cls(gamma=np.float32(0.5), v_max=np.float32(2.0), num_envs=np.int64(2))
        assert (scaling.gamma, scaling.v_max, scaling.num_envs) == (0.5, 2.0, 2)
        assert type(scaling.num_envs) is int and type(scaling.gamma) is float
    with pytest.raises(TypeError, match="gamma must be a real number, got bool"):
        SimbaV2RewardScaling(gamma=True)


def test_brc_reads_the_target_entropy_once_per_tensor_and_alpha_every_time():
    """track runs before every update: alpha is read each time, the loss's target entropy
    (a constant buffer) only when the loss hands another tensor for it, so that the refusal's
    check is no per-update host sync."""
    loss = _Temperature(0.2, -3.0)
    norm = BRCReturnNormalization(gamma=0.5)
    norm.track(loss)
    with torch.no_grad():
        loss.log_alpha.fill_(math.log(0.4))
        loss.target_entropy.fill_(-1.0)  # the same tensor, changed in place: not read again
    norm.track(loss)
    assert norm.temperature.item() == pytest.approx(0.4)
    assert norm.target_entropy.item() == -3.0
    loss.target_entropy = torch.tensor(-2.0)  # another tensor: read (and checked)
    norm.track(loss)
    assert norm.target_entropy.item() == -2.0
