#!/usr/bin/env bash
# Fetch the wheels that gpu_suite.sh installs on a GPU machine without internet access whose
# Python has jax 0.11.2 with CUDA, numpy, scipy, pillow, packaging, matplotlib and PyTorch, but
# not brax, mujoco, rejax, gymnax or hydra (flax/optax/chex come too, at the versions the CPU
# tests use); only what the benchmarks import (orbax-checkpoint and tensorboardX for the
# training CLI, Box2D for LunarLander, but not tensorstore, matplotlib, PyTorch or jax, which
# that machine has; gpu_suite.sh stubs gymnax's seaborn import, and matplotlib's where it is
# missing). Three folders, all ignored by git:
#   .whl/        ~38 MB: MuJoCo, Gymnasium, Box2D, flax, Hydra, orbax, ... (every stage; alone
#                it serves the Gymnasium stages: gym_*, study, host_call*, host_latency,
#                mujoco_step, pinned_abort; and the tree kernels': gputree, drawcheck, sumtree*)
#   .whl-brax/   ~8 MB: brax, MuJoCo MJX, trimesh, for the stages on brax's envs (trainstep,
#                profile, phase_loop, env, e2e*, fidelity*, sweep, paper_feasibility)
#   .whl-peers/  ~8 MB: rejax, gymnax, distrax, tfp-nightly, SBX, Stable-Baselines3, for the
#                stages that run the peers (e2e*, fidelity_rejax*, peers)
# A device whose working-tree limit is tight takes only the folders its stages need. Run once per
# checkout, from the repo root, on a machine with internet access:
#   bash benchmarks/device_wheels.sh
# then copy the checkout with those folders to the GPU machine and run benchmarks/gpu_suite.sh
# there.
set -euo pipefail
mkdir -p .git/info
for d in /.whl/ /.whl-brax/ /.whl-peers/; do grep -qx "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude; done
tmp=$(mktemp -d)
plat=()
for p in manylinux_2_35_x86_64 manylinux_2_34_x86_64 manylinux_2_31_x86_64 manylinux_2_28_x86_64 \
         manylinux_2_27_x86_64 manylinux_2_24_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 \
         manylinux1_x86_64; do plat+=(--platform "$p"); done
# antlr4 4.9.3 (hydra-core 1.3's pin) is published as a source archive only: build its wheel.
python3 -m pip wheel -q --no-deps -w "$tmp" antlr4-python3-runtime==4.9.3
# Versions: those the CPU tests run with (jax 0.11.2 matches the GPU machine's jax, so every
# dependency resolves against it); --no-deps below keeps one version of each.
python3 -m pip download -q --only-binary=:all: --python-version 3.12 --implementation cp \
  "${plat[@]}" -f "$tmp" -d "$tmp" jax==0.11.2 jaxlib==0.11.2 brax==0.14.2 mujoco==3.17.0 \
  mujoco-mjx==3.17.0 flax==0.12.8 optax==0.2.9 chex==0.1.92 flashbax==0.1.3 rejax==0.1.3 \
  gymnax==0.0.9 hydra-core==1.3.8 omegaconf==2.3.1 orbax-checkpoint==0.12.13 tensorboardx==2.6.5 \
  rich tqdm
# SBX's TD3, a peer of issue 43 (benchmarks/peer_sbx.py): sbx-rl and Stable-Baselines3 alone
# (~250 kB). Resolving their dependencies would fetch PyTorch, which that machine has; SBX's
# jax, flax, optax, tfp-nightly and SB3's gymnasium and cloudpickle come above, and SB3 imports
# pandas and matplotlib only inside its plotting and monitor-file helpers.
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${plat[@]}" -d "$tmp" sbx-rl==0.28.0 stable-baselines3==2.9.2
# Box2D for LunarLanderContinuous-v3 (gymnasium[box2d]; the gym_tasks stage).
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  "${plat[@]}" -d "$tmp" box2d==2.3.10
mkdir -p .whl .whl-brax .whl-peers
for name in mujoco-3 flax optax chex flashbax dm_tree gast decorator six hydra_core omegaconf \
            antlr4 etils jaxopt msgpack glfw rich pygments markdown_it_py mdurl toolz \
            treescope ml_collections absl_py gymnasium cloudpickle farama_notifications pyyaml \
            typing_extensions orbax_checkpoint tensorboardx Box2D; do
  cp "$tmp"/"$name"*.whl .whl/
done
for name in brax mujoco_mjx trimesh; do
  cp "$tmp"/"$name"*.whl .whl-brax/
done
for name in rejax gymnax distrax tfp_nightly sbx_rl stable_baselines3; do
  cp "$tmp"/"$name"*.whl .whl-peers/
done
rm -rf "$tmp"
du -sh .whl .whl-brax .whl-peers
