#!/usr/bin/env bash
# GPU benchmarks on a device machine with NVIDIA cards (figures and their commands: docs/benchmarks.md).
# Usage there: bash scripts/gpu_bench.sh [sim] [sweep] [plan] [plan-flat] [vln] [vln-sweep] [faults] [eval] [train]   (writes JSON under $OUT)
# JOB_TIMEOUT (s) bounds each benchmark; PLAN_BATCH and PLAN_DENSITY override the planner's batch sizes and densities
# (batch 1, the single-problem latency, is a CPU figure: see docs/benchmarks.md). The plan-flat job runs the same
# problems through planner.plan_batch, with PLAN_LANES lanes (0: one per problem; fewer: lanes take problems from a
# queue). Its defaults are the headline row of docs/benchmarks.md (1,048,576 mid problems, the bench's 1,024 tiled, on
# 32,768 lanes: 1.06e5 plans/s on one H100; PLAN_BATCH=65536 PLAN_LANES=8192 is the smaller row), with the settings
# that plan fastest on a GPU: --planner-config solver.rebound_newton_steps=5 --batch-config
# sync_fraction=0.5,change_fraction=0.5,newton_fraction=1.0; set PLAN_PLANNER_CONFIG= and PLAN_BATCH_CONFIG= (empty)
# for the library's defaults, which the CPU prefers. PLAN_MAPS=copies gives each request a copy of its grid (default
# shared: the call reads the 1,024 grids by index). PLAN_PROFILE=1 adds --profile;
# PLAN_UNROLL sets --search-unroll (default 4, the fastest on an H200); PLAN_GRAPHS=1 (the default; 0: off) also puts
# XLA's while loops and conditionals into CUDA graphs (XLA_FLAGS, before JAX starts; 1.03x with unroll 4 on an H200).
# PLAN_BATCH_CONFIG passes --batch-config (BatchConfig fields, e.g. search_fraction=1.0 to search every segment
# slot) and PLAN_SOLVER_CONFIG --solver-config (LbfgsConfig fields of both stages, e.g.
# products=fused_reduce), PLAN_PLANNER_CONFIG --planner-config (EgoConfig fields by dotted name, e.g.
# solver.refine_newton_steps=0 for EGO's refinement start, solver.rebound_newton_steps=0 for EGO's
# rebound start, solver.newton_solve=banded for the CPU's solve);
# PLAN_TAG suffixes the JSON's name, so A/B runs of one call keep both.
# PLAN_PROFILE_TOP sets --profile-top (0: every op), PLAN_PROBLEMS --problems (1024). PLAN_DUMP=1 also has XLA dump the
# optimised HLO and keeps the largest module's (the batch) as $OUT/plan_hlo[_TAG].txt.gz, so a step's kernels can be
# read offline.
# Copy .whl/ next to the tree (wheels for Python 3.12 of what the device image lacks: mujoco + mujoco-mjx and
# raptor_checkpoint.h5 for sim and sweep; flax, optax and their imports msgpack, rich, pygments, markdown-it-py, mdurl,
# pyyaml, etils, absl-py, treescope, opt-einsum for every job; brax, jaxopt and ml_collections for train; the plan
# jobs need no mujoco). Only the missing ones are installed.
set -uo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-out}"
mkdir -p "$out"
if ls .whl/*.whl >/dev/null 2>&1; then
  # Install only what the image lacks, so its own jax/numpy/typing_extensions are not shadowed.
  missing=$(python3 - <<'PY'
import glob, importlib.util, os
names = {"absl_py": "absl", "markdown_it_py": "markdown_it", "pyopengl": "OpenGL", "pyyaml": "yaml",
         "mujoco_core": "mujoco", "mujoco_mjx": "mujoco", "opt_einsum": "opt_einsum"}
for wheel in sorted(glob.glob(".whl/*.whl")):
    dist = os.path.basename(wheel).split("-")[0].lower()
    module = names.get(dist, dist)
    if dist.startswith("mujoco") or importlib.util.find_spec(module) is None:
        print(wheel)
PY
)
  echo "installing: $missing"
  if [ -n "$missing" ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site $missing || exit 1
  fi
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
export PYTHONUNBUFFERED=1
if [ -f .whl/raptor_checkpoint.h5 ] && ! python3 -c "import foundation_policy" 2>/dev/null; then
  # The VLN jobs read the checkpoint where foundation-policy installs it: lay that package out.
  mkdir -p /tmp/fp/foundation_policy/blob && touch /tmp/fp/foundation_policy/__init__.py
  cp .whl/raptor_checkpoint.h5 /tmp/fp/foundation_policy/blob/checkpoint.h5
  export PYTHONPATH=$PYTHONPATH:/tmp/fp
fi
nvidia-smi -L
python3 -c "import jax; print(jax.__version__, jax.devices())"
limit="${JOB_TIMEOUT:-580}"
for job in "${@:-sim}"; do
  case "$job" in
    sim)
      # SIM_BATCH: analytic batches; MJX_BATCH: MJX batches, each its own process (a hang or a time limit costs
      # one row); MJX_STEPS steps per call (100 = 1 s: the rows also give the largest position difference from the
      # analytic model after that second).
      timeout "$limit" python3 -m jaxfly bench sim --backend analytic --batch "${SIM_BATCH:-4096,65536,1048576,4194304}" \
        --steps 100 --json "$out/sim_analytic.json"
      for b in ${MJX_BATCH:-4096 65536 262144 1048576}; do
        timeout "$limit" python3 -m jaxfly bench sim --backend mjx --batch "$b" --steps "${MJX_STEPS:-100}" \
          --min-seconds 0.5 --json "$out/sim_mjx_$b.json"
      done
      ;;
    camera)
      # CAMERA_BATCH cameras per call at CAMERA_RESOLUTION (WxH list); MuJoCo's mj_multiRay casts
      # the same rays on one core in the same run.
      timeout "$limit" python3 -m jaxfly bench camera --batch "${CAMERA_BATCH:-1,256,4096}" \
        --resolution "${CAMERA_RESOLUTION:-160x120,640x480}" --json "$out/camera${CAMERA_TAG:-}.json"
      ;;
    vln)
      # VLN_EPISODES: batch sizes of 30 s lab episodes; VLN_STAGES=0 leaves out the per-stage table (--stages).
      stages=$([ "${VLN_STAGES:-1}" = 0 ] || echo --stages)
      timeout "$limit" python3 -m jaxfly bench vln --episodes "${VLN_EPISODES:-256,4096}" --duration 30 \
        $stages --json "$out/vln${VLN_TAG:-}.json"
      ;;
    vln-sweep)
      # The airframe stress test: VLN_AIRFRAMES sampled airframes on lab (one layout each).
      timeout "$limit" python3 -m jaxfly sweep --scenario vln --scene "${VLN_SCENE:-lab}" \
        --airframes "${VLN_AIRFRAMES:-4096}" --no-progress --out "$out/vln_sweep"
      ;;
    faults)
      # The closed-loop fault campaign: FAULT_EPISODES faulted lab episodes in batches of FAULT_BATCH;
      # FAULT_KINDS (comma-separated) picks the kinds ("none" flies fault-free episodes beside them).
      kinds=${FAULT_KINDS:+--faults $FAULT_KINDS}
      timeout "$limit" python3 -m jaxfly bench faults --fuzz --campaigns closed_loop $kinds \
        --episodes "${FAULT_EPISODES:-10000}" --batch "${FAULT_BATCH:-5000}" --json "$out/faults.json"
      ;;
    train)
      # brax's PPO to a hover policy, swept at each evaluation point (needs the brax, jaxopt and
      # ml_collections wheels). TRAIN_ARGS: jaxfly bench train options; the default is the GPU's
      # batch of docs/benchmarks.md's row (2,048 environments; run it twice with one
      # JAXFLY_COMPILE_CACHE directory for the warm figure).
      train_args=${TRAIN_ARGS:---evals 6 --num-envs 2048 --batch-size 1024 --minibatches 16}
      timeout "$limit" python3 -m jaxfly bench train --airframes "${TRAIN_AIRFRAMES:-nominal}" \
        --timesteps "${TRAIN_TIMESTEPS:-20000000}" $train_args --json "$out/train${TRAIN_TAG:-}.json"
      ;;
    eval)
      # The paper's tables with EVAL_EPISODES flights per referent and set.
      timeout "$limit" python3 -m jaxfly eval paper --episodes "${EVAL_EPISODES:-1000}" --out "$out/eval"
      ;;
    sweep)
      # foundation-policy and l2f are not installed there: the checkpoint travels with the wheels.
      # SWEEP_VARIANTS (e.g. dense/1,unrolled/1,unrolled/2,dense/1/first,unrolled/1/last/no_policy) times closed-loop
      # variants instead of the default sweep (see jaxfly bench sweep --variants).
      variants=(); [ -n "${SWEEP_VARIANTS:-}" ] && variants=(--variants "$SWEEP_VARIANTS")
      timeout "$limit" python3 -m jaxfly bench sweep --skip-reference --checkpoint .whl/raptor_checkpoint.h5 \
        --scale "${SWEEP_SCALE:-4096,65536,262144,1048576}" ${variants[@]+"${variants[@]}"} \
        --out "$out/sweep${SWEEP_TAG:+_$SWEEP_TAG}.json"
      ;;
    plan)
      timeout "$limit" python3 -m jaxfly bench plan --batch "${PLAN_BATCH:-256,4096,16384}" --density "${PLAN_DENSITY:-low,mid,high}" \
        --problems 1024 --optax-problems 0 --json "$out/plan.json"
      ;;
    plan-flat)
      profile=(); [ "${PLAN_PROFILE:-0}" = 1 ] && profile=(--profile)
      dump=""; [ "${PLAN_DUMP:-0}" = 1 ] && dump="--xla_dump_to=/tmp/plan_hlo --xla_dump_hlo_as_text"
      graphs=""; [ "${PLAN_GRAPHS:-1}" = 1 ] && \
        graphs="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,WHILE,CONDITIONAL"
      XLA_FLAGS="${XLA_FLAGS:-} $graphs $dump" timeout "$limit" python3 -m jaxfly bench plan --batched flat \
        --lanes "${PLAN_LANES:-32768}" --search-unroll "${PLAN_UNROLL:-4}" --maps "${PLAN_MAPS:-shared}" \
        --batch "${PLAN_BATCH:-1048576}" --density "${PLAN_DENSITY:-mid}" --problems "${PLAN_PROBLEMS:-1024}" --repeats 2 \
        --optax-problems 0 --batch-config "${PLAN_BATCH_CONFIG-sync_fraction=0.5,change_fraction=0.5,newton_fraction=1.0}" \
        --solver-config "${PLAN_SOLVER_CONFIG:-}" --planner-config "${PLAN_PLANNER_CONFIG-solver.rebound_newton_steps=5}" \
        --profile-top "${PLAN_PROFILE_TOP:-25}" \
        ${profile[@]+"${profile[@]}"} \
        --json "$out/plan_flat_lanes${PLAN_LANES:-32768}${PLAN_TAG:+_$PLAN_TAG}.json"
      if [ -n "$dump" ]; then
        biggest=$(ls -S /tmp/plan_hlo/*after_optimizations.txt 2>/dev/null | head -1)
        [ -n "$biggest" ] && gzip -c "$biggest" > "$out/plan_hlo${PLAN_TAG:+_$PLAN_TAG}.txt.gz"
        rm -rf /tmp/plan_hlo
      fi
      ;;
    *) echo "unknown job $job"; exit 2 ;;
  esac
done
