"""A peer for issue 43 goal 4: SBX's TD3 (PyPI sbx-rl, Stable-Baselines3 in JAX), one seed per
process, with the settings of benchmarks/peer_td3.py (the thesis's): 2x256 MLPs, batch 256, a
1M buffer, 25k random warm-up steps (learning_starts), one env and one gradient step per env
step (train_freq=1, gradient_steps=1), lr 3e-4, gamma 0.99, tau 0.005, policy delay 2, target
noise 0.2 clipped at 0.5, Gaussian exploration noise 0.1 (NormalActionNoise).

    python benchmarks/peer_sbx.py --steps 27000 --warmup 25000 --json /tmp/sbx.json

A callback notes the time at the warm-up's end, after ``--compile-steps`` training steps (they
compile SBX's update and policy) and at the end; prints (and with --json writes) the fields
peer_td3.py does. SB3's replay buffer is PyTorch's (on the CPU: device="cpu"); the networks and
updates are SBX's JAX.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import jax
import numpy as np
from barrier import wait_for_peers
from sbx import TD3
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--steps", type=int, default=1_000_000, help="env steps in all")
    p.add_argument("--warmup", type=int, default=25_000, help="random-action steps first")
    p.add_argument("--compile-steps", type=int, default=100,
                   help="training steps left out of the training phase's timing")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", default=None, help="write the figures here")
    p.add_argument("--barrier", default=None,
                   help="DIR:N: start learning once N processes reached it (benchmarks/peers.py)")
    return p.parse_args(argv)



class Clock(BaseCallback):
    """perf_counter at the start, after ``warmup`` and ``warmup + compile`` env steps (SB3 calls
    on_step after each env step and before that step's gradient step), and at the end; the
    critic loss SBX last recorded."""

    def __init__(self, warmup: int, compile_steps: int):
        super().__init__()
        self.marks = {warmup: "warmup_end", warmup + compile_steps: "train_start"}
        self.times: dict[str, float] = {}
        self.critic_loss = self.actor_loss = float("nan")

    def _on_training_start(self) -> None:
        self.times["start"] = time.perf_counter()

    def _on_step(self) -> bool:
        mark = self.marks.get(self.num_timesteps)
        if mark:
            self.times[mark] = time.perf_counter()
        values = self.logger.name_to_value
        if "train/critic_loss" in values:
            self.critic_loss = values["train/critic_loss"]
            self.actor_loss = values.get("train/actor_loss", self.actor_loss)
        return True

    def _on_training_end(self) -> None:
        self.times["end"] = time.perf_counter()


def main(argv=None) -> dict:
    args = parse_args(argv)
    env = gym.make(args.env)
    action_dim = env.action_space.shape[0]
    model = TD3(
        "MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000,
        learning_starts=args.warmup, batch_size=256, tau=0.005, gamma=0.99, train_freq=1,
        gradient_steps=1, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
        action_noise=NormalActionNoise(np.zeros(action_dim), 0.1 * np.ones(action_dim)),
        policy_kwargs={"net_arch": [256, 256]}, seed=args.seed, device="cpu", verbose=0)
    clock = Clock(args.warmup, args.compile_steps)
    wait_for_peers(args.barrier)
    model.learn(total_timesteps=args.steps, callback=clock)

    t = clock.times
    warm_steps = min(args.warmup, args.steps)
    train_steps = args.steps - args.warmup - args.compile_steps
    returns = [info["r"] for info in model.ep_info_buffer]
    out = {
        "peer": "sbx_td3", "env": args.env, "seed": args.seed, "steps": args.steps,
        "warmup": args.warmup, "compile_steps": args.compile_steps,
        "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
        "warmup_sps": warm_steps / (t.get("warmup_end", t["end"]) - t["start"])
        if warm_steps else None,
        "train_sps": train_steps / (t["end"] - t["train_start"])
        if "train_start" in t and train_steps > 0 else None,
        "compile_s": t["train_start"] - t["warmup_end"]
        if "train_start" in t and "warmup_end" in t else None,
        "wall_s": t["end"] - t["start"], "critic_loss": float(clock.critic_loss),
        "actor_loss": float(clock.actor_loss), "episodes": int(model._episode_num),
        "return_last10": float(np.mean(returns[-10:])) if returns else None,
    }
    print(json.dumps(out))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f)
    return out


if __name__ == "__main__":
    main()
