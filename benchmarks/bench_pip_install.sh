#!/usr/bin/env bash
# The README's install into a new venv, with and without --no-compile, one after the other in one
# run (pip's cache as it is: run it twice to see both warm), and the first import of what the
# demo uses afterwards (where PYTHONDONTWRITEBYTECODE is set, every import compiles again).
#   bash benchmarks/bench_pip_install.sh [WORK_DIR]     # default: a new temporary folder
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-$(mktemp -d)}"
now() { date +%s.%N; }
secs() { python3 -c "import sys; print(f'{float(sys.argv[2]) - float(sys.argv[1]):.1f}')" "$1" "$2"; }
echo "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; PYTHONDONTWRITEBYTECODE=${PYTHONDONTWRITEBYTECODE:-unset}"
declare -A pip imp
for mode in compile no-compile; do
  flag=""; [ "$mode" = no-compile ] && flag="--no-compile"
  t0=$(now)
  python3 -m venv "$dir/$mode" && "$dir/$mode/bin/pip" install -q $flag -e "$repo[dev]" torch==2.14.1 torchvision==0.29.1 2> "$dir/$mode.err"
  t1=$(now)
  "$dir/$mode/bin/python" -c "import torch, torchvision, faiss, h5py, matplotlib.pyplot, rich, click, PIL, crplace_cli.cli"
  t2=$(now)
  pip[$mode]=$(secs "$t0" "$t1"); imp[$mode]=$(secs "$t1" "$t2")
  echo "$mode: pip ${pip[$mode]} s, first import ${imp[$mode]} s"
done
python3 -c "import sys; a, b, c, d = map(float, sys.argv[1:]); print(f'no-compile / compile: pip {b / a:.2f}, pip + first import {(b + d) / (a + c):.2f}')" \
  "${pip[compile]}" "${pip[no-compile]}" "${imp[compile]}" "${imp[no-compile]}"
