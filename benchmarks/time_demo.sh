#!/usr/bin/env bash
# The README's first command from a clean clone of this repository, timed: pip install, then
# `crplace demo` (which prints the time and peak memory of each of its steps).
#   bash benchmarks/time_demo.sh [--slowdown K] [--isa ISA] [CLONE_DIR]   # default: a new temporary folder
# Prints the commit, the machine (CPU model, cores), pip and demo seconds, the demo's own timing lines
# and its test R@1 (the model, it re-ranked by bev-align, the thumbnail baseline).
#
# --slowdown K emulates a machine whose cores are K times slower (issue 14: a 2-core Intel Xeon at
# 2.0 GHz runs the demo about 2x slower than a recent 2-core host): K - 1 busy-looping processes
# are pinned to each core for the whole run, so the scheduler gives every thread of pip and the
# demo about 1/K of a core, in its serial steps as in its parallel ones. The spinners touch no
# memory, so caches and memory bandwidth stay the host's: an emulation, not that machine. It is
# pessimistic for torch's steps (train, build-db, encode): its two OpenMP threads wait for each other
# whenever the scheduler gives a core to a spinner, so there they slow ~3x, not 2x (measured at
# 34d307a on a 2-core AMD EPYC: synth 1.95x, train 3.0x, build-db 2.8x, encode queries 2.9x).
#
# --isa ISA caps oneDNN (torch's CPU convolutions) at that instruction set (ONEDNN_MAX_CPU_ISA), for
# pip and the demo: AVX512_CORE_VNNI runs it as a Skylake / Cascade Lake Xeon would (AVX-512, no
# bf16), so training takes the fp32 path (crplace_cli/train.py cpu_has_native_bf16) instead of this
# CPU's native bf16. Numpy, synth's engine, is not capped: such a Xeon has its AVX-512 paths too.
set -euo pipefail
slow=1
isa=""
while [ $# -gt 0 ]; do
  case "$1" in
    --slowdown) slow="${2:-}"; shift; [ $# -eq 0 ] || shift;;
    --isa) isa="${2:-}"; shift; [ $# -eq 0 ] || shift
           # oneDNN ignores a name it does not know, which would leave the run in bf16 unnoticed
           case "${isa^^}" in
             SSE41|AVX|AVX2|AVX2_VNNI|AVX2_VNNI_2|AVX512_CORE|AVX512_CORE_VNNI|AVX512_CORE_BF16|AVX512_CORE_FP16|AVX512_CORE_AMX|AVX512_CORE_AMX_FP16|AVX10_1_512|AVX10_1_512_AMX|AVX10_1_512_AMX_FP16) ;;
             *) echo "time_demo.sh: --isa takes a oneDNN ISA name (e.g. AVX512_CORE_VNNI), not '$isa'" >&2; exit 2;;
           esac
           export ONEDNN_MAX_CPU_ISA="$isa";;
    -*) echo "time_demo.sh: unknown option '$1' (--slowdown K, --isa ISA, then CLONE_DIR)" >&2; exit 2;;
    *) break;;
  esac
done
case "$slow" in ''|0|*[!0-9]*) echo "time_demo.sh: --slowdown takes a whole number >= 1, not '$slow'" >&2; exit 2;; esac
repo="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-$(mktemp -d)}"
git clone -q "$repo" "$dir/crplace"
cd "$dir/crplace"
spinners=()
trap '[ ${#spinners[@]} -eq 0 ] || kill "${spinners[@]}" 2>/dev/null || true' EXIT
# a fixed piece of pure-Python work on every core at once: its seconds before and after the
# spinners start are the slowdown the emulation actually gives
calibrate() {
  python3 -c "
import os, time
from multiprocessing import Pool
def work(_):
    t = time.perf_counter(); s = 0
    for i in range(20_000_000): s += i
    return time.perf_counter() - t
with Pool(len(os.sched_getaffinity(0))) as p: print(max(p.map(work, range(len(os.sched_getaffinity(0))))))"
}
if [ "$slow" -gt 1 ]; then
  before=$(calibrate)
  for cpu in $(python3 -c "import os; print(*sorted(os.sched_getaffinity(0)))"); do
    for _ in $(seq 2 "$slow"); do taskset -c "$cpu" sh -c 'while :; do :; done' & spinners+=($!); done
  done
  after=$(calibrate)
  python3 -c "import sys; print(f'emulation check: a fixed CPU task on every core {float(sys.argv[1]):.2f} s alone, {float(sys.argv[2]):.2f} s beside the spinners: {float(sys.argv[2]) / float(sys.argv[1]):.2f}x slower')" "$before" "$after"
fi
echo "commit $(git rev-parse --short HEAD); $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores$([ "$slow" -gt 1 ] && echo ", each shared with $((slow - 1)) spinner(s): ~${slow}x slower cores (--slowdown $slow)")$([ -n "$isa" ] && echo ", oneDNN capped at $isa (--isa)")"
t0=$(date +%s.%N)
python3 -m venv .venv && .venv/bin/pip install -q --no-compile -e '.[dev]' torch==2.14.1 torchvision==0.29.1 2> pip.err
t1=$(date +%s.%N)
.venv/bin/crplace demo --workdir demo-work > demo.out 2> demo.err
t2=$(date +%s.%N)
python3 -c "import sys; a, b, c = map(float, sys.argv[1:]); print(f'pip {b - a:.0f} s, demo {c - b:.0f} s, total {c - a:.0f} s')" "$t0" "$t1" "$t2"
grep -E "^timings|^peak memory" demo.out
# the demo's test R@1 per condition: the trained model, it re-ranked by bev-align (models that read
# radar), and the non-learned camera baseline
.venv/bin/python - <<'PY'
import json, os
def r1(path):
    if not os.path.exists(path):
        return None
    e = json.load(open(path))
    return [e["recall"]["1"]] + [e["conditions"][c]["recall"]["1"] for c in ("clear", "rain", "night")]
rows = {"model": r1("demo-work/eval.json"), "model + bev-align": r1("demo-work/eval-bev-align.json")}
b = json.load(open("demo-work/baseline.json"))["camera"]
rows["thumbnail baseline"] = [b.get(c) for c in ("all", "clear", "rain", "night")]
fmt = lambda v: "-" if v is None else f"{100 * v:.1f}"
for name, v in rows.items():
    if v is not None:
        print(f"test R@1 all / clear / rain / night, {name}: " + " / ".join(fmt(x) for x in v))
PY
