"""Where the demo's training memory beyond the model and one batch goes (issue 14 item 4): glibc
keeping freed blocks. Peak memory and step time with glibc's default policy, with a fixed mmap
threshold (every block of that size or more its own mapping, returned to the OS when freed; fixing
it also stops glibc raising the threshold up to 32 MiB as large blocks are freed), and with
malloc_trim after every step, side by side in one run.

    .venv/bin/python benchmarks/bench_malloc.py --cache demo-work/cache [--steps 6 --rounds 2]
    .venv/bin/python benchmarks/bench_malloc.py --cache demo-work/cache --modes default,trim,fixed --threshold 4194304
    .venv/bin/python benchmarks/bench_malloc.py --cache demo-work/cache --modes default,nostore --distinct --steps 40 --rounds 1

`nostore` keeps no decoded sample (decode on every use; every other mode keeps them, as `crplace
train --in-memory` does). With `--distinct` every step draws samples not seen before (train, then
database), so the store grows through the run as on a large --extra-anchors union; compare the
RSS at the end too. (Commit ef2b604 also had a `heap` mode beside a store that kept its arrays in
anonymous memory maps: 40 distinct steps on the demo cache, 142 MB kept, peak 2767 / 2646 MB and
2555 / 2430 MB at the end with maps / heap: the maps did not help, and were removed.)

Each setting runs in its own child process (a process's peak RSS is its own), alternating
default, fixed, default, fixed, ... so that both see the same machine load. A child builds the
small CRPlace model, keeps the decoded samples in memory and runs `--steps` training steps of the
demo's shape (8 queries + 8 positives, forward + backward + SGD) and one encoding pass over 64
database samples; it reports its peak RSS (getrusage) and the median step time. Printed: one row
per child, then the medians per setting and each setting's ratios to the default.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def current_rss_mb() -> float:
    """Resident memory now (VmRSS of /proc/self/status), MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def child(cache_path: str, steps: int, mode: str, threads: int, threshold: int, distinct: bool = False) -> dict:
    import ctypes

    import torch

    from bench_demo_memory import demo_model, demo_step  # this script's folder is on sys.path
    from crplace_cli.cache import SampleCache, collate

    libc = ctypes.CDLL(None)
    applied = bool(libc.mallopt(-3, threshold)) if mode == "fixed" else mode == "trim"  # -3 = M_MMAP_THRESHOLD
    from crplace_cli.train import freed_memory_trimmer

    trim = freed_memory_trimmer() if mode == "trim" else None  # what crplace train calls after each step
    torch.set_num_threads(threads)
    from crplace_cli.cache import DecodedStore

    cache = SampleCache(cache_path, keep_decoded=None if mode == "nostore" else DecodedStore())
    cfg, model, opt, needs = demo_model(cache)
    train_tok, db_tok = cache.tokens("train"), cache.tokens("database")
    pool = train_tok + db_tok if distinct else train_tok
    b = cfg.batch_size
    times = []
    for s in range(steps):
        toks = [pool[(s * 2 * b + i) % len(pool)] for i in range(2 * b)]
        t0 = time.perf_counter()
        demo_step(cfg, model, opt, cache, toks, needs)
        if trim is not None:
            trim()
        times.append(time.perf_counter() - t0)
    model.eval()
    with torch.inference_mode():
        for s in range(0, 64, 16):
            model(collate([cache.decode(t, needs) for t in db_tok[s:s + 16]]))
    held = cache._decoded.nbytes / 2**20 if cache._decoded is not None else 0.0
    return {"mode": mode, "applied": applied, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "rss_mb": current_rss_mb(), "held_mb": held, "step_s": statistics.median(times[1:] or times)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", required=True, help="a sample cache at the small preset's 64x192 (the demo's)")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2, help="default/fixed pairs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--threshold", type=int, default=None, help="bytes for the fixed setting (default: 131072, glibc's initial value)")
    ap.add_argument("--modes", default="default,fixed", help="comma-separated: default, fixed, trim (malloc_trim after each step), nostore (no decoded sample kept)")
    ap.add_argument("--distinct", action="store_true", help="every step new samples (train, then database): the store grows")
    ap.add_argument("--child", choices=("default", "fixed", "trim", "nostore"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    threshold = a.threshold or 128 * 1024  # glibc's initial threshold
    if a.child:
        print(json.dumps(child(a.cache, a.steps, a.child, a.threads, threshold, a.distinct)))
        return 0
    modes = a.modes.split(",")
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    rows = []
    for r in range(a.rounds):
        for mode in modes:
            out = subprocess.run([sys.executable, __file__, "--cache", a.cache, "--steps", str(a.steps), "--threads",
                                  str(a.threads), "--threshold", str(threshold), "--child", mode] + (["--distinct"] if a.distinct else []),
                                 env=env, check=True, capture_output=True, text=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"round {r + 1} {mode:7s}: peak {row['peak_mb']:.0f} MB, at the end {row['rss_mb']:.0f} MB with "
                  f"{row['held_mb']:.0f} MB of kept samples, median step {row['step_s']:.2f} s"
                  + ("" if mode == "default" or row["applied"] else "  (mallopt not applied)"), flush=True)
    med = {m: {k: statistics.median(r[k] for r in rows if r["mode"] == m) for k in ("peak_mb", "rss_mb", "held_mb", "step_s")} for m in modes}
    print(f"fixed threshold: {threshold} bytes")
    for m in modes:
        print(f"{m:7s}: peak {med[m]['peak_mb']:.0f} MB, at the end {med[m]['rss_mb']:.0f} MB (kept samples "
              f"{med[m]['held_mb']:.0f} MB), step {med[m]['step_s']:.2f} s (median of {a.rounds})")
    for m in modes:
        if m != "default" and "default" in med:
            print(f"{m} / default: peak memory {med[m]['peak_mb'] / med['default']['peak_mb']:.2f}x, "
                  f"memory at the end {med[m]['rss_mb'] / med['default']['rss_mb']:.2f}x, "
                  f"step time {med[m]['step_s'] / med['default']['step_s']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
