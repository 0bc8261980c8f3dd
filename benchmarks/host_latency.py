"""The host loop's round trip, taken apart: where a training call's wait for its action goes.

    python benchmarks/host_latency.py --seeds 1 18 -- env=hopper_v4

Per lane count, ms per iteration of the training call (``host_loop.compile_host``'s
``train_step``, the same packed env output every time; no env step):

- ``blocked``: the call, waited on on the device (no copy to the host);
- ``to host``: the call and ``np.asarray`` of its action (what the host loop does);
- ``pinned out``: the same program with the action placed in pinned host memory by the
  program itself (``out_shardings`` of memory kind ``pinned_host``), then ``np.asarray``;
- ``pinned in and out``: ``compile_host(pinned=True)`` (``env.host_pinned=true``): the env
  output goes in through pinned host memory too;
- ``groups G``: the lanes split into G programs of S/G lanes, all G dispatched before any
  action is fetched (how much of the wait overlaps when several calls are in flight).

And a tiny program's round trip (numpy in, 3 numbers per lane out): plain, with its input
already on the device (no host-to-device copy), and with pinned input and output.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from host_call import BASE, per_call, prepare
from jax.sharding import SingleDeviceSharding

from cuer_jax import host_loop, xla_flags

xla_flags.apply()


def setup(seeds: int, overrides: list[str], pinned: bool = False
          ) -> tuple[host_loop.CompiledHost, object, np.ndarray]:
    """The compiled host functions for ``seeds`` lanes (``pinned``: see
    ``host_loop.compile_host``), a packed state past the warm-up's first batch, and one
    packed env output ``[S, E, 2*obs_dim+3]`` on the host."""
    fns, state, packed = prepare(seeds, overrides, pinned=pinned)
    return fns, fns.pack(state), packed


def pinned_variant(fns: host_loop.CompiledHost, packed_state: object, packed: np.ndarray):
    """``fns.train_step`` recompiled with its action output in pinned host memory."""
    device = jax.devices()[0]
    on_device = SingleDeviceSharding(device)
    pinned = on_device.with_memory_kind("pinned_host")
    state_out = jax.tree_util.tree_map(lambda _: on_device, packed_state)
    return jax.jit(fns.train_step.__wrapped__ if hasattr(fns.train_step, "__wrapped__")
                   else fns.train_step, donate_argnums=0, out_shardings=(state_out, pinned))


def measure(seeds: int, overrides: list[str], groups: list[int]) -> dict[str, object]:
    """One table row: the columns of the module docstring for ``seeds`` lanes."""
    device = jax.devices()[0]
    fns, packed_state, packed = setup(seeds, overrides)
    box = {"state": packed_state}

    def call(fn, to_host: bool):
        def go():
            box["state"], act = fn(box["state"], packed)
            (np.asarray(act) if to_host else act.block_until_ready())
        return go

    row = {"blocked": per_call(call(fns.train_step, False)),
           "to host": per_call(call(fns.train_step, True))}
    try:
        pinned_fn = pinned_variant(fns, box["state"], packed)
        row["pinned out"] = per_call(call(pinned_fn, True))
        pinned_fns, box["state"], _ = setup(seeds, overrides, pinned=True)
        row["pinned in and out"] = per_call(call(pinned_fns.train_step, True))
    except Exception as err:  # noqa: BLE001 - a platform without pinned host memory
        row["pinned out"] = row["pinned in and out"] = f"n/a ({type(err).__name__})"
    for g in groups:
        if seeds % g or seeds < g:
            row[f"groups {g}"] = "-"
            continue
        parts = [setup(seeds // g, overrides) for _ in range(g)]
        states = [p[1] for p in parts]

        def grouped(parts=parts, states=states):
            acts = []
            for k, (f, _, pk) in enumerate(parts):
                states[k], act = f.train_step(states[k], pk)
                acts.append(act)
            for act in acts:
                np.asarray(act)
        row[f"groups {g}"] = per_call(grouped)
    tiny = jax.jit(lambda p: p[..., :3] * 2.0)
    row["tiny"] = per_call(lambda: np.asarray(tiny(packed)))
    on_device = jax.device_put(packed)
    row["tiny device in"] = per_call(lambda: np.asarray(tiny(on_device)))
    try:
        pinned = SingleDeviceSharding(device, memory_kind="pinned_host")
        tiny_pinned = jax.jit(lambda p: p[..., :3] * 2.0, out_shardings=pinned)

        def tiny_in_pinned():
            np.asarray(tiny_pinned(jax.device_put(packed, pinned)))
        row["tiny pinned"] = per_call(tiny_in_pinned)
    except Exception as err:  # noqa: BLE001
        row["tiny pinned"] = f"n/a ({type(err).__name__})"
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 18])
    parser.add_argument("--groups", type=int, nargs="+", default=[2, 3])
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    device = jax.devices()[0]
    print(f"# host-loop round trip, {device.platform} ({device.device_kind}), jax "
          f"{jax.__version__}, {time.strftime('%Y-%m-%d')}; {' '.join(BASE + args.overrides)}\n")
    groups_head = " | ".join(f"groups {g}" for g in args.groups)
    print(f"| lanes | blocked | to host | pinned out | pinned in and out (env.host_pinned) | "
          f"{groups_head} | tiny round trip | tiny, input already on the device | tiny, "
          "pinned in and out |")
    print("|---|" + "---|" * (7 + len(args.groups)))
    for seeds in args.seeds:
        row = measure(seeds, args.overrides, args.groups)
        cells = [f"{v * 1e3:.3f} ms" if isinstance(v, float) else v for v in row.values()]
        print(f"| {seeds} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
