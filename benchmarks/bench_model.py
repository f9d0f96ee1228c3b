"""Per-stage time, FLOPs, achieved GFLOP/s (as a ratio to a same-run matmul) and peak memory of
encoding one sample with the CRPlace network, for the `paper` and `small` presets.

    .venv/bin/python benchmarks/bench_model.py                 # paper + small, 2 repeats
    .venv/bin/python benchmarks/bench_model.py --presets small --repeat 5 --json

Goals (issue 4, on `paper`): everything after the backbone <= 0.5 x the backbone's time, and
encoding one sample needs < 3 GB. Each preset runs in its own subprocess, so its peak RSS
(resource.getrusage maxrss) is its own; "encode peak" is the peak RSS after encoding minus the
RSS before it (model built, batch made; a lower bound), "process peak" is the whole process's
(interpreter + torch + model + encoding: an upper bound, and the number the goal is checked on).
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def matmul_gflops(torch, n: int = 1024, repeat: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(repeat):
        a @ b
    return 2 * n**3 * repeat / (time.perf_counter() - t) / 1e9


def child(preset: str, variant: str, repeat: int, threads: int) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    import models

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = models.build_model(variant, preset).eval()
    batch = models.example_batch(preset, batch_size=1)
    cam = net.camera
    B = batch.batch_size

    # The pipeline as stage closures (each takes the previous outputs from `st`).
    def stages():
        st = {}
        yield "backbone", lambda: st.__setitem__("f", cam.backbone_features(batch.images))
        yield "neck", lambda: st.__setitem__("x", cam.neck(st["f"]))
        yield "view transform", lambda: st.__setitem__("vt", cam.view_transform(st["x"], batch))
        yield "pooling", lambda: st.__setitem__("cb", cam.pool(*st["vt"], B))
        yield "bev downsample", lambda: st.__setitem__("c", cam.downsample(st["cb"]))
        yield "radar", lambda: st.__setitem__("r", net.radar_bev(batch))
        yield "BAMG", lambda: st.__setitem__("m", net.background_mask(batch))
        yield "BSF", lambda: st.__setitem__("bev", net.fuse(st["c"], st["r"], st["m"]))
        yield "head", lambda: st.__setitem__("d", net.head(st["bev"]))

    rss_before = _rss_mb()
    with torch.no_grad():
        net(batch)  # warm-up (also the memory peak of one encoding)
        encode_peak = _maxrss_mb() - rss_before
        times: dict[str, list[float]] = {}
        for _ in range(repeat):
            for name, fn in stages():
                t = time.perf_counter()
                fn()
                times.setdefault(name, []).append(time.perf_counter() - t)
        flops = {}
        for name, fn in stages():
            with FlopCounterMode(display=False) as fc:
                fn()
            flops[name] = fc.get_total_flops()
        t = time.perf_counter()
        for _ in range(repeat):
            net(batch)
        full = (time.perf_counter() - t) / repeat
    mm = matmul_gflops(torch)
    rows = []
    for name, ts in times.items():
        sec = statistics.median(ts)
        gf = flops[name] / 1e9
        rows.append({"stage": name, "ms": sec * 1e3, "gflop": gf, "gflops": gf / sec if sec > 0 else 0.0,
                     "vs_matmul": (gf / sec) / mm if sec > 0 else 0.0})
    backbone = rows[0]["ms"]
    after = sum(r["ms"] for r in rows[1:])
    return {"preset": preset, "variant": variant, "threads": threads, "repeat": repeat, "stages": rows,
            "forward_ms": full * 1e3, "after_backbone_over_backbone": after / backbone, "matmul_gflops": mm,
            "total_gflop": sum(r["gflop"] for r in rows), "encode_peak_mb": encode_peak,
            "process_peak_mb": _maxrss_mb(), "params_m": sum(p.numel() for p in net.parameters()) / 1e6}


def report(r: dict) -> str:
    lines = [f"== {r['variant']} / {r['preset']}  ({r['params_m']:.1f} M params, {r['threads']} threads, "
             f"median of {r['repeat']}; same-run matmul {r['matmul_gflops']:.0f} GFLOP/s)",
             f"{'stage':<16}{'ms':>9}{'GFLOP':>9}{'GFLOP/s':>9}{'x matmul':>10}"]
    for s in r["stages"]:
        lines.append(f"{s['stage']:<16}{s['ms']:>9.1f}{s['gflop']:>9.2f}{s['gflops']:>9.1f}{s['vs_matmul']:>10.2f}")
    lines.append(f"{'full forward':<16}{r['forward_ms']:>9.1f}{r['total_gflop']:>9.2f}")
    lines.append("(pooling is a sparse-matrix product: FlopCounterMode's count for it is not the arithmetic "
                 "done, so its GFLOP/s is not comparable)")
    ok_t = ("ok" if r["after_backbone_over_backbone"] <= 0.5 else "MISSED") if r["preset"] == "paper" else "n/a: the goal is for paper"
    ok_m = "ok" if r["process_peak_mb"] < 3072 else "MISSED"
    lines.append(f"after-backbone / backbone time: {r['after_backbone_over_backbone']:.2f}  (goal <= 0.5 on paper: {ok_t})")
    lines.append(f"memory: encode peak {r['encode_peak_mb']:.0f} MB, process peak {r['process_peak_mb']:.0f} MB  (goal: process peak < 3072 MB: {ok_m})")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", nargs="+", default=["paper", "small"])
    ap.add_argument("--variant", default="crplace")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", action="store_true", help="print one JSON object per preset instead of tables")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child, a.variant, a.repeat, a.threads)))
        return
    for p in a.presets:
        cmd = [sys.executable, __file__, "--child", p, "--variant", a.variant, "--repeat", str(a.repeat), "--threads", str(a.threads)]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode:
            sys.stderr.write(out.stderr)
            sys.exit(f"bench_model: preset {p} failed")
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(json.dumps(r) if a.json else report(r), flush=True)


if __name__ == "__main__":
    main()
