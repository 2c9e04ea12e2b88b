"""The baseline agent's network under Stable-Baselines3's DQN, for a side-by-side speed benchmark.

``cerlla bench sb3`` trains the same :class:`~cerlla.baseline.model.BabyAIQNetwork`
(GRU instruction encoder) on the same tasks with both loops, at the same settings
(16 rooms, 4 environment steps per update, batch 64, Adam, Huber loss, Polyak target
with tau 0.01, gradient norm clipped at 10, gamma 0.9), and reports updates and
environment steps per second of each:

- **cerlla** (:class:`~cerlla.baseline.train.BaselineTrainer`): the batched twin in
  symbolic mode, replay of ``(7, 7)`` cell codes, the network's cell-code path
  (:meth:`BabyAIQNetwork.from_codes`: the same values as on rendered frames), double DQN.
- **Stable-Baselines3** (``stable_baselines3.DQN``, as a user would set it up): 16
  ``cerlla/PickUpObject-v0`` Gymnasium environments in a ``DummyVecEnv``, each frame
  rendered by Minigrid and replayed as pixels, the network on those pixels
  (:class:`BabyAIExtractor`), SB3's own DQN update (a max over the target's values,
  one forward pass fewer than double DQN).

Stable-Baselines3 is an optional extra: ``pip install -e '.[sb3]'``.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from cerlla.baseline.encoders import make_encoder
from cerlla.baseline.model import BabyAIQNetwork
from cerlla.baseline.train import BaselineConfig
from cerlla.domain.families import family_tasks
from cerlla.domain.tasks import Task
from cerlla.timing import median_seconds

SB3_INSTALL = "pip install -e '.[sb3]'  (or: pip install stable-baselines3==2.9.2)"


def require_sb3():
    """The ``stable_baselines3`` module, or an error that says how to install it."""
    try:
        import stable_baselines3
    except ImportError as error:
        raise ImportError(f"the SB3 benchmark needs Stable-Baselines3: {SB3_INSTALL}") from error
    return stable_baselines3


class TaskIndexObservation(gym.ObservationWrapper):
    """A ``PickUpObjectEnv`` observation as ``{"image": (56, 56, 3) uint8, "task": int}``: the
    mission as its index into ``tasks`` (what the network's instruction encoder takes)."""

    def __init__(self, env: gym.Env, tasks: Sequence[Task]):
        super().__init__(env)
        self.index = {t.instruction: k for k, t in enumerate(tasks)}
        image = env.observation_space["image"]                          # type: ignore[index]
        self.observation_space = spaces.Dict({"image": image, "task": spaces.Discrete(len(tasks))})

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        return {"image": observation["image"], "task": self.index[observation["mission"]]}


def make_env(tasks: Sequence[Task]) -> gym.Env:
    """One ``cerlla/PickUpObject-v0`` room over ``tasks`` (each episode's task drawn uniformly),
    observed as :class:`TaskIndexObservation`."""
    return TaskIndexObservation(gym.make("cerlla/PickUpObject-v0", tasks=tuple(tasks)), tasks)


def make_extractor_class():
    """:class:`BabyAIExtractor`, built on SB3's ``BaseFeaturesExtractor`` (imported only here)."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class BabyAIExtractor(BaseFeaturesExtractor):
        """The whole :class:`BabyAIQNetwork` as SB3's features extractor: its "features" are the
        ``(B, 7)`` action values (the policy's own head is an identity, :func:`make_policy_class`).

        SB3 hands it ``{"image": (B, 3, 56, 56) float in [0, 1], "task": (B, n_tasks) one-hot}``
        (its ``VecTransposeImage`` and ``preprocess_obs``)."""

        def __init__(self, observation_space: spaces.Dict, instructions: Sequence[str], channels: int):
            super().__init__(observation_space, features_dim=7)
            self.network = BabyAIQNetwork(make_encoder("gru", instructions), channels)

        def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
            net = self.network
            task = observations["task"].flatten(1).argmax(1)            # one-hot, (B, n) or (B, 1, n)
            return net.values(net.image_conv[0](observations["image"]), net.encoder(task))

    return BabyAIExtractor


def make_policy_class():
    """SB3's ``DQNPolicy`` whose Q-network is :class:`BabyAIExtractor` alone (no MLP after it)."""
    from stable_baselines3.dqn.policies import DQNPolicy

    class BabyAIDQNPolicy(DQNPolicy):
        def make_q_net(self):
            q_net = super().make_q_net()
            q_net.q_net = nn.Identity()                  # the extractor already gives the 7 values
            return q_net

    return BabyAIDQNPolicy


def sb3_dqn(tasks: Sequence[Task], cfg: BaselineConfig):
    """SB3's DQN over ``cfg.num_envs`` rooms with the baseline's network (GRU encoder) and
    ``cfg``'s settings (``channels``, ``seed``, replay, batch, updates per step, Adam, gamma, tau)."""
    require_sb3()
    from stable_baselines3 import DQN
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: make_env(tasks) for _ in range(cfg.num_envs)])
    env.seed(cfg.seed)
    instructions = [t.instruction for t in tasks]
    with warnings.catch_warnings():      # its note that the target moves once per step of all rooms: as meant
        warnings.filterwarnings("ignore", message="The number of environments used is greater")
        return DQN(make_policy_class(), env, learning_rate=cfg.lr, buffer_size=cfg.buffer_size,
                   learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, tau=cfg.target_tau,
                   gamma=cfg.gamma, train_freq=1, target_update_interval=1,
                   gradient_steps=cfg.num_envs // cfg.steps_per_update, exploration_fraction=0.5,
                   optimize_memory_usage=False, max_grad_norm=10.0, seed=cfg.seed, verbose=0, device="cpu",
                   policy_kwargs={"features_extractor_class": make_extractor_class(), "net_arch": [],
                                  "features_extractor_kwargs": {"instructions": instructions,
                                                                "channels": cfg.channels},
                                  "optimizer_class": torch.optim.Adam})


def bench_against_sb3(family: str = "paper", channels: int = 32, env_steps: int = 4_096,
                      learning_starts: int = 1_024, seed: int = 0) -> dict:
    """Both loops on every task of ``family`` (a name or task file, as ``cerlla train-baseline``):
    ``learning_starts`` environment steps of acting first (untimed), then ``env_steps`` more
    timed, acting and updating as in training (one update per 4 steps), then 20 updates alone,
    timed.  Returns ``{"cerlla": ..., "sb3": ..., "ratio": ..., "network_floor_ms": ...,
    "ceiling": ...}``: each side's ``updates``, ``seconds``, ``updates_per_s`` and ``env_steps_per_s``
    of the loop, and ``update_ms`` (median of one update alone); the ratios are cerlla's over SB3's;
    :func:`network_floor`'s median, and SB3's update over it (the most an update of any loop with
    this network could gain on SB3's)."""
    import tempfile

    from cerlla.baseline.train import BaselineTrainer

    scratch = tempfile.TemporaryDirectory()
    cfg = BaselineConfig(encoder="gru", family=family, channels=channels, seed=seed, out=scratch.name,
                         buffer_size=20_000, learning_starts=learning_starts)
    model = sb3_dqn(family_tasks(family), cfg)
    model.learn(learning_starts)                                    # fills the replay; no update yet
    updates, start = model._n_updates, time.perf_counter()
    model.learn(env_steps, reset_num_timesteps=False)
    sb3_seconds, sb3_updates = time.perf_counter() - start, model._n_updates - updates
    model.policy.set_training_mode(True)
    sb3_update_ms = 1000 * median_seconds(lambda: model.train(gradient_steps=1, batch_size=cfg.batch_size), 20)

    with scratch:
        trainer = BaselineTrainer(cfg)
        for _ in range(learning_starts // cfg.num_envs):
            trainer.collect()
        start, first = time.perf_counter(), trainer.updates
        for _ in range(env_steps // cfg.num_envs):
            trainer.collect()
            for _ in range(cfg.num_envs // cfg.steps_per_update):
                trainer.update()
        ours_seconds, ours_updates = time.perf_counter() - start, trainer.updates - first
        ours_update_ms = 1000 * median_seconds(trainer.update, 20)
        floor_ms = 1000 * median_seconds(network_floor(trainer), 20)

    def figures(x: float) -> float:
        return float(f"{x:.3g}")                                    # 3 significant figures

    def side(updates: int, seconds: float, update_ms: float) -> dict:
        return {"updates": updates, "seconds": figures(seconds), "updates_per_s": figures(updates / seconds),
                "env_steps_per_s": figures(env_steps / seconds), "update_ms": figures(update_ms)}

    ours, sb3 = side(ours_updates, ours_seconds, ours_update_ms), side(sb3_updates, sb3_seconds, sb3_update_ms)
    return {"family": family, "channels": channels, "env_steps": env_steps, "num_envs": cfg.num_envs, "batch": cfg.batch_size,
            "threads": torch.get_num_threads(), "cerlla": ours, "sb3": sb3,
            "ratio": {"updates_per_s": figures(ours_updates / ours_seconds / (sb3_updates / sb3_seconds)),
                      "update_ms": figures(sb3_update_ms / ours_update_ms)},
            "network_floor_ms": figures(floor_ms), "ceiling": {"update_ms": figures(sb3_update_ms / floor_ms)}}


def network_floor(trainer) -> Callable[[], None]:
    """The least any DQN update with ``trainer``'s network does, on one replayed batch of its
    size: the target's values of the next states (a forward pass, no gradient) and the online
    values of the states, forward and backward; no optimizer step.  SB3's update over this floor
    bounds what any loop with the same network can gain on it per update (``ceiling``)."""
    batch = trainer.replay.sample(np.random.default_rng(0), trainer.cfg.batch_size)   # the trainer's rng untouched
    task = torch.from_numpy(batch["task"])

    def floor() -> None:
        with torch.no_grad():
            trainer.values(trainer.target, batch["next_obs"], trainer.target.encoder(task))
        trainer.values(trainer.online, batch["obs"], trainer.online.encoder(task)).sum().backward()

    return floor
