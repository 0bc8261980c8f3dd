#!/usr/bin/env bash
# The GPU measurements in one command, on a machine with an NVIDIA GPU (see BENCHMARKS.md,
# "Method").
#   bash benchmarks/gpu_suite.sh STAGE...     stages: info gputree drawcheck sumtree sumtree_table trainstep
#                                             profile (train_step.py --profile: command buffers
#                                             off, so its kernels are named; times differ)
#                                             trainstep_cmdbuf env (ENVS=ant, ...) e2e e2e_cmdbuf e2e_seeds
#                                             e2e_seeds_rejax (rejax's 16 seeds vs 1, 65,536 steps)
#                                             fidelity (CELLS='hopper__*': cells of
#                                             configs/experiment/brax_td3_rejax.yaml, metrics
#                                             and summaries to $OUT/fidelity_runs.tar.gz)
#                                             fidelity_rejax (rejax's TD3, 16 seeds, 2^20 steps)
#                                             fidelity_rejax_part (FIRST=1 N=2: seeds 1, 2 of those 16)
#                                             paper_feasibility (paper=td3_hopper, CUER, 10 seeds)
#                                             sweep (benchmarks/sweep.py on brax hopper)
#                                             phase_loop (train_step.py, rejax_hopper: the update
#                                             loop with a static phase per step vs conditional)
#                                             mujoco_step (benchmarks/mujoco_step.py: Gymnasium vs
#                                             MuJoCo's C step, threads) gym_loop (the Gymnasium
#                                             host loop at 1, 6, 18 lanes, Hopper-v4, 1M buffers)
#                                             gym_loop_cmdbuf (the same, command buffers on)
#                                             gym_modes (18 lanes under MODES: pinned transfers,
#                                             gradient steps overlapping the env step)
#                                             gym_groups gym_groups_cmdbuf (uniform, PER,
#                                             CUER x 6 seeds as lane groups of one process:
#                                             sweep.sampler.name)
#                                             gym_loop_x3 (uniform, PER, CUER x 6 seeds: three
#                                             processes sharing the card) host_call
#                                             host_call_cmdbuf (benchmarks/host_call.py: the
#                                             host loop's jitted call taken apart)
#                                             host_latency (benchmarks/host_latency.py:
#                                             the call's wait for its action, pinned memory,
#                                             lane groups in flight together) gym_tasks (the
#                                             host loop at 18 lanes on each paper task, TASKS)
#                                             gym_train (the train CLI at 18 lanes,
#                                             evaluation included, EVALS: evaluation workers
#                                             aside or not; benchmarks/run_speed.py's table)
#                                             study (issue 44: TASK's (or each of TASKS, at once;
#                                             entries TASK[@ALGO][:CPUS]) uniform/PER/CUER
#                                             comparison as one run of lane groups, or
#                                             GROUPED=0 three processes; STUDY_STEPS steps,
#                                             resumable)
#                                             pinned_abort (benchmarks/pinned_abort.py: which
#                                             of the host loop's transfer patterns aborts JAX)
#                                             peers (issue 43 goal 4: SBX's TD3 and a JAX TD3 in
#                                             CleanRL's style, PEER_PROCS processes at once)
# For a GPU machine without internet access whose Python has jax with CUDA but not this
# project's other packages: wheels in .whl/ and, where present, .whl-brax/ (brax, MJX) and
# .whl-peers/ (rejax, SBX) are installed into /tmp/site first (benchmarks/device_wheels.sh
# fetches them on a machine with internet access and says which stages need which folder; copy
# them there with the checkout). Without .whl/ the installed packages are used as they are.
# Logs go to $OUT/<stage>.log (and JSON where a script writes it).
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
if [ -d .whl ]; then
  # A machine that is still warm from an earlier call keeps /tmp/site: install once per wheel set.
  wheels=(.whl/*.whl)
  for extra in .whl-brax .whl-peers; do [ -d $extra ] && wheels+=($extra/*.whl); done
  stamp=$(printf '%s\n' "${wheels[@]}" | md5sum | cut -c1-32)
  if [ "$(cat /tmp/site/.wheels 2>/dev/null)" != "$stamp" ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --upgrade --target /tmp/site \
      "${wheels[@]}" || exit 1
    echo "$stamp" > /tmp/site/.wheels
  fi
  # gymnax imports seaborn and matplotlib at module level, for rendering only. An empty
  # seaborn always stands in; empty matplotlib modules only where the machine has none,
  # rather than ~25 MB of wheels.
  mkdir -p /tmp/site/seaborn && : > /tmp/site/seaborn/__init__.py
  if ! python3 -c "import matplotlib" 2>/dev/null; then
    mkdir -p /tmp/site/matplotlib
    for m in __init__ pyplot colors animation; do : > /tmp/site/matplotlib/$m.py; done
  fi
  # gymnasium's box2d package imports pygame at module level (car_racing.py); LunarLander uses
  # it only to render: an empty stand-in where the machine has none, as for matplotlib.
  if ! python3 -c "import pygame" 2>/dev/null; then
    mkdir -p /tmp/site/pygame && : > /tmp/site/pygame/__init__.py && : > /tmp/site/pygame/gfxdraw.py
  fi
  export PYTHONPATH=/tmp/site:$PWD:$PWD/benchmarks
else
  export PYTHONPATH=$PWD:$PWD/benchmarks
fi
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
run() {  # run NAME TIMEOUT CMD...: log to $OUT/NAME.log, show the tables
  local name=$1 limit=$2; shift 2
  echo "=== $name: $*"
  local t0=$SECONDS
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1; local rc=$?
  grep -E '^(\||#)' "$OUT/$name.log"; [ $rc -ne 0 ] && tail -5 "$OUT/$name.log"
  echo "=== $name rc=$rc $((SECONDS - t0)) s"
}
study_one() {  # study_one TASK CPUS ALGO: the study stage's run of one task, on CPUS (taskset) if set
  local task=$1 algo=${3:-td3} t0=$SECONDS rc end args pin=()
  local name=${algo}_$1${SUFFIX:-}
  local dir=/tmp/study/$name log="$OUT/study_$name.log"
  [ -n "$2" ] && pin=(taskset -c "$2")
  echo "=== study $algo $task ${2:+on CPUs $2}"; : > "$log"
  if [ "${GROUPED:-1}" = 0 ]; then
    "${pin[@]}" timeout -s INT -k ${GRACE:-40} ${LIMIT:-500} python3 -m cuer_jax.experiment experiment=${STUDY:-paper_td3} \
      "only=${CELLS:-${task}__uniform,${task}__per,${task}__cuer}" \
      total_steps=${STUDY_STEPS:-200000} run_root=/tmp/study launcher=local \
      launcher.workers=3 "launcher.gpus=${GPUS:-[0,0,0]}" ${EXTRA:-} > "$log" 2>&1
    rc=$?; dir=/tmp/study
  else
    end=$((SECONDS + ${LIMIT:-500}))
    while :; do
      if [ -f "$dir/config.yaml" ]; then
        args=(resume=$dir total_steps=${STUDY_STEPS:-200000})
      else
        args=(paper=${algo}_$task seeds=${SEEDS:-6} "sweep.sampler.name=[${SAMPLERS:-uniform,per,cuer}]"
              total_steps=${STUDY_STEPS:-200000} run_root=/tmp/study run_name=$name
              progress=false ${EXTRA:-})
      fi
      "${pin[@]}" timeout -s INT -k ${GRACE:-40} $((end - SECONDS)) python3 -m cuer_jax.train "${args[@]}" >> "$log" 2>&1
      rc=$?  # 124: stopped at LIMIT (checkpointed), 137: killed GRACE s after it
      [ $rc -gt 128 ] && [ $rc -ne 137 ] && [ -d "$dir/checkpoints" ] \
        && [ $((end - SECONDS)) -gt 150 ] || break
      echo "=== study $algo $task: the run died (exit $rc); resuming it from its last checkpoint"
    done
  fi
  echo "=== study $algo $task rc=$rc $((SECONDS - t0)) s"; tail -4 "$log"
  # metrics, configs, summaries; the replay counters of COUNTER_SEEDS seeds per sampler
  python3 benchmarks/pack_runs.py "$dir" "$OUT/study_$name.tar.gz" \
      --counter-seeds ${COUNTER_SEEDS:-1} \
    || tar czf "$OUT/study_$name.tar.gz" -C "$(dirname "$dir")" --exclude=checkpoints \
      --exclude=tb --exclude='replay_counters*' "$(basename "$dir")"
}
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
for stage in "$@"; do
  case $stage in
    info) nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.mem --format=csv
          python3 -c "import jax; print(jax.__version__, jax.devices())"
          python3 -c "import mujoco, flax, gymnasium; print('mujoco', mujoco.__version__, 'flax', flax.__version__, 'gymnasium', gymnasium.__version__)" 2>&1 | tail -1
          python3 -c "import brax; print('brax', brax.__version__)" 2>/dev/null || echo "brax not installed (.whl-brax/)"
          python3 -c "import rejax, sbx; print('peers: rejax, sbx')" 2>/dev/null || echo "peers: rejax/sbx not installed (.whl-peers/)" ;;
    gputree) run gputree 300 python3 benchmarks/gpu_tree_check.py ;;  # 30 cases, ~7 s each on an H100
    drawcheck) run drawcheck 300 python3 benchmarks/gpu_tree_check.py --draw ${ARITY:-8 16 32} ;;  # CUER, PER kernels; CUER iteration draw
    sumtree) run sumtree 200 python3 benchmarks/sumtree.py --batch 256 --capacity 1048576 \
          --seeds 1 16 --arity ${ARITY:-8 16 32} --prefix ${PREFIX:-masked matmul pallas} --steps 200 \
          --repeats 5 --json "$OUT/sumtree.json" ;;
    sumtree_table) run sumtree_table 240 python3 benchmarks/sumtree.py --arity ${ARITY:-16 32} \
          --prefix ${PREFIX:-auto} --steps 200 --repeats 5 --json "$OUT/sumtree_table.json" ;;
    trainstep) run trainstep 560 python3 benchmarks/train_step.py --preset rejax_hopper \
          --samplers ${SAMPLERS:-uniform,cuer,cuer@iteration,per} ;;
    profile) run profile 560 python3 benchmarks/train_step.py --preset rejax_hopper --profile \
          --repeats 1 --samplers ${SAMPLERS:-uniform,cuer,cuer@iteration,per} ;;
    phase_loop) run phase_loop 560 python3 benchmarks/train_step.py --preset rejax_hopper \
          --samplers ${SAMPLERS:-uniform@static,uniform@conditional,cuer@static,cuer@conditional} ;;
    trainstep_cmdbuf) XLA_FLAGS="$CMDBUF" run trainstep_cmdbuf 300 python3 \
          benchmarks/train_step.py --preset rejax_hopper --samplers ${SAMPLERS:-uniform,cuer,cuer:jax} ;;
    env) for e in ${ENVS:-ant hopper}; do  # one env per run: each mode compiles its own MJX step
          run env_$e 560 python3 benchmarks/env_throughput.py --envs $e \
          --num-envs ${NUM_ENVS:-128 4096} --backend mjx --resets ${RESETS:-every_step lazy pool}
          done ;;
    e2e) run e2e 590 python3 benchmarks/e2e_rejax.py --which ${WHICH:-ours-cuer@iteration,rejax,ours-uniform} \
          --json "$OUT/e2e.json" ;;
    e2e_cmdbuf) XLA_FLAGS="$CMDBUF" run e2e_cmdbuf 590 python3 benchmarks/e2e_rejax.py \
          --which ${WHICH:-ours-uniform,rejax} --json "$OUT/e2e_cmdbuf.json" ;;  # both sides
    e2e_seeds) run e2e_seeds 590 python3 benchmarks/e2e_rejax.py --seeds ${SEEDS:-1 16} \
          --total-steps ${STEPS:-262144} --which ${WHICH:-ours-uniform,rejax} --json "$OUT/e2e_seeds.json" ;;  # 16 seeds vs 1
    e2e_seeds_rejax)  # rejax's own 16 seeds vs 1 at 65,536 steps: 16 rejax seeds at 262,144
          # steps are ~4M agent-steps, more than one 10-minute call (4 seeds x 2^20 did not
          # finish in 500 s on an H100)
          run e2e_seeds_rejax 590 python3 benchmarks/e2e_rejax.py --seeds ${SEEDS:-1 16} \
          --total-steps ${STEPS:-65536} --which rejax --json "$OUT/e2e_seeds_rejax.json" ;;
    fidelity) # Cells that do not finish inside the limit are lost: the tar file leaves out
          # checkpoints (16 seeds' 2^20-slot buffers are ~2 GB); a rerun names the next CELLS.
          run fidelity ${LIMIT:-560} python3 -m cuer_jax.experiment experiment=brax_td3_rejax \
          "only=${CELLS:-hopper__*}" run_root=/tmp/runs tensorboard=false
          python3 benchmarks/pack_runs.py /tmp/runs/brax_td3_rejax "$OUT/fidelity_runs.tar.gz" ;;
    sweep) run sweep 560 python3 benchmarks/sweep.py --env hopper --steps 65536 --extra \
          "env.num_envs=128 grad_steps=128 batch_size=256 buffer_capacity=262144 algo.hidden_sizes=[64,64] warmup_steps=8192 log_every=8192 eval_every=65536 eval_episodes=10 tensorboard=false progress=false" ;;  # 4 quotas x 4 seeds: one program vs 4 runs
    fidelity_rejax) run fidelity_rejax 560 python3 benchmarks/e2e_rejax.py --seeds 16 \
          --which rejax --total-steps 1048576 --json "$OUT/fidelity_rejax.json" ;;
    fidelity_rejax_part)  # seeds FIRST..FIRST+N-1 of those 16, one by one: ~37 s + ~180 s a seed
          run fidelity_rejax_${FIRST:-1}_${N:-2} ${LIMIT:-570} python3 benchmarks/e2e_rejax.py \
          --seeds ${N:-2} --seed-pool 16 --first-seed ${FIRST:-1} --one-at-a-time --which rejax \
          --total-steps 1048576 --json "$OUT/fidelity_rejax_${FIRST:-1}_${N:-2}.json" ;;
    paper_feasibility) run paper_feasibility ${LIMIT:-300} python3 -m cuer_jax.train \
          paper=td3_hopper sampler=cuer seeds=10 total_steps=${STEPS:-100000} progress=false \
          tensorboard=false checkpoint_every=0 run_root=/tmp/runs run_name=paper_feasibility
          python3 benchmarks/pack_runs.py /tmp/runs/paper_feasibility "$OUT/paper_feasibility.tar.gz" ;;
    mujoco_step) run mujoco_step 300 python3 benchmarks/mujoco_step.py \
          --env ${GYM_ENVS:-Hopper-v4} --num ${NUM:-1 6 18} --threads ${THREADS:-1 4 8 16} ;;
    gym_loop) run gym_loop ${LIMIT:-560} python3 benchmarks/gym_loop.py --seeds ${SEEDS:-1 6 18} --workers ${WORKERS:-0 null} \
          --iters ${ITERS:-200} --repeats 3 -- env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} \
          buffer_capacity=1000000 eval_episodes=5 ${EXTRA:-} ;;  # the thesis protocol's host loop
    gym_loop_cmdbuf) XLA_FLAGS="$CMDBUF" run gym_loop_cmdbuf ${LIMIT:-560} python3 benchmarks/gym_loop.py \
          --seeds ${SEEDS:-1 6 18} --workers ${WORKERS:-null} --iters ${ITERS:-200} --repeats 3 -- \
          env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} buffer_capacity=1000000 eval_episodes=5 ${EXTRA:-} ;;
    host_call) run host_call ${LIMIT:-300} python3 benchmarks/host_call.py --seeds ${SEEDS:-1 18} \
          --samplers ${SAMPLERS:-uniform cuer} --small-leaf ${SMALL_LEAF:-1024 262144} -- env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} ${EXTRA:-} ;;
    host_call_cmdbuf) XLA_FLAGS="$CMDBUF" run host_call_cmdbuf ${LIMIT:-300} python3 \
          benchmarks/host_call.py --seeds ${SEEDS:-1 18} --samplers ${SAMPLERS:-uniform cuer} -- \
          env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} ${EXTRA:-} ;;
    pinned_abort) run pinned_abort ${LIMIT:-590} python3 benchmarks/pinned_abort.py \
          --patterns ${PATTERNS:-pinned+async pinned pinned+copy device+async} \
          --limit ${PATTERN_LIMIT:-140} -- env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} ${EXTRA:-} ;;  # which transfers abort
    host_latency) run host_latency ${LIMIT:-400} python3 benchmarks/host_latency.py --seeds ${SEEDS:-1 18} \
          --groups ${LANE_GROUPS:-2} -- env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} ${EXTRA:-} ;;  # the call's wait, taken apart
    gym_tasks)  # issue 43's per-task figure: 18 lanes, the pool, each paper task (TASKS), TD3
          # and Hopper-v4 with SAC
          for task in ${TASKS:-halfcheetah_v4 ant_v4 walker2d_v4 humanoid_v4 lunarlander_continuous_v3 hopper_v4@sac}; do
            env=${task%@*}; algo=td3; [ "$env" != "$task" ] && algo=${task#*@}
            run gym_tasks_${env}_$algo ${LIMIT:-240} python3 benchmarks/gym_loop.py --seeds ${SEEDS:-18} \
              --workers null --iters ${ITERS:-100} --repeats 2 -- env=$env algo=$algo \
              buffer_capacity=1000000 eval_episodes=5 ${EXTRA:-}
          done ;;
    study)  # issue 44: a task's comparison (TASK, or TASKS run at once, each on its share of
          # the CPUs: the card's latency-bound calls overlap across processes): uniform, PER and
          # CUER x 6 seeds as lane groups of one run (sweep.sampler.name; ALGO, SAMPLERS), or
          # with GROUPED=0 as three cells of experiment STUDY (paper_td3, paper_sac; CELLS:
          # others, e.g. for STUDY=paper_buffer_ablation CELLS='TASK__uniform_100k,TASK__uniform_250k')
          # sharing the card; STUDY_STEPS env steps; stopped by SIGINT at LIMIT (it checkpoints;
          # killed GRACE (40) s later if still writing); the same stage on the same machine resumes
          # (compilations cached in /tmp/jax_cache), and a lane-group run whose process dies
          # (an abort, a segfault) resumes from its last checkpoint while LIMIT leaves time.
          # Metrics, summaries and configs to $OUT/study_<algo>_<task>.tar.gz. The buffer ablation's
          # uniform lanes as one run per task: SAMPLERS=uniform SUFFIX=_ablation
          # EXTRA='sweep.buffer_capacity=[100000,250000]' (run dir td3_<task>_ablation); with
          # 50000 too, a FIFO whose mean sample age (half its size, once full) is CUER's (the
          # warm-up's 25k): the control for CUER acting as a recency kernel (RESULTS.md).
          export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
          # TASKS entries are TASK[@ALGO][:CPUS] (ALGO: td3, sac; default ALGO or td3. CPUS: how
          # many; the rest share what is left), e.g. "humanoid_v4:10 halfcheetah_v4@sac:6"
          # FIRST_CPU: pin from that CPU on (even one task), so that a second study stage
          # with other SAMPLERS / EXTRA can run beside this one on the CPUs before it.
          tasks=(${TASKS:-${TASK:-halfcheetah_v4}}); first=${FIRST_CPU:-0}
          left=$(($(nproc) - first)); open=0
          if [ "${GROUPED:-1}" = 0 ] && [ ${#tasks[@]} -gt 1 ]; then
            echo "study: GROUPED=0 runs one TASK (its cells share one experiment directory)"; continue
          fi
          for t in "${tasks[@]}"; do case $t in *:*) left=$((left - ${t#*:})) ;; *) open=$((open + 1)) ;; esac; done
          for t in "${tasks[@]}"; do
            n=${t#*:}; [ "$n" = "$t" ] && n=$((left / (open > 0 ? open : 1)))
            cpus=""; [ ${#tasks[@]} -gt 1 ] || [ -n "${FIRST_CPU:-}" ] && cpus=$first-$((first + n - 1))
            t=${t%%:*}; a=${ALGO:-td3}; [ "${t#*@}" != "$t" ] && a=${t#*@}
            study_one "${t%@*}" "$cpus" "$a" & first=$((first + n))
          done; wait ;;
    gym_modes)  # the host loop at SEEDS (18) lanes, Hopper-v4, under each of MODES: pinned
          # transfers (env.host_pinned) and the gradient steps overlapping the env step
          # (env.host_overlap), one process each, the first the default
          for mode in ${MODES:-off plain+exact pinned pinned+exact pinned+lagged}; do
            over="env.host_pinned=false env.host_overlap=off"
            case $mode in *pinned*) over="env.host_pinned=true env.host_overlap=off" ;; esac
            case $mode in *exact) over="${over% *} env.host_overlap=exact" ;;
                          *lagged) over="${over% *} env.host_overlap=lagged" ;; esac
            run gym_modes_${mode/+/_} ${LIMIT:-140} python3 benchmarks/gym_loop.py --seeds ${SEEDS:-18} \
              --workers ${WORKERS:-null} --iters ${ITERS:-200} --repeats 3 -- env=${GYM_ENV:-hopper_v4} \
              algo=${ALGO:-td3} buffer_capacity=1000000 eval_episodes=5 $over ${EXTRA:-}
          done ;;
    gym_groups|gym_groups_cmdbuf)  # uniform, PER, CUER x SEEDS (6) as lane groups of one
          # process (sweep.sampler.name: one jitted call, the agent's update over all lanes,
          # one env pool for all 18 lanes); _cmdbuf: XLA's command buffers on
          flags=${XLA_FLAGS:-}; [ $stage = gym_groups_cmdbuf ] && flags="$CMDBUF"
          XLA_FLAGS="$flags" run $stage ${LIMIT:-160} python3 benchmarks/gym_loop.py --seeds ${SEEDS:-6} \
            --workers ${WORKERS:-null} --iters ${ITERS:-200} --repeats 3 -- env=${GYM_ENV:-hopper_v4} \
            algo=${ALGO:-td3} 'sweep.sampler.name=[uniform,per,cuer]' buffer_capacity=1000000 \
            eval_episodes=5 ${EXTRA:-} ;;
    gym_train)  # issue 43 goal 1, evaluation included: the train CLI itself at 18 lanes
          # (uniform, PER, CUER x 6 seeds as lane groups), paper=ALGO_TASK, STEPS env steps
          # (25k warm-up, then an evaluation every 5k), once per EVALS value of
          # env.host_eval_workers (0: training waits for each evaluation; null: it runs aside)
          rm -rf /tmp/gym_train
          for ev in ${EVALS:-0 null}; do
            run gym_train_eval_$ev ${LIMIT:-240} python3 -m cuer_jax.train \
              paper=${ALGO:-td3}_${TASK:-hopper_v4} seeds=6 "sweep.sampler.name=[uniform,per,cuer]" \
              total_steps=${STEPS:-45000} checkpoint_every=0 env.host_eval_workers=$ev \
              run_root=/tmp/gym_train run_name=eval_$ev progress=false tensorboard=false ${EXTRA:-}
          done
          python3 benchmarks/run_speed.py /tmp/gym_train/eval_* | tee "$OUT/gym_train.md" ;;
    gym_loop_x3)  # uniform, PER, CUER x 6 seeds as three processes sharing the card, 5-6
          # CPUs each (taskset), timed over the same window (--barrier)
          samplers=(uniform per cuer); cores=(0-4 5-9 10-15); bar=/tmp/gym_loop_x3_$$
          echo "=== gym_loop_x3"; t0=$SECONDS
          for i in 0 1 2; do
            XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 taskset -c ${cores[$i]} timeout ${LIMIT:-560} \
              python3 benchmarks/gym_loop.py --seeds 6 --workers null --iters ${ITERS:-500} \
              --repeats 3 --barrier $bar:3 -- env=${GYM_ENV:-hopper_v4} algo=${ALGO:-td3} \
              sampler=${samplers[$i]} buffer_capacity=1000000 eval_episodes=5 ${EXTRA:-} \
              > "$OUT/gym_loop_x3_${samplers[$i]}.log" 2>&1 &
          done; wait
          for i in 0 1 2; do grep -E '^(\||#)' "$OUT/gym_loop_x3_${samplers[$i]}.log" || tail -5 "$OUT/gym_loop_x3_${samplers[$i]}.log"; done
          echo "=== gym_loop_x3 $((SECONDS - t0)) s" ;;
    peers)  # issue 43 goal 4: SBX's TD3 and benchmarks/peer_td3.py on Hopper-v4, thesis
          # settings, 1 and more processes sharing the card (benchmarks/peers.py: taskset, 0.9/N
          # of the GPU memory each, one compilation cache); the training phase is timed over
          # PEER_STEPS - PEER_WARMUP - 100 env steps, after the random warm-up (timed on its
          # own) and 100 compile steps (times: BENCHMARKS.md, "Peers on the same card").
          python3 -c "import torch, sbx, stable_baselines3 as s; print('torch', torch.__version__, 'sbx', sbx.__version__, 'sb3', s.__version__)" 2>&1 | tail -1
          run peers ${LIMIT:-500} python3 benchmarks/peers.py --peers ${PEERS:-td3 sbx} \
          --procs ${PEER_PROCS:-1 8 16} --steps ${PEER_STEPS:-27000} \
          --warmup ${PEER_WARMUP:-25000} --total $(( ${LIMIT:-500} - 15 )) --out "$OUT/peers" \
          --json "$OUT/peers.json" ;;
    *) echo "unknown stage $stage"; exit 2 ;;
  esac
done
