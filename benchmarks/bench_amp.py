"""fp32 against bf16 mixed precision on the CPU, side by side in one process: training steps of the
demo's shape (small CRPlace, 8 queries + 8 positives, in-batch triplet loss, SGD) and encoding
(eval mode, no gradients, batch 8), alternating fp32 / bf16 rounds so both see the same machine.

    .venv/bin/python benchmarks/bench_amp.py --cache demo-work/cache [--steps 3] [--rounds 2] [--threads 2]

`crplace train` trains and validates in bf16 (torch.autocast) where the CPU has native bf16 (AMX
or AVX512-BF16, crplace_cli/train.py cpu_has_native_bf16) unless --no-amp; elsewhere bf16 would
be emulated, which this benchmark shows too when run there. Prints the CPU, whether it has native
bf16, the median times and the ratios fp32 / bf16.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="a sample cache at the small preset's 64x192 (the demo's)")
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per round and precision")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)

    import torch

    from bench_demo_memory import demo_model, demo_step
    from crplace_cli.cache import SampleCache, collate
    from crplace_cli.train import cpu_has_native_bf16

    torch.set_num_threads(a.threads)
    cache = SampleCache(a.cache, keep_decoded=True)
    cfg, model, opt, needs = demo_model(cache)
    tokens = list(cache.tokens("database"))[: 2 * cfg.batch_size]
    batch = collate([cache.decode(t, needs) for t in tokens[: cfg.batch_size]])
    demo_step(cfg, model, opt, cache, tokens, needs)  # warm-up (allocator, oneDNN primitives)

    times = {(kind, p): [] for kind in ("train step", "encode 8") for p in ("fp32", "bf16")}
    for _ in range(a.rounds):
        for p in ("fp32", "bf16"):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=p == "bf16"):
                demo_step(cfg, model, opt, cache, tokens, needs)  # warm-up of this precision
                for _ in range(a.steps):
                    t = time.perf_counter()
                    demo_step(cfg, model, opt, cache, tokens, needs)
                    times[("train step", p)].append(time.perf_counter() - t)
                model.eval()
                with torch.no_grad():
                    model(batch)
                    for _ in range(a.steps):
                        t = time.perf_counter()
                        model(batch)
                        times[("encode 8", p)].append(time.perf_counter() - t)
                model.train()
    print(f"{cpu_name()}, {os.cpu_count()} cores, torch {torch.__version__}, {a.threads} threads; "
          f"native bf16 (AMX / AVX512-BF16): {'yes' if cpu_has_native_bf16() else 'no'}")
    for kind in ("train step", "encode 8"):
        f32, b16 = (statistics.median(times[(kind, p)]) for p in ("fp32", "bf16"))
        print(f"{kind:10s}  fp32 {f32:.3f} s  bf16 {b16:.3f} s  fp32/bf16 {f32 / b16:.2f}x  "
              f"({len(times[(kind, 'fp32')])} each)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
