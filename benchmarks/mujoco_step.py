"""Where the host side of a Gymnasium MuJoCo step goes: Gymnasium's env, SyncVectorEnv, the
host loop's process pool (cuer_jax.envs.env_pool) and MuJoCo's bare C step in one thread or
several (MuJoCo's Python bindings release the GIL inside mj_step).

    python benchmarks/mujoco_step.py --env Hopper-v4 --num 1 6 18 --threads 1 4 8 16

Rows: microseconds per vector step of N envs (one action each), median of repeats.
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time
import warnings

import numpy as np


def timed(fn, steps: int, repeats: int) -> float:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        out.append((time.perf_counter() - t0) / steps)
    return statistics.median(out) * 1e6


class ThreadPool:
    """Persistent threads, each stepping a fixed slice of the envs per call (two barriers)."""

    def __init__(self, work, slices):
        self.work, self.slices = work, slices
        self.start = threading.Barrier(len(slices) + 1)
        self.end = threading.Barrier(len(slices) + 1)
        self.stop = False
        self.threads = [threading.Thread(target=self._run, args=(s,), daemon=True)
                        for s in slices]
        for t in self.threads:
            t.start()

    def _run(self, sl):
        while True:
            self.start.wait()
            if self.stop:
                return
            self.work(sl)
            self.end.wait()

    def __call__(self):
        self.start.wait()
        self.end.wait()

    def close(self):
        self.stop = True
        self.start.wait()


def measure(env_id: str, n: int, args: argparse.Namespace) -> None:
    """Print the rows of one (task, N)."""
    import gymnasium as gym
    import mujoco

    from cuer_jax.envs import env_pool, gym_env

    envs = [gym.make(env_id) for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    a = np.zeros((n, envs[0].action_space.shape[0]), np.float32)

    def row(method: str, threads: int, us: float) -> None:
        print(f"| {env_id} | {n} | {method} | {threads} | {us:.0f} | {us / n:.1f} |", flush=True)

    def gym_step() -> None:
        for e, ai in zip(envs, a, strict=True):
            _, _, term, trunc, _ = e.step(ai)
            if term or trunc:
                e.reset()

    row("gymnasium env.step", 1, timed(gym_step, args.steps, args.repeats))
    vec = gym.vector.SyncVectorEnv([lambda: gym.make(env_id)] * n, copy=False,
                                   autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    vec.reset(seed=list(range(n)))
    row("SyncVectorEnv.step", 1, timed(lambda: vec.step(a), args.steps, args.repeats))
    vec.close()
    spec = gym_env.env_spec(env_id)
    for w in args.threads:
        if w < 1 or w > n:
            continue
        pool = env_pool.EnvPool(spec, n, list(range(n)), None, w)
        pool.reset()
        row("EnvPool.step_packed (processes)", w,
            timed(lambda p=pool: p.step_packed(a), args.steps, args.repeats))
        pool.close()
    model = envs[0].unwrapped.model
    skip = envs[0].unwrapped.frame_skip
    datas = [e.unwrapped.data for e in envs]

    def raw(sl: list[int]) -> None:
        for i in sl:
            d = datas[i]
            d.ctrl[:] = a[i]
            mujoco.mj_step(model, d, nstep=skip)
            mujoco.mj_rnePostConstraint(model, d)

    row(f"mj_step(nstep={skip})", 1, timed(lambda: raw(list(range(n))), args.steps, args.repeats))
    for t in args.threads:
        if t < 2 or t > n:
            continue
        pool = ThreadPool(raw, [list(range(n))[k::t] for k in range(t)])
        row("mj_step threads", t, timed(pool, args.steps, args.repeats))
        pool.close()
    for e in envs:
        e.close()


def main() -> None:
    import gymnasium as gym
    import mujoco

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", nargs="+", default=["Hopper-v4"])
    p.add_argument("--num", type=int, nargs="+", default=[1, 6, 18])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 4, 8, 16],
                   help="thread and worker-process counts")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    print(f"# mujoco {mujoco.__version__}, gymnasium {gym.__version__}, "
          f"{len(os.sched_getaffinity(0))} CPUs, {time.strftime('%Y-%m-%d')}")
    print("| env | N | method | threads / workers | µs / vector step | µs / env step |")
    print("|---|---|---|---|---|---|")
    warnings.filterwarnings("ignore")
    for env_id in args.env:
        for n in args.num:
            measure(env_id, n, args)


if __name__ == "__main__":
    main()
