#!/usr/bin/env bash
# The paper step on an accelerator under each precision option (README, "Benchmarks"):
#
#     bash benchmarks/gpu_train_step.sh [OUT_DIR] [SECONDS_PER_RUN]
#
# One `benchmarks/train_step.py --steps 3` run per option set, the plain step first, each
# stopped after SECONDS_PER_RUN (default 240), so that a short loan of a machine still brings
# back the first ones. Each run's output goes to OUT_DIR/train_step_<options>.log and its
# result line (step time, peak memory, FLOP/s, full-run hours) to OUT_DIR/results.jsonl. All
# runs share one JAX compilation cache in OUT_DIR/jax_cache unless JAX_COMPILATION_CACHE_DIR
# names another.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-runs/gpu_train_step}
limit=${2:-240}
python=${PYTHON:-python3}
mkdir -p "$out"
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$out/jax_cache}
export PYTHONUNBUFFERED=1

for options in "" "--bf16" "--remat" "--remat --fence" "--remat --fence --bf16"; do
  name=${options:-plain}
  name=${name//--/}
  name=${name// /_}
  log="$out/train_step_$name.log"
  echo "== train_step.py --steps 3 $options (limit ${limit} s)"
  # shellcheck disable=SC2086  # the options are separate words
  timeout "$limit" "$python" benchmarks/train_step.py --steps 3 $options >"$log" 2>&1
  rc=$?
  grep '^result:' "$log" | sed 's/^result: //' >>"$out/results.jsonl"
  echo "   exit $rc; $(grep '^result:' "$log" || tail -n 2 "$log")"
done
