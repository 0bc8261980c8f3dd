"""Env-steps/s of the Gymnasium host loop and where its time goes, for 1 and 8 seeds, one run.

One iteration = the host steps S x E Gymnasium envs (SAME_STEP autoreset, final-obs
extraction, packing) + one jitted call for all seeds (E transitions added, G gradient steps,
sampler updates, next action), whose wall time includes waiting for the action. Timed
separately for warm-up iterations (no gradient steps) and training iterations, after
compilation; median over repeats of ``--iters`` iterations.

    python benchmarks/gym_loop.py                                  # HalfCheetah-v4, TD3, 2x256
    python benchmarks/gym_loop.py --seeds 1 8 --iters 200 -- algo=sac buffer_capacity=1000000
    python benchmarks/gym_loop.py --capacities 10000 100000 1000000   # + a 1-seed capacity table

The capacity table shows the cost of the replay layer's per-call buffer copies on XLA:CPU
(see BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
from barrier import wait_for_peers

from cuer_jax import config as C
from cuer_jax import host_loop, plan, sweep, xla_flags

xla_flags.apply()  # the training command's XLA:CPU flags

BASE = ["env=halfcheetah_v4", "algo=td3", "sampler=cuer", "batch_size=256",
        "buffer_capacity=100000", "total_steps=20000", "warmup_steps=10000",
        "log_every=5000", "eval_every=5000", "eval_episodes=1", "progress=false",
        # every pool worker evaluates (training waits), as in the earlier tables; the train
        # CLI's evaluation aside is measured on whole runs (benchmarks/run_speed.py)
        "env.host_eval_workers=0"]



def measure(seeds: int, overrides: list[str], iters: int, repeats: int,
            workers: list[str], barrier: str | None = None) -> list[dict[str, float]]:
    """Per env-pool setting (``env.host_workers``): seconds per iteration (env part, device
    part) for warm-up and training iterations, and of one evaluation. The device functions
    are compiled once for all settings."""
    cfg = C.load([*BASE, f"seeds={seeds}", *overrides])
    groups = host_loop.lane_groups(plan.make(cfg))  # one per sampler of sweep.sampler.name
    trainer = groups.trainers[0]
    pinned, overlap = host_loop.transfer_modes(cfg)
    fns = host_loop.compile_host(groups, host_loop.state_template(plan.make(cfg), groups),
                                 pinned=pinned, overlap=overlap)
    s, e = sweep.num_lanes(cfg), cfg.env.num_envs
    rows = []
    for w in workers:
        run_cfg = C.load([*BASE, f"seeds={seeds}", *overrides, f"env.host_workers={w}"])
        run_plan = plan.make(run_cfg)
        envs, eval_envs = host_loop.make_envs(run_plan, trainer.spec)
        out: dict[str, float] = {"workers": getattr(envs, "workers", 0)}
        try:
            state, action = host_loop.start(run_plan, fns, envs, trainer.agent)
            # Fill the buffer past batch_size with warm-up steps (compiles the warm-up call).
            fill = max(cfg.batch_size // e + 1, iters)
            state, action, _, _ = host_loop.iterate(fns, False, state, action, envs, fill, s, e)
            state, action, _, _ = host_loop.iterate(fns, True, state, action, envs, 2, s, e)
            wait_for_peers(barrier)
            for phase, learn in (("warmup", False), ("train", True)):
                state, action, _, _ = host_loop.iterate(fns, learn, state, action, envs, 2, s, e)
                env_times, device_times = [], []
                for _ in range(repeats):  # the state is donated: each repeat continues the run
                    state, action, env_s, device_s = host_loop.iterate(
                        fns, learn, state, action, envs, iters, s, e)
                    env_times.append(env_s)
                    device_times.append(device_s)
                out[f"{phase}_env"] = statistics.median(env_times) / iters
                out[f"{phase}_device"] = statistics.median(device_times) / iters
            host_loop.evaluate(trainer.agent, state.agent, eval_envs, run_plan, 0)  # compiles
            t0 = time.perf_counter()
            _, steps = host_loop.evaluate(trainer.agent, state.agent, eval_envs, run_plan, 0)
            out["eval"] = time.perf_counter() - t0
            # A barely trained policy falls within tens of steps: the evaluation of one whose
            # episodes all run to the time limit, scaled from the cost per policy step.
            out["eval_full"] = out["eval"] / steps * trainer.spec.episode_length
        finally:
            envs.close()
            eval_envs.close()
        out["env_steps_per_iter"], out["lanes"] = s * e, s
        rows.append(out)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--iters", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", nargs="+", default=["null"],
                        help="env.host_workers settings to time (0: in process; null: auto)")
    parser.add_argument("--barrier", default=None,
                        help="DIR:N: start timing once N processes have compiled (peers)")
    parser.add_argument("--capacities", type=int, nargs="*", default=[],
                        help="also time 1-seed training iterations at these buffer capacities")
    parser.add_argument("--capacity-iters", type=int, default=20)
    parser.add_argument("overrides", nargs="*", help="config overrides, e.g. algo=sac")
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"# Gymnasium host loop, {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')}; {args.iters} iterations x "
          f"{args.repeats} (median); config: {' '.join(BASE + args.overrides)}\n")
    print("| lanes | env workers | phase | env-steps/s | ms / iteration | env step (host) | "
          "jitted call | env share | one evaluation (measured) | one evaluation (full-length "
          "episodes) | its share (every 5,000) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for seeds in args.seeds:
        for r in measure(seeds, args.overrides, args.iters, args.repeats, args.workers,
                         args.barrier):
            for phase in ("warmup", "train"):
                env_s, dev_s = r[f"{phase}_env"], r[f"{phase}_device"]
                total = env_s + dev_s
                share = r["eval_full"] / (r["eval_full"] + 5000 * total)
                print(f"| {r['lanes']} | {r['workers']} | {phase} | "
                      f"{r['env_steps_per_iter'] / total:.0f} | {total * 1e3:.3f} | "
                      f"{env_s * 1e3:.3f} ms | {dev_s * 1e3:.3f} ms | "
                      f"{100 * env_s / total:.0f}% | {r['eval']:.2f} s | {r['eval_full']:.2f} s | "
                      f"{100 * share:.0f}% |",
                      flush=True)
    if args.capacities:
        print("\n| buffer_capacity | ms / training iteration (1 seed) | env step | jitted call |")
        print("|---|---|---|---|")
    for capacity in args.capacities:
        r = measure(1, [*args.overrides, f"buffer_capacity={capacity}"], args.capacity_iters, 1,
                    ["0"])[0]
        print(f"| {capacity} | {(r['train_env'] + r['train_device']) * 1e3:.1f} | "
              f"{r['train_env'] * 1e3:.2f} ms | {r['train_device'] * 1e3:.1f} ms |", flush=True)
    print("\nenv step (host): the train envs' step (in process, or the env pool's worker "
          "processes) + final-obs extraction + packing; jitted call: the vmapped jitted step "
          "incl. the wait for the action; one evaluation: eval_episodes per lane, as measured "
          "and scaled to episodes that all run to the time limit.")


if __name__ == "__main__":
    main()
