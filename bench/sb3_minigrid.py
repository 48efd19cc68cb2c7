"""Stable-Baselines3's PPO and DQN on a MiniGrid task: the baselines `bench.learn_minigrid` puts
in its table beside h-DQN and our flat DQN, at the same env-step budget, seed and evaluation.

PPO takes the RL Zoo's MiniGrid settings (hyperparams/ppo.yml, `minigrid-defaults`: the flat
observation, VecNormalize, 8 envs of 128 steps, minibatch 64, 10 epochs, lr 2.5e-4). The Zoo
has no MiniGrid entry for DQN; it takes the Zoo's tuned LunarLander/Acrobot settings (the
flat observation, a [256, 256] MLP, lr 6.3e-4, batch 128, buffer 50k, a target update every
250 steps, exploration over 12% of the budget down to 0.1) with one gradient step every 4 env
steps (SB3's default and the Zoo's Atari ratio; the Zoo's one a step took 3.8 minutes for
10,000 steps of DoorKey-5x5 here, beyond the bench's budget at 400,000). Greedy evaluation
as ours: 100 episodes from seed 10,000 + seed, deterministic actions, the task's own step
limit, an episode solved where it paid a reward (MiniGrid pays only for solving it). The
training curve is the share of training episodes solved, by env steps.

Needs the bench extra: pip install -e '.[bench]'.
Run: .venv/bin/python -m bench.sb3_minigrid --method ppo --env MiniGrid-DoorKey-8x8-v0
     --seed 0 --steps 400000 --out results/learn_minigrid/sb3-ppo-0
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium
import minigrid  # noqa: F401  (registers the MiniGrid ids)
import numpy as np
import torch
from minigrid.wrappers import FlatObsWrapper
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

EPISODES = 100
PPO_ZOO = {"n_steps": 128, "batch_size": 64, "gae_lambda": 0.95, "gamma": 0.99,
           "n_epochs": 10, "ent_coef": 0.0, "learning_rate": 2.5e-4, "clip_range": 0.2}
PPO_ENVS = 8
DQN_ZOO = {"learning_rate": 6.3e-4, "batch_size": 128, "buffer_size": 50_000,
           "learning_starts": 0, "gamma": 0.99, "target_update_interval": 250,
           "train_freq": 4, "gradient_steps": 1, "exploration_fraction": 0.12,
           "exploration_final_eps": 0.1, "policy_kwargs": {"net_arch": [256, 256]}}


class SolvedCurve(BaseCallback):
    """(env steps, solved) of every training episode, from the Monitor's episode records."""

    def __init__(self) -> None:
        super().__init__()
        self.points: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                self.points.append((self.num_timesteps, float(info["episode"]["r"] > 0)))
        return True


def flat_env(env_id: str) -> gymnasium.Env:
    return FlatObsWrapper(gymnasium.make(env_id))


def train(method: str, env_id: str, seed: int, steps: int) -> tuple[object, object, list]:
    torch.manual_seed(seed)
    curve = SolvedCurve()
    if method == "ppo":
        venv = VecNormalize(make_vec_env(lambda: flat_env(env_id), n_envs=PPO_ENVS, seed=seed),
                            gamma=PPO_ZOO["gamma"])
        model = PPO("MlpPolicy", venv, seed=seed, verbose=0, **PPO_ZOO)
    else:
        venv = make_vec_env(lambda: flat_env(env_id), n_envs=1, seed=seed)
        model = DQN("MlpPolicy", venv, seed=seed, verbose=0, **DQN_ZOO)
    model.learn(total_timesteps=steps, callback=curve)
    return model, venv, curve.points


def greedy(model, train_env, env_id: str, seed: int) -> tuple[float, float]:
    """(greedy success, mean return) over EPISODES episodes, the first reset seeded."""
    env = DummyVecEnv([lambda: Monitor(flat_env(env_id))])
    if isinstance(train_env, VecNormalize):  # the observation scaling learned, frozen
        env = VecNormalize(env, training=False, norm_reward=False)
        env.obs_rms = train_env.obs_rms
    env.seed(10_000 + seed)
    obs = env.reset()
    returns: list[float] = []
    for _ in range(EPISODES * 100_000):  # bounded: every episode ends at the task's limit
        action, _ = model.predict(obs, deterministic=True)
        obs, _, done, infos = env.step(action)
        if done[0]:
            returns.append(float(infos[0]["episode"]["r"]))
            if len(returns) == EPISODES:
                break
    return float(np.mean([r > 0 for r in returns])), float(np.mean(returns))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", choices=("ppo", "dqn"), required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--out", required=True, help="directory for sb3.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the bench's learners: one core for the model, one for the rest
    started = time.monotonic()
    model, venv, points = train(args.method, args.env, args.seed, args.steps)
    seconds = time.monotonic() - started
    success, mean_return = greedy(model, venv, args.env, args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sb3.json").write_text(json.dumps({
        "greedy_success": success, "mean_return": mean_return, "env_steps": args.steps,
        "seconds": seconds, "curve": [[s for s, _ in points], [v for _, v in points]],
        "settings": PPO_ZOO if args.method == "ppo" else DQN_ZOO}))
    print(f"sb3-{args.method} {args.env} seed {args.seed}: greedy success {success:.2f}, "
          f"mean return {mean_return:.3f}, {seconds / 60:.1f} min", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
