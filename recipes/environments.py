"""The environments of the recipes, with the preprocessing each kind needs.

Kinds (``env.kind``): ``gym`` (CartPole, Pendulum, Gymnasium MuJoCo v5), ``minatar`` (Young &
Tian 2019, through its gymnasium registration), ``atari`` (ALE through ale-py, with the DQN
protocol of Mnih et al. 2015: up to 30 no-op starts, a lost life terminal for the value target
in training, no sticky actions unless ``env.sticky_actions=0.25`` asks for Machado et al. 2018's)
and ``dmc`` (DMControl through TorchRL's ``DMControlEnv``).
"""

from __future__ import annotations

import warnings

import torch
from omegaconf import DictConfig
from torchrl.envs import (
    CatFrames,
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    DTypeCastTransform,
    EndOfLifeTransform,
    EnvBase,
    GymEnv,
    GymWrapper,
    InitTracker,
    PermuteTransform,
    RewardClipping,
    RewardScaling,
    RewardSum,
    StepCounter,
    TransformedEnv,
    UnsqueezeTransform,
)

ENV_KINDS = ("gym", "dmc", "minatar", "atari")


def _mujoco_warning(message: str) -> None:
    warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def route_mujoco_warnings() -> None:
    """MuJoCo's warnings (DMControl's models compile with a deprecated attribute) go through
    Python's ``warnings`` instead of MuJoCo's default handler, which appends them to
    ``MUJOCO_LOG.TXT`` in the working directory (a SLURM job's submit directory, the user's
    checkout). Set for the process that builds the environment (each worker process builds its
    own); a no-op without MuJoCo."""
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is not _mujoco_warning:
        mujoco.set_mju_user_warning(_mujoco_warning)


def _atari_base(cfg_env: DictConfig) -> EnvBase:
    import ale_py
    import gymnasium as gym
    from gymnasium.wrappers import AtariPreprocessing

    gym.register_envs(ale_py)
    # ALE does no frame skipping itself; AtariPreprocessing skips 4 frames and max-pools the last
    # two, takes up to 30 no-op starts, converts to 84x84 grayscale (Mnih et al. 2015)
    env = gym.make(
        f"ALE/{cfg_env.name}-v5",
        frameskip=1,
        repeat_action_probability=cfg_env.sticky_actions,
        full_action_space=False,
    )
    env = AtariPreprocessing(
        env,
        noop_max=30,
        frame_skip=cfg_env.frame_skip,
        screen_size=84,
        grayscale_obs=True,
        scale_obs=False,
    )
    return GymWrapper(env, categorical_action_encoding=False)


def make_env(cfg: DictConfig, *, train: bool, device: torch.device | str = "cpu") -> EnvBase:
    """The environment of ``cfg.env`` with its preprocessing.

    ``env.max_episode_steps`` is the episode's step limit: it replaces Gymnasium's registered
    one (``gym``, ``minatar``) and shortens the environment's own where that is longer (Atari's
    108,000 frames, DMControl's 1,000 steps cannot be extended).

    Kinds: ``gym`` (CartPole, Pendulum, Gymnasium MuJoCo v5), ``atari`` (ALE through ale-py),
    ``minatar`` (MinAtar through its gymnasium registration), ``dmc`` (DMControl). Training
    environments get the reward transforms (``env.reward_scale``; clipping and end-of-life for
    Atari); evaluation environments report raw episode returns.
    """
    e = cfg.env
    transforms: list = []
    # Gymnasium's registered time limit replaced by env.max_episode_steps (StepCounter below
    # could only shorten episodes: Pendulum's 200 steps stayed 200 at max_episode_steps=500)
    limit = {"max_episode_steps": int(e.max_episode_steps)} if e.get("max_episode_steps") else {}
    if e.kind == "gym":
        base = GymEnv(e.name, device=device, **limit)
        route_mujoco_warnings()  # Gymnasium's MuJoCo tasks
        transforms += [DoubleToFloat()]
    elif e.kind == "dmc":
        base = DMControlEnv(e.domain, e.task, device=device)
        route_mujoco_warnings()  # after dm_control's import, which sets its own handler
        keys = [k for k in base.observation_spec.keys() if k != "observation"]
        transforms += [CatTensors(in_keys=keys, out_key="observation"), DoubleToFloat()]
    elif e.kind == "minatar":
        import gymnasium as gym
        from minatar import gym as minatar_gym

        if f"MinAtar/{e.name}-v1" not in gym.registry:
            minatar_gym.register_envs()
        base = GymWrapper(
            gym.make(f"MinAtar/{e.name}-v1", **limit),
            categorical_action_encoding=False,
            device=device,
        )
        transforms += [
            DTypeCastTransform(torch.bool, torch.float32, in_keys=["observation"]),
            PermuteTransform((-1, -3, -2), in_keys=["observation"]),  # HWC -> CHW
        ]
    elif e.kind == "atari":
        base = _atari_base(e)
        # frames stay uint8 (a quarter of the replay memory); the network scales them
        transforms += [
            UnsqueezeTransform(-3, in_keys=["observation"]),
            CatFrames(N=4, dim=-3, in_keys=["observation"]),
        ]
        if train:
            # a lost life or a real termination ends the value target; a time-limit
            # truncation (ALE's 108,000 frames) does not: bootstrapping continues past it
            transforms.append(EndOfLifeTransform(done_key="terminated"))
            if e.clip_rewards:
                transforms.append(RewardClipping(-1.0, 1.0))
    else:
        raise ValueError(f"env.kind={e.kind} is unknown; valid choices: {', '.join(ENV_KINDS)}")
    transforms += [InitTracker(), StepCounter(max_steps=e.get("max_episode_steps"))]
    if train and e.reward_scale != 1.0:
        transforms.append(RewardScaling(loc=0.0, scale=float(e.reward_scale)))
    transforms.append(RewardSum())
    return TransformedEnv(base, Compose(*transforms))
