"""A sweep of V values x S seeds as one program against the same V x S runs as V separate
runs of S seeds (one per value, as V experiment cells would run them).

Both sides run in this process with the persistent compilation cache off, so every separate
run compiles its programs as a separate process would. Compile time is what XLA reports
(``jax.monitoring``: tracing, lowering and backend compile); wall is the whole run,
evaluations included. The table also checks that the swept lanes equal the separate runs'
final returns.

    python benchmarks/sweep.py                                  # TD3 + CUER, quota sweep
    python benchmarks/sweep.py --env hopper --steps 65536 --extra "env.num_envs=128 ..."
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAX_ENABLE_COMPILATION_CACHE", "false")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from cuer_jax import config as C  # noqa: E402
from cuer_jax import driver, sweep, xla_flags  # noqa: E402

xla_flags.apply()  # the training command's XLA:CPU flags

COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
_compile_seconds = [0.0]


def _listen(event: str, duration: float, **_: object) -> None:
    if event in COMPILE_EVENTS:
        _compile_seconds[0] += duration


def timed_run(config: C.TrainConfig) -> tuple[float, float, np.ndarray]:
    """(wall s, compile s, final returns [lanes]) of one run of ``config``."""
    before = _compile_seconds[0]
    t0 = time.perf_counter()
    state, history = driver.run(config)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    final = np.nanmean(np.asarray([r for _, r in history if r is not None][-1]), axis=-1)
    return wall, _compile_seconds[0] - before, final


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pendulum")
    parser.add_argument("--steps", type=int, default=6000, help="env steps per lane")
    parser.add_argument("--seeds", type=int, default=4, help="S")
    parser.add_argument("--key", default="sampler.initial_quota")
    parser.add_argument("--values", default="64,256,1024,4096", help="V values of --key")
    parser.add_argument("--extra", default="algo.hidden_sizes=[64,64] warmup_steps=1000 "
                        "log_every=1000 eval_every=3000 eval_episodes=5 tensorboard=false "
                        "progress=false", help="more overrides, space-separated")
    args = parser.parse_args()
    jax.monitoring.register_event_duration_secs_listener(_listen)
    base = [f"env={args.env}", f"seeds={args.seeds}", f"total_steps={args.steps}",
            *args.extra.split()]
    values = args.values.split(",")
    swept = C.load([*base, f"sweep.{args.key}=[{','.join(values)}]"])
    v, s = len(values), args.seeds
    print(f"# {args.env}, {args.steps} env steps per lane, {v} values of {args.key} x {s} "
          f"seeds; jax {jax.__version__} on {jax.devices()[0].device_kind}")
    wall_one, compile_one, final_one = timed_run(swept)
    walls, compiles, finals = [], [], []
    for point in sweep.points(swept):
        w, c, f = timed_run(sweep.point_config(swept, point))
        walls.append(w)
        compiles.append(c)
        finals.append(f)
    same = np.array_equal(final_one, np.concatenate(finals))
    print("| how | programs compiled | compile s | wall s | wall / one program |")
    print("|---|---|---|---|---|")
    print(f"| one program, {v * s} lanes | 1 set | {compile_one:.1f} | {wall_one:.1f} | 1.00 |")
    print(f"| {v} separate runs of {s} seeds | {v} sets | {sum(compiles):.1f} | "
          f"{sum(walls):.1f} | {sum(walls) / wall_one:.2f} |")
    print(f"# final returns of the lanes equal the separate runs': {same}")


if __name__ == "__main__":
    main()
