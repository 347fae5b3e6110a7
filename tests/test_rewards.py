"""SimbaV2's reward scaling against an independent computation of its statistics: the running
discounted return by a plain loop, its variance from raw moments (not the parallel merge the
transform uses), the divisor's two branches, episode resets, resumption, and the recipe path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_ahl.rewards import SimbaV2RewardScaling


def batch(reward, done) -> TensorDict:
    reward = torch.as_tensor(reward, dtype=torch.float32)
    done = torch.as_tensor(done, dtype=torch.bool)
    return TensorDict(
        {"next": {"reward": reward.unsqueeze(-1), "done": done.unsqueeze(-1)}}, reward.shape
    )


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
