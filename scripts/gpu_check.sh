#!/usr/bin/env bash
# Prepared GPU checks (<= 10 minutes each) for a lent device machine, whose image has PyTorch (CUDA) but not
# MuJoCo/dm_control/POT: nothing run here needs them (tdflow loads MuJoCo on first use, docs/worlds.md).
# Usage, from the repo root (writes $OUT on the device machine, else runs/gpu):
#     bash scripts/gpu_check.sh                # the speed bench's GPU table and the paper-setting planning latency
#     bash scripts/gpu_check.sh fb DATA_DIR    # FB's maze paper preset for 5 minutes: steps/s and the model
#     bash scripts/gpu_check.sh ring           # the ring world's chi-square mode test: TD2-DD and the exact-target
#                                              # oracle MC-CFM at 40k steps (docs/methods.md); needs POT, carried as
#                                              # a wheel (pot==0.9.7.post1, the device tool's README says how)
# The fb check carries the maze dataset (DATA_DIR, ~47 MB for 200k RND steps: name it in the device tool's carry)
# and trains with --episodes 0, since the zero-shot returns need the simulator; score the model it writes
# afterwards on a machine with MuJoCo, per task: tdflow plan maze-TASK --fb <out>/fb_maze_paper.safetensors
# --planner fb --episodes 10 --eval-seed 1000. Neither check has run on a GPU yet; both ran here with
# DEVICE=cpu QUICK=1 (the fb check then trains the tiny preset for 20 s).
set -o pipefail
export PYTHONPATH=src PYTHONUNBUFFERED=1
out=${OUT:-runs/gpu}
mkdir -p "$out"
dev=${DEVICE:-cuda}
extra=${QUICK:+--quick --presets tiny}
base=paper; [ -n "$QUICK" ] && base=tiny
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null | tee "$out/gpu.txt"
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" | tee -a "$out/gpu.txt"
if [ "${1:-speed}" = ring ]; then
  steps=40000; [ -n "$QUICK" ] && steps=200
  timeout 560 python3 -m tdflow.cli bench exact --world ring --methods td2-dd,mc-cfm --steps $steps --device "$dev" \
      --jobs 2 --run-dir "$out/ring-rows" --out "$out/ring.json" 2>&1 | grep -v Warning | tee "$out/ring.txt"
  exit
fi
if [ "${1:-speed}" = fb ]; then
  data=${2:?usage: bash scripts/gpu_check.sh fb DATA_DIR}
  preset=paper; secs=300; steps=; [ -n "$QUICK" ] && { preset=tiny; secs=20; steps="--steps 1000000"; }
  # Table 8's maze preset (batch 1024, 1024-wide F and pi); --max-seconds stops the updates after $secs s.
  timeout 470 python3 -m tdflow.cli train-fb maze --data "$data" --preset $preset $steps --max-seconds $secs \
      --episodes 0 --device "$dev" --no-progress --out "$out/fb_maze_$preset.safetensors" \
      --json "$out/fb_maze_$preset.json" 2>&1 | grep -v Warning | tee "$out/fb.txt"
  exit
fi
# (a)-(d) at the paper size and the cpu preset: fp32 (TF32), bf16 autocast, bf16 + torch.compile.
timeout 420 python3 -m tdflow.cli bench speed --device "$dev" ${extra:---presets paper,cpu --repeats 10} \
    --methods td2-cfm,td-cfm,td2-dd,vae --precisions fp32,bf16,bf16+compile \
    --json "$out/speed.json" 2>&1 | grep -v Warning | tee "$out/speed.txt"
# Scaling in state dim, width, batch and gamma.
timeout 150 python3 -m tdflow.cli bench speed --device "$dev" --presets tiny --methods mc-cfm --precisions fp32 \
    --no-reference --scaling --scaling-preset $base ${QUICK:+--quick} --repeats 5 \
    --json "$out/scaling.json" 2>&1 | grep -v Warning | tee "$out/scaling.txt"
# One GPI planning step at the paper's settings (256 candidates x 128 samples, paper-multi GHM,
# Table 8 FB; untrained networks of those sizes, no simulator needed), per planning domain and precision.
study=paper; [ -n "$QUICK" ] && study=tiny
for dom in maze walker cheetah; do
  for prec in fp32 bf16; do
    timeout 60 python3 -m tdflow.cli bench plan-latency --device "$dev" --domain $dom \
        --study $study --precision $prec --repeats 5 \
        --json "$out/plan_latency_${dom}_${prec}.json" 2>&1 | grep -v Warning | tee -a "$out/plan_latency.txt"
  done
done
