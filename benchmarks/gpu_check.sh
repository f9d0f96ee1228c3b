#!/usr/bin/env bash
# GPU check (issue 10 item 6), for any machine with a CUDA GPU; well under 10 minutes on one H100.
#   bash benchmarks/gpu_check.sh            (from the repository root; PYTHON=... to pick the interpreter)
# 1. one paper-preset training step (4 tuples x (1 + 1 + 10) = 48 samples), bf16 autocast, GradCache chunk 12;
# 2. encoding 32 paper-preset samples;
# 3. the CUDA forward against the CPU forward on one sample (fp32, TF32 off; tolerance 1e-3 on the
#    L2-normalised descriptor, see EXACT_ATOL in gpu_check.py);
# 4. a 2-process DDP GradCache step when there are two GPUs or more.
# Every line of output is JSON (or a one-line note); exit status non-zero if a check fails.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
ngpu=$($PY -c "import torch; print(torch.cuda.device_count())")
if [ "$ngpu" -lt 1 ]; then echo "gpu_check: no CUDA device"; exit 1; fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader || true
timeout 300 $PY benchmarks/bench_train_memory.py --device cuda --bf16 --tuples 4 --negatives 10 --chunks 12 \
    --checkpointing none --json
timeout 120 $PY benchmarks/gpu_check.py encode
timeout 120 $PY benchmarks/gpu_check.py exactness | tee /dev/stderr | $PY -c "import json,sys; sys.exit(0 if json.loads(sys.stdin.read())['ok'] else 1)"
if [ "$ngpu" -ge 2 ]; then
    timeout 180 $PY -m torch.distributed.run --standalone --nproc_per_node 2 benchmarks/gpu_check.py ddp
else
    echo "gpu_check: one GPU, no DDP step"
fi
