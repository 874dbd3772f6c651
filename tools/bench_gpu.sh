#!/usr/bin/env bash
# GPU figures for the Warp backend, on any machine with an NVIDIA GPU and `pip install -e ".[warp]"`:
#
#   bash tools/bench_gpu.sh OUTDIR [STEPS]
#
# writes to OUTDIR: device.txt (nvidia-smi, versions), check.txt (the Warp parity tests against C MuJoCo),
# bench_env.txt (environment and raw physics steps/s at 4096 and 16384 envs), bench_ppo.txt (end-to-end
# training steps/s of the paper preset and where the time goes), and a short paper-preset training run
# (STEPS environment steps, default 300,000,000: about 5 minutes at 1,000,000 steps/s) under OUTDIR/runs/
# with its curves. Compare with the paper's ~300,000 steps/s on 2 x RTX 2080 Ti.
# The first CUDA step compiles mujoco_warp's kernels (cached in ~/.cache/warp for the later commands).
#
# DEVICE=cpu NUM_ENVS="8" ENV_BENCH="--steps 20 --repeats 1" CHECK=0 \
#   EXTRA="--num-envs 8 --minibatch-size 240 --horizon 30 --episode-length 30"
# runs the same commands on Warp's CPU device at toy sizes (the test suite does this; CHECK=0 skips the parity
# tests, which the suite runs itself).
set -uo pipefail
OUT=${1:?usage: bash tools/bench_gpu.sh OUTDIR [STEPS]}
STEPS=${2:-300000000}
DEVICE=${DEVICE:-cuda}
NUM_ENVS=${NUM_ENVS:-4096 16384}
EXTRA=${EXTRA:-}
ENV_BENCH=${ENV_BENCH:-}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
cd "$(dirname "$0")/.."
status=0
step() {  # step FILE CMD...: run CMD, its output to the screen and FILE; remember a failure
  local file=$1; shift
  "$@" 2>&1 | tee "$file"
  [ "${PIPESTATUS[0]}" -eq 0 ] || { echo "FAILED: $*" >&2; status=1; }
}
step "$OUT/device.txt" bash -c 'nvidia-smi || echo "no nvidia-smi"; python3 -c "import sys, torch, warp, mujoco, mujoco_warp
print(sys.version); print(\"torch\", torch.__version__, \"cuda\", torch.cuda.is_available(), \"| warp\", warp.__version__,
\"| mujoco\", mujoco.__version__)"'
if [ "${CHECK:-1}" = 1 ]; then
  step "$OUT/check.txt" python3 -m pytest -q tests/test_warp_backend.py
fi
# shellcheck disable=SC2086  # NUM_ENVS and EXTRA are word lists
step "$OUT/bench_env.txt" python3 stack_env.py bench --backend warp --device "$DEVICE" --num-envs $NUM_ENVS $ENV_BENCH
# shellcheck disable=SC2086
step "$OUT/bench_ppo.txt" python3 tools/bench.py --preset paper --device "$DEVICE" $EXTRA
# shellcheck disable=SC2086
step "$OUT/train.txt" python3 ppo_stack.py --preset paper --device "$DEVICE" $EXTRA --total-timesteps "$STEPS" \
  --runs-dir "$OUT/runs" --run-name paper_short
step "$OUT/plot.txt" python3 ppo_stack.py --plot "$OUT/runs/paper_short"
exit $status
