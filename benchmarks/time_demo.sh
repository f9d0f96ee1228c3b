#!/usr/bin/env bash
# The README's first command from a clean clone of this repository, timed: pip install, then
# `crplace demo` (which prints the time and peak memory of each of its steps).
#   bash benchmarks/time_demo.sh [CLONE_DIR]      # default: a new temporary folder
# Prints the commit, the machine (CPU model, cores), pip and demo seconds, and the demo's own lines.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-$(mktemp -d)}"
git clone -q "$repo" "$dir/crplace"
cd "$dir/crplace"
echo "commit $(git rev-parse --short HEAD); $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores"
t0=$(date +%s.%N)
python3 -m venv .venv && .venv/bin/pip install -q --no-compile -e '.[dev]' torch==2.14.1 torchvision==0.29.1 2> pip.err
t1=$(date +%s.%N)
.venv/bin/crplace demo --workdir demo-work > demo.out 2> demo.err
t2=$(date +%s.%N)
python3 -c "import sys; a, b, c = map(float, sys.argv[1:]); print(f'pip {b - a:.0f} s, demo {c - b:.0f} s, total {c - a:.0f} s')" "$t0" "$t1" "$t2"
grep -E "^timings|^peak memory" demo.out
