"""Speed of `crplace synth`: key frames per second, where the time goes, and how busy each worker is.

    python benchmarks/bench_synth.py [--preset demo] [--workers 2] [--image-size WxH]
                                     [--compare-with /path/to/other/checkout] [--repeat 1] [--json]
                                     [--keep DIR]

Runs the generator as the CLI does (worker processes, temporary folder renamed at the end), each run
in a fresh process, and prints per run: wall seconds, key frames per second, MB written, the time
budget ratio (demo: 180 s on the 2-core machine of issue 14), the CPU seconds per stage and the
worker balance (busy time of each worker / the busiest one's).

Stages (exclusive CPU seconds, summed over the processes): in the workers `ray casting`
(render.ray_walls*), `camera shading` (the rest of render_camera), `jpeg encoding`, `lidar`,
`radar` (the rest of simulate_lidar / simulate_radar), `worker other`; in the main process
`pcd/bin encoding` (write_radar_pcd / write_lidar_bin without the file write), `file writes`
(open, write, rename of each data file: the generator does no fsync), `tables` (writer.close)
and `main other`.

--compare-with runs the same benchmark with another checkout's `crplace_cli` (e.g. the code before
a change), interleaved with this one's runs, and prints the time ratios, which are what to compare
on a shared machine.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = {"tiny": 20.0, "demo": 180.0}
WORKER_STAGES = ("ray casting", "camera shading", "jpeg encoding", "lidar", "radar", "worker other")
MAIN_STAGES = ("pcd/bin encoding", "file writes", "tables", "main other")


class StageTimer:
    """Exclusive CPU time of wrapped functions (a call's time minus that of the wrapped calls inside it)."""

    def __init__(self):
        self.t = defaultdict(float)
        self._stack = []

    def wrap(self, module, attr: str, stage: str) -> None:
        fn = getattr(module, attr, None)
        if fn is None:
            return
        timer = self

        def timed(*a, **k):
            timer._stack.append(0.0)
            t0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                dt = time.process_time() - t0
                inner = timer._stack.pop()
                timer.t[stage] += dt - inner
                if timer._stack:
                    timer._stack[-1] += dt
        setattr(module, attr, timed)


_STATE: dict = {}


def _timed_simulate(job):
    """simulate_scene in a worker, leaving its busy time and stage times in one file per scene."""
    timer = _STATE["timer"]
    timer.t.clear()
    t0 = time.process_time()
    out = _STATE["simulate"](job)
    busy = time.process_time() - t0
    stages = dict(timer.t)
    stages["worker other"] = busy - sum(stages.values())
    rec = {"pid": os.getpid(), "busy": busy, "stages": stages}
    (_STATE["logdir"] / f"{os.getpid()}-{time.monotonic_ns()}.json").write_text(json.dumps(rec))
    return out


def _child(args) -> None:
    """One generate() run with stage timers; prints one JSON line."""
    from crplace_cli.nuscenes import lidar, pcd, writer
    from crplace_cli.synth import generate as G, render as R, sensors as S

    timer = StageTimer()
    for mod in (R, S):
        timer.wrap(mod, "ray_walls", "ray casting")
        timer.wrap(mod, "ray_walls_dense", "ray casting")
        timer.wrap(mod, "ray_depth", "ray casting")
    timer.wrap(R, "render_camera", "camera shading")
    timer.wrap(G, "encode_jpeg", "jpeg encoding")
    timer.wrap(S, "simulate_lidar", "lidar")
    timer.wrap(S, "simulate_radar", "radar")
    for mod in (writer, pcd, lidar):
        timer.wrap(mod, "atomic_write_bytes", "file writes")
    timer.wrap(writer, "write_radar_pcd", "pcd/bin encoding")
    timer.wrap(writer, "write_lidar_bin", "pcd/bin encoding")
    timer.wrap(writer.NuScenesWriter, "close", "tables")
    logdir = Path(args.tmp) / "workers"
    logdir.mkdir(parents=True, exist_ok=True)
    _STATE.update(timer=timer, logdir=logdir, simulate=G.simulate_scene)
    G.simulate_scene = _timed_simulate
    size = tuple(int(v) for v in args.image_size.split("x")) if args.image_size else None
    out = Path(args.keep) if args.keep else Path(args.tmp) / args.preset
    c0, t0 = time.process_time(), time.perf_counter()
    res = G.generate(out, G.SynthOptions(preset=args.preset, workers=args.workers, image_size=size, overwrite=True))
    wall, main_cpu = time.perf_counter() - t0, time.process_time() - c0
    if args.workers <= 1:                 # scenes ran in this process: their time is not the main's own
        main_cpu -= sum(json.loads(p.read_text())["busy"] for p in logdir.iterdir())
    stages = defaultdict(float)
    busy = defaultdict(float)
    for p in logdir.iterdir():
        rec = json.loads(p.read_text())
        busy[rec["pid"]] += rec["busy"]
        for k, v in rec["stages"].items():
            stages[k] += v
    main = {k: timer.t.get(k, 0.0) for k in MAIN_STAGES[:-1]}
    main["main other"] = main_cpu - sum(main.values())
    stages.update(main)
    print(json.dumps({"wall_s": wall, "key_frames": res["tables"]["sample"], "bytes": res["bytes"],
                      "stages": dict(stages), "worker_busy_s": sorted(busy.values(), reverse=True)}))


def _run(code_root: Path, args, name: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--tmp", tmp, "--preset", args.preset,
               "--workers", str(args.workers)] + (["--image-size", args.image_size] if args.image_size else [])
        if args.keep:
            cmd += ["--keep", str(Path(args.keep).resolve() / name)]
        env = {**os.environ, "PYTHONPATH": str(code_root)}
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if r.returncode:
            sys.exit(f"bench_synth: run with {code_root} failed:\n{r.stderr[-3000:]}")
        return json.loads(r.stdout.strip().splitlines()[-1])


def _describe(name: str, res: dict, preset: str) -> str:
    kf, wall = res["key_frames"], res["wall_s"]
    cpu = sum(res["stages"].values())
    busy = res["worker_busy_s"]
    lines = [f"{name}: {wall:.1f} s wall, {kf} key frames, {kf / wall:.2f} key frames/s, {res['bytes'] / 1e6:.1f} MB"
             + (f", time/budget {wall / BUDGET_S[preset]:.2f} (budget {BUDGET_S[preset]:.0f} s on the issue-14 machine)"
                if preset in BUDGET_S else "")]
    lines.append(f"  CPU {cpu:.1f} s: " + ", ".join(f"{k} {res['stages'].get(k, 0.0):.1f} s ({100 * res['stages'].get(k, 0.0) / cpu:.0f}%)"
                                            for k in WORKER_STAGES + MAIN_STAGES))
    if busy:
        lines.append(f"  workers busy {', '.join(f'{b:.1f}' for b in busy)} s; balance (mean / max) "
                     f"{sum(busy) / len(busy) / max(busy):.2f}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--image-size", default=None)
    ap.add_argument("--compare-with", default=None, help="another checkout (folder holding crplace_cli/)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each code, interleaved")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", default=None, help="write each code's dataset to KEEP/this, KEEP/other (to compare bytes)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tmp", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args)
    codes = {"this": ROOT} | ({"other": Path(args.compare_with).resolve()} if args.compare_with else {})
    print(f"cpus: {os.cpu_count()}, load average: {os.getloadavg()[0]:.1f}, preset {args.preset}, workers {args.workers}",
          file=sys.stderr)
    runs = defaultdict(list)
    for _ in range(args.repeat):
        for name, root in codes.items():
            runs[name].append(_run(root, args, name))
    out = {}
    for name, rs in runs.items():
        best = min(rs, key=lambda r: r["wall_s"])
        out[name] = best
        if not args.json:
            print(_describe(f"{name} ({codes[name]})", best, args.preset))
    if "other" in runs:
        w = min(r["wall_s"] for r in runs["other"]) / min(r["wall_s"] for r in runs["this"])
        c = min(sum(r["stages"].values()) for r in runs["other"]) / min(sum(r["stages"].values()) for r in runs["this"])
        out["speedup"] = {"wall": w, "cpu": c}
        if not args.json:
            print(f"speed-up of this over other: wall {w:.2f}x, CPU {c:.2f}x (best of {args.repeat} interleaved runs each)")
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
