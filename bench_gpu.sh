#!/usr/bin/env bash
# GPU figures for the Warp backend, on any machine with an NVIDIA GPU and `pip install -e ".[warp]"`:
#
#   bash bench_gpu.sh OUTDIR [STEPS]
#
# writes to OUTDIR: device.txt (nvidia-smi, versions), check.txt (WarpPhysics against C MuJoCo after one
# control step, and its rate at 4096 and 16384 envs), bench_env.txt (environment steps/s at 4096 and 16384
# envs), bench_ppo.txt (end-to-end training steps/s of the paper preset), and a short paper-preset training
# run (STEPS environment steps, default 300,000,000: about 5 minutes at 1,000,000 steps/s) under
# OUTDIR/runs/ with its curves. Compare with the paper's ~300,000 steps/s on 2 x RTX 2080 Ti.
# The first CUDA step compiles mujoco_warp's kernels (cached in ~/.cache/warp for the later commands).
set -uo pipefail
OUT=${1:?usage: bash bench_gpu.sh OUTDIR [STEPS]}
STEPS=${2:-300000000}
cd "$(dirname "$0")"
mkdir -p "$OUT"
{ nvidia-smi; python3 -c "import sys, torch, warp, mujoco, mujoco_warp; print(sys.version); print('torch', torch.__version__,
  'cuda', torch.cuda.is_available(), '| warp', warp.__version__, '| mujoco', mujoco.__version__)"; } 2>&1 | tee "$OUT/device.txt"
python3 warp_backend.py --device cuda --num-envs 4096 16384 2>&1 | tee "$OUT/check.txt"
python3 stack_env.py bench --backend warp --device cuda --num-envs 4096 16384 2>&1 | tee "$OUT/bench_env.txt"
python3 ppo_stack.py --preset paper --bench 2>&1 | tee "$OUT/bench_ppo.txt"
python3 ppo_stack.py --preset paper --total-timesteps "$STEPS" --runs-dir "$OUT/runs" --run-name paper_short \
  2>&1 | tail -n 40 | tee "$OUT/train.txt"
python3 ppo_stack.py --plot "$OUT/runs/paper_short" 2>&1 | tee -a "$OUT/train.txt"
