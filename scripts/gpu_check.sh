#!/usr/bin/env bash
# The speed bench's GPU table and the paper-setting planning latency in one prepared run (<= 10 minutes) on a lent device machine, whose image has
# PyTorch (CUDA) but not MuJoCo/POT: nothing imported here needs them. Written before any GPU was
# lent to this project; it has only been run here with --device cpu --quick. Usage, from the repo root:
#     bash scripts/gpu_check.sh            # writes $OUT (device tool) or runs/gpu
set -o pipefail
export PYTHONPATH=src PYTHONUNBUFFERED=1
out=${OUT:-runs/gpu}
mkdir -p "$out"
dev=${DEVICE:-cuda}
extra=${QUICK:+--quick --presets tiny}
base=paper; [ -n "$QUICK" ] && base=tiny
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null | tee "$out/gpu.txt"
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" | tee -a "$out/gpu.txt"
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
