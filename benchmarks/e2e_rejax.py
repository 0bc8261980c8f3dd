"""End-to-end TD3 on brax hopper against rejax 0.1.3's TD3, same config, same process.

rejax's tuned TD3 config for brax hopper (positional backend): 128 envs, 128 gradient steps per
iteration, batch 256, 2^20 buffer, 8192 warm-up steps, 64x64 nets, policy delay 3, evaluation
of 128 episodes every 262,144 steps. Ours runs the same sizes (``train_step.PRESETS``) with
uniform and CUER replay. Both are compiled ahead of time, so compile and train time are
separate columns. With several ``--seeds`` counts every impl runs at each, and a second table
gives each impl's train wall at S seeds over its wall at the fewest, and the time per agent
(the aim: 16 vmapped seeds in at most 2x one seed's wall). Needs the ``rejax`` and
``gymnax`` packages (not a project dependency).

    python benchmarks/e2e_rejax.py                          # 1 seed, ours uniform+CUER, rejax
    python benchmarks/e2e_rejax.py --seeds 1 16 --which ours-cuer,rejax  # + seed-scaling table
    python benchmarks/e2e_rejax.py --which ours-cuer:pallas     # sampler.tree_kernel=pallas
    python benchmarks/e2e_rejax.py --which ours-cuer@iteration  # sampler.update_every=iteration
    python benchmarks/e2e_rejax.py --which ours-uniform+env.resets=every_step  # any override
    python benchmarks/e2e_rejax.py --which rejax --seeds 2 --seed-pool 16 --first-seed 4 \
        --one-at-a-time   # seeds 4 and 5 of a 16-seed reference, one after the other
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from cuer_jax import config as C
from cuer_jax import loop, xla_flags

xla_flags.apply()  # the training command's XLA:CPU flags

EVAL_EVERY = 262_144
EVAL_EPISODES = 128


def ours(sampler: str, seeds: int, total_steps: int) -> dict:
    from train_step import PRESETS, make_train, sampler_overrides  # benchmarks/ is on sys.path

    overrides = [*PRESETS["rejax_hopper"], *sampler_overrides(sampler), f"seeds={seeds}",
                 f"total_steps={total_steps}", f"eval_every={min(EVAL_EVERY, total_steps)}",
                 f"eval_episodes={EVAL_EPISODES}", "progress=false"]
    cfg = C.load(overrides)
    trainer = make_train(cfg, sampler)
    t0 = time.perf_counter()
    init = jax.jit(jax.vmap(trainer.init))
    state = init(loop.seed_keys(cfg.seed, seeds))
    warm = jax.jit(jax.vmap(trainer.warmup_chunk), donate_argnums=0).lower(state).compile()
    train = jax.jit(loop.vmap_train_chunk(trainer.train_chunk), donate_argnums=0)
    train = train.lower(state).compile()
    evaluate = jax.jit(jax.vmap(trainer.evaluate)).lower(
        state.agent, loop.seed_keys(0, seeds)).compile()
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    eval_root = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 0x5EED)
    t0 = time.perf_counter()
    steps, returns = 0, []
    while steps < cfg.total_steps:
        state, metrics = (warm if steps < cfg.warmup_steps else train)(state)
        steps += cfg.log_every
        if steps % cfg.eval_every == 0 or steps >= cfg.total_steps:
            keys = loop.eval_keys(eval_root, np.arange(seeds), steps)
            returns.append(evaluate(state.agent, keys))
    returns = np.asarray(jax.device_get(returns))  # [evals, seeds, episodes]
    train_s = time.perf_counter() - t0
    return {"impl": f"cuer_jax td3+{sampler}", "seeds": seeds, "compile_s": compile_s,
            "train_s": train_s, "env_steps": steps, "final_return": np.nanmean(returns[-1], -1)}


def rejax_config(total_steps: int) -> dict:
    """rejax 0.1.3's tuned TD3 config for brax hopper (its configs/brax/hopper.yaml)."""
    return {"env": "brax/hopper", "env_params": {"backend": "positional"},
           "actor_kwargs": {"activation": "tanh"}, "critic_kwargs": {"activation": "tanh"},
           "num_envs": 128, "buffer_size": 1_048_576, "fill_buffer": 8192, "batch_size": 256,
           "learning_rate": 0.00018789279685460533, "num_epochs": 128,
           "total_timesteps": total_steps, "eval_freq": min(EVAL_EVERY, total_steps),
           "gamma": 0.995,
           "polyak": 0.95, "max_grad_norm": 2, "exploration_noise": 0.5, "target_noise": 0.8,
           "target_noise_clip": 0.5, "policy_delay": 3, "normalize_observations": True,
           "skip_initial_evaluation": True}


def rejax_td3(seeds: int, total_steps: int, first_seed: int = 0, seed_pool: int = 0,
              one_at_a_time: bool = False):
    """Rows of rejax's TD3 on seeds ``first_seed..first_seed+seeds-1`` of the
    ``split(PRNGKey(0), seed_pool)`` set (``seed_pool`` 0: just ``seeds``), so a 16-seed
    reference made over several calls trains the same 16 agents as one call of 16. One row
    of all seeds vmapped, or with ``one_at_a_time`` one row per seed from one compiled program
    (rejax's vmapped seeds cost about as much as the same seeds one by one, and a row per seed
    lets a call cut short keep the seeds it finished)."""
    from rejax import TD3

    algo = TD3.create(**rejax_config(total_steps))
    pool = seed_pool or seeds
    keys = jax.random.split(jax.random.PRNGKey(0), pool)[first_seed:first_seed + seeds]
    groups = ([np.array([i]) for i in range(seeds)] if one_at_a_time
              else [np.arange(seeds)])
    t0 = time.perf_counter()
    train = jax.jit(jax.vmap(algo.train)).lower(keys[groups[0]]).compile()
    compile_s = time.perf_counter() - t0
    for group in groups:
        t0 = time.perf_counter()
        _, (lengths, returns) = jax.block_until_ready(train(keys[group]))
        train_s = time.perf_counter() - t0
        returns = np.asarray(returns)  # [seeds, evals, episodes]
        yield {"impl": "rejax 0.1.3 td3", "seeds": len(group), "compile_s": compile_s,
               "train_s": train_s, "env_steps": total_steps,
               "seed_indices": (first_seed + group).tolist(), "seed_pool": pool,
               "final_return": returns[:, -1].mean(-1)}
        compile_s = 0.0  # compiled once for all the groups


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--which", default="ours-uniform,ours-cuer,rejax")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1],
                        help="seed counts; each impl runs at each (vmapped)")
    parser.add_argument("--total-steps", type=int, default=1_048_576)
    parser.add_argument("--first-seed", type=int, default=0,
                        help="rejax only: start at this seed of the --seed-pool set")
    parser.add_argument("--seed-pool", type=int, default=0,
                        help="rejax only: keys are split(PRNGKey(0), POOL)[FIRST:FIRST+SEEDS]")
    parser.add_argument("--one-at-a-time", action="store_true",
                        help="rejax only: train the seeds one after another, a row each")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if min(args.seeds) < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.first_seed or args.seed_pool or args.one_at_a_time:
        if args.which != "rejax" or len(args.seeds) != 1:
            parser.error("--first-seed/--seed-pool/--one-at-a-time take one --seeds count and "
                         "--which rejax")
        if args.first_seed < 0 or args.first_seed + args.seeds[0] > (args.seed_pool or
                                                                      args.seeds[0]):
            parser.error(f"--first-seed {args.first_seed} + --seeds {args.seeds[0]} must fit "
                         f"in --seed-pool {args.seed_pool}")
    device = jax.devices()[0]
    print(f"# TD3 brax hopper (positional), {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')}, {args.total_steps} env steps\n")
    print("| impl | seeds | compile s | train s | env-steps/s (all seeds) | final return "
          "(mean over seeds; min..max) |")
    print("|---|---|---|---|---|---|")
    rows = []
    for which in args.which.split(","):
        for seeds in args.seeds:
            made = (rejax_td3(seeds, args.total_steps, args.first_seed, args.seed_pool,
                              args.one_at_a_time) if which == "rejax"
                    else [ours(which.removeprefix("ours-"), seeds, args.total_steps)])
            for row in made:
                ret = np.asarray(row["final_return"], np.float64)
                print(f"| {row['impl']} | {row['seeds']} | {row['compile_s']:.1f} | "
                      f"{row['train_s']:.1f} | "
                      f"{row['env_steps'] * row['seeds'] / row['train_s']:.0f} | "
                      f"{ret.mean():.0f} ({ret.min():.0f}..{ret.max():.0f}) |", flush=True)
                rows.append({**row, "final_return": ret.tolist(), "device": device.device_kind})
                if args.json:  # after every row: a call cut short keeps what it measured
                    with open(args.json, "w") as f:
                        json.dump(rows, f, indent=1)
    print_vs_rejax(rows)
    print_seed_scaling(rows)


def print_vs_rejax(rows: list[dict]) -> None:
    """Each of our rows against rejax's row with the same seed count."""
    rejax = {r["seeds"]: r for r in rows if r["impl"].startswith("rejax")}
    ours_rows = [r for r in rows if not r["impl"].startswith("rejax") and r["seeds"] in rejax]
    if not ours_rows:
        return
    print("\n| impl | seeds | train vs rejax | compile + train vs rejax |\n|---|---|---|---|")
    for r in ours_rows:
        ref = rejax[r["seeds"]]
        total = (r["compile_s"] + r["train_s"]) / (ref["compile_s"] + ref["train_s"])
        print(f"| {r['impl']} | {r['seeds']} | {r['train_s'] / ref['train_s']:.3f}x | "
              f"{total:.3f}x |")


def print_seed_scaling(rows: list[dict]) -> None:
    """Per impl run at several seed counts: train wall over the wall at its fewest seeds, and
    train seconds per agent."""
    impls = [i for i in dict.fromkeys(r["impl"] for r in rows)
             if len({r["seeds"] for r in rows if r["impl"] == i}) > 1]
    if not impls:
        return
    print("\n| impl | seeds | train s | vs fewest seeds | train s per agent |\n"
          "|---|---|---|---|---|")
    for impl in impls:
        mine = sorted((r for r in rows if r["impl"] == impl), key=lambda r: r["seeds"])
        for r in mine:
            print(f"| {impl} | {r['seeds']} | {r['train_s']:.1f} | "
                  f"{r['train_s'] / mine[0]['train_s']:.2f}x | "
                  f"{r['train_s'] / r['seeds']:.2f} |")


if __name__ == "__main__":
    main()
