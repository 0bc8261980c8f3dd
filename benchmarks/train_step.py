"""Time per training iteration for uniform, PER and CUER on the same config, in one run.

One iteration = E env steps + storage add + G gradient steps (sample, gather, TD3/SAC update,
sampler update), inside the jitted, vmapped chunk the trainer uses. Reports env-steps/s,
gradient-steps/s and each sampler's time relative to the first row (median of repeats). The
``env+storage`` row times a warm-up chunk (random actions, same env steps and writes, no
gradient steps): what is left of a row's time is learning and sampling.

    python benchmarks/train_step.py                                  # pendulum, TD3, 2x256, 1M
    python benchmarks/train_step.py algo=sac buffer_capacity=100000 env.num_envs=4 grad_steps=4
    python benchmarks/train_step.py --preset rejax_hopper            # rejax's tuned TD3 config

Flags (before the Hydra overrides): ``--preset NAME``, ``--samplers a,b,c`` (each
``name[:kernel][/arity][@mode]``: ``cuer:pallas`` sets ``sampler.tree_kernel``, ``cuer/32``
``sampler.arity``, ``@iteration`` ``sampler.update_every=iteration``, and ``@interleaved``
gives the sampler the sequential step plan, so each gradient step samples, then updates the
sampler, in the update loop; ``@conditional`` and ``@static`` pick the update loop's form for
a start phase known only at run time (one loop branching on the phase, CPU's default; a static
phase in every step, a GPU's); ``+KEY=VALUE`` adds an override to that row only, e.g.
``uniform+env.resets=every_step``), ``--repeats R``, ``--profile`` (also trace one timed chunk
per sampler and print where its device time goes, grouped by named scope: ``profile_step.py``;
the compiled HLO is read from an XLA dump, so nothing is compiled twice). On a GPU
``--profile`` turns XLA's command buffers off: jax 0.11 runs whole loops as one CUDA graph,
and a trace then names graphs, not the HLO ops in them, so the timings of a profiled run are
without command buffers.
"""

from __future__ import annotations

import argparse
import glob
import os
import statistics
import tempfile
import time

import jax

from cuer_jax import config as C
from cuer_jax import learner, loop, xla_flags

xla_flags.apply()  # the training command's XLA:CPU flags

BASE = ["total_steps=4000", "warmup_steps=1000", "log_every=1000", "eval_every=1000",
        "eval_episodes=1", "buffer_capacity=1000000", "progress=false"]

# rejax 0.1.3's tuned TD3 on brax hopper (configs/brax/hopper.yaml there): 128 envs, 128
# gradient steps per iteration, batch 256, 2^20 buffer, 64x64 nets, policy delay 3.
# A chunk is 64 iterations (8192 env steps, 8192 gradient steps).
PRESETS = {
    "rejax_hopper": ["env=hopper", "env.backend=positional", "env.num_envs=128",
                     "grad_steps=128", "batch_size=256", "buffer_capacity=1048576",
                     "algo.hidden_sizes=[64,64]", "algo.policy_delay=3",
                     "algo.actor_lr=1.8789e-4", "algo.critic_lr=1.8789e-4", "algo.gamma=0.995",
                     "algo.exploration_noise=0.5", "algo.policy_noise=0.8",
                     "log_every=8192", "warmup_steps=8192", "eval_every=8192",
                     "total_steps=65536"],
}


def sampler_overrides(spec: str) -> list[str]:
    """``"cuer"``, ``"cuer:pallas"``, ``"cuer/16"``, ``"cuer@iteration"`` (sampler, its
    ``tree_kernel``, its arity, ``sampler.update_every=iteration``; other ``@mode``
    suffixes are ``make_train``'s) as overrides; ``+KEY=VALUE`` parts are passed on as
    they are (``"uniform+env.resets=every_step"``)."""
    spec, *extra = spec.split("+")
    spec, _, mode = spec.partition("@")
    spec, _, arity = spec.partition("/")
    name, _, kernel = spec.partition(":")
    return [f"sampler={name}", *([f"sampler.tree_kernel={kernel}"] if kernel else []),
            *([f"sampler.arity={arity}"] if arity else []),
            *(["sampler.update_every=iteration"] if mode == "iteration" else []), *extra]


def make_train(cfg, spec: str):
    """``loop.make_train``; a ``@interleaved`` spec builds the sampler with the sequential
    step plan (the update loop then samples, then updates the sampler, every gradient
    step)."""
    mode = spec.split("+")[0].partition("@")[2]
    if mode not in ("", "interleaved", "iteration", "conditional", "static"):
        raise SystemExit(f"unknown sampler mode @{mode} in {spec!r}: @interleaved, "
                         "@iteration, @conditional or @static")
    if mode in ("", "iteration"):
        return loop.make_train(cfg)
    if mode == "interleaved":
        build = loop.build_sampler
        loop.build_sampler = lambda config: build(config)._replace(plan=None)
        try:
            return loop.make_train(cfg)
        finally:
            loop.build_sampler = build
    # @conditional / @static: the update loop's form for a run-time start phase
    # (learner.conditional_phase), whatever the backend's default.
    default = learner.conditional_phase
    learner.conditional_phase = lambda: mode == "conditional"
    try:
        return loop.make_train(cfg)
    finally:
        learner.conditional_phase = default


def time_chunk(fns, state, chunk: str, repeats: int):
    fn = getattr(fns, chunk)
    state, metrics = fn(state)  # compile + warm
    jax.block_until_ready(metrics)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = fn(state)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    return state, statistics.median(times)


def dumped_hlo(dump_dir: str) -> str:
    """The newest optimised HLO text of a train chunk in an XLA dump folder."""
    files = glob.glob(os.path.join(dump_dir, "*seeds_chunk*after_optimizations.txt"))
    with open(max(files, key=os.path.getmtime)) as f:
        return f.read()


def time_sampler(sampler: str, overrides: list[str], repeats: int, env_only: bool,
                 dump_dir: str | None = None):
    cfg = C.load([*BASE, *overrides, *sampler_overrides(sampler)])  # the row's own win
    trainer = make_train(cfg, sampler)
    fns = loop.compile_trainer(trainer)
    state = fns.init(loop.seed_keys(0, cfg.seeds))
    t0 = time.perf_counter()
    state, metrics = fns.warmup_chunk(state)
    jax.block_until_ready(metrics)
    warm_compile = time.perf_counter() - t0
    env_seconds = None
    if env_only:
        state, env_seconds = time_chunk(fns, state, "warmup_chunk", repeats)
    t0 = time.perf_counter()
    state, metrics = fns.train_chunk(state)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    state, seconds = time_chunk(fns, state, "train_chunk", repeats)
    n = trainer.iters_per_chunk
    prof = None
    if dump_dir:
        import profile_step

        names = profile_step.op_names(dumped_hlo(dump_dir))
        state, path, wall = profile_step.trace_chunk(fns.train_chunk, state)
        prof = {"sampler": sampler, "iters": n, "wall_us": wall * 1e6,
                **profile_step.group(path, names)}
    return (seconds / n, (env_seconds / n if env_seconds else None), cfg,
            compile_s + warm_compile, prof)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None)
    parser.add_argument("--samplers", default="uniform,per,cuer")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile", action="store_true")
    args, overrides = parser.parse_known_args()
    dump_dir = None
    if args.profile:  # before the backend starts: XLA reads its flags once
        dump_dir = tempfile.mkdtemp(prefix="cuer_hlo_")
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_dump_to={dump_dir}"
                                   " --xla_dump_hlo_as_text --xla_dump_hlo_module_re=.*chunk.*"
                                   " --xla_gpu_enable_command_buffer=")
    overrides = [*(PRESETS[args.preset] if args.preset else []), *overrides]
    device = jax.devices()[0]
    print(f"# train iteration, {device.platform} ({device.device_kind}), jax {jax.__version__}, "
          f"{time.strftime('%Y-%m-%d')}"
          f"{' (profiled: command buffers off)' if args.profile else ''}; "
          f"overrides: {' '.join(BASE + overrides)}\n")
    samplers = args.samplers.split(",")
    # Ratios are against the first row (uniform by default; --samplers may put another first),
    # so the header names it.
    print(f"| sampler | ms / iteration | env-steps/s | grad-steps/s | vs {samplers[0]} "
          "| compile s |")
    print("|---|---|---|---|---|---|")
    base, profiles = None, []
    for i, sampler in enumerate(samplers):
        seconds, env_seconds, cfg, compile_s, prof = time_sampler(
            sampler, overrides, args.repeats, env_only=i == 0, dump_dir=dump_dir)
        profiles += [prof] if prof else []
        if env_seconds is not None:
            print(f"| env+storage only | {env_seconds * 1e3:.2f} | "
                  f"{cfg.env.num_envs * cfg.seeds / env_seconds:.0f} | - | - | - |")
        base = base or seconds
        env_sps = cfg.env.num_envs * cfg.seeds / seconds
        grad_sps = cfg.grad_steps * cfg.seeds / seconds
        print(f"| {sampler} | {seconds * 1e3:.2f} | {env_sps:.0f} | {grad_sps:.0f} | "
              f"{seconds / base:.3f}x | {compile_s:.1f} |", flush=True)
    if profiles:
        import profile_step

        print("\n# one traced chunk per sampler, device time by named scope\n")
        profile_step.print_tables(profiles)


if __name__ == "__main__":
    main()
