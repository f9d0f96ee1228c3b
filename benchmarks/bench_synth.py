"""Speed and size of `crplace synth`: generation time, key frames per second, MB written.

    python benchmarks/bench_synth.py [--preset demo] [--workers 2] [--image-size WxH] [--keep DIR]

Runs the generator as the CLI does (worker processes, temp folder renamed at the end) and prints
one line per preset with the time, the key frames per second, the MB written and the per-table
counts, plus the budget ratio for `demo` (issue 3: under 3 minutes on 2 cores) and `tiny` (20 s).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crplace_cli.synth.generate import SynthOptions, generate  # noqa: E402

BUDGET_S = {"tiny": 20.0, "demo": 180.0}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", action="append", help="repeatable; default: tiny and demo")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--image-size", default=None)
    ap.add_argument("--keep", default=None, help="write here instead of a temporary folder")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.image_size.split("x")) if args.image_size else None
    print(f"cpus: {os.cpu_count()}, load average: {os.getloadavg()[0]:.1f}, workers: {args.workers}")
    for preset in args.preset or ["tiny", "demo"]:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(args.keep) / preset if args.keep else Path(tmp) / preset
            t0 = time.perf_counter()
            res = generate(out, SynthOptions(preset=preset, workers=args.workers, image_size=size, overwrite=True))
            dt = time.perf_counter() - t0
        kf = res["tables"]["sample"]
        line = {"preset": preset, "seconds": round(dt, 1), "key_frames": kf, "key_frames_per_s": round(kf / dt, 2),
                "MB": round(res["bytes"] / 1e6, 1), "image_size": res["image_size"],
                "sample_data": res["tables"]["sample_data"],
                "split": {k: v["n"] for k, v in res["split"].items()}}
        if preset in BUDGET_S:
            line["budget_s"] = BUDGET_S[preset]
            line["time_over_budget"] = round(dt / BUDGET_S[preset], 2)
        print(json.dumps(line) if args.json else
              f"{preset:6s} {dt:7.1f} s  {kf} key frames  {kf / dt:6.2f} kf/s  {res['bytes'] / 1e6:7.1f} MB  "
              f"split {line['split']}" + (f"  time/budget {line['time_over_budget']:.2f}" if "budget_s" in line else ""))


if __name__ == "__main__":
    main()
