"""Querying new scans: one scene straight from a dataroot vs preprocessing the whole dataroot.

Before issue 15, `crplace query MAP DATAROOT --scene NAME` preprocessed the whole dataroot into a
temporary cache first; now it reads and preprocesses only that scene's samples, in memory. In one
run, on the demo city (an untrained `small` checkpoint: the weights do not change the cost):

1. `crplace preprocess DATAROOT` at the model's image size (what every dataroot query used to pay),
   and `crplace query MAP DATAROOT --scene NAME --json` (the whole command, imports included),
   both as subprocesses in one process each (torch on 1 thread); printed: wall and CPU seconds
   (user + system, the steadier measure on a shared machine) and their ratios (goal <= 0.2);
2. the per-sample cost of a streamed query (read + preprocess + encode, batches of 8) on two
   synthetic sizes, with the one-off table loading printed apart: the per-sample cost must not
   grow with the dataroot's size (goal: larger/smaller ratio near 1).

usage: .venv/bin/python benchmarks/bench_query_scene.py [--city DIR] [--small-preset tiny]
  --city: a demo city (`crplace synth DIR --preset demo`, ~2-4 min); default: generated here.
  The smaller dataset is generated here with the city's camera image size.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLI = [sys.executable, "-m", "crplace_cli.cli"]


def crplace(*args, stdin: str | None = None) -> tuple:
    """(wall seconds, CPU seconds) of one `crplace` command in a subprocess (fails loudly). CPU time
    (user + system) is the steadier of the two on a shared machine."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    r = subprocess.run(CLI + [str(a) for a in args], input=stdin, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       text=True, env=env)
    wall = time.perf_counter() - t
    if r.returncode:
        raise SystemExit(f"crplace {' '.join(map(str, args))} failed: {r.stderr.strip()}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def synth(out: Path, preset: str, image_size=None) -> Path:
    from crplace_cli.synth.generate import SynthOptions, generate

    generate(out, SynthOptions(preset=preset, image_size=image_size, workers=2))
    return out


def camera_size(root: Path, version: str) -> tuple:
    """(W, H) of the first CAM_FRONT image of a dataset."""
    from PIL import Image

    from crplace_cli.nuscenes import open_dataset

    ds = open_dataset(root, version)
    s = ds.table("sample")[0]
    with Image.open(ds.path(ds.sample_data(s, "CAM_FRONT"))) as im:
        return im.size


def scene_of(src, location="boston-seaport", skip=0) -> tuple:
    """(name, tokens) of a scene of `location` with the median sample count (`skip`: the next ones)."""
    by = {}
    for t, s in src.order:
        by.setdefault(s, []).append(t)
    names = [n for n in by if src.locations(by[n][:1]) == [location]]
    names.sort(key=lambda n: (len(by[n]), n))
    name = names[(len(names) // 2 + skip) % len(names)]
    return name, by[name]


def per_sample_cost(root: Path, version: str, ckpt: Path, batch_size: int = 8) -> dict:
    """Streamed encode of one scene in this process: table-loading and per-sample CPU seconds."""
    import torch

    import models
    from crplace_cli.dataroot import DatarootSamples
    from crplace_cli.encode import encode_batch

    net = models.load_checkpoint(ckpt).eval()
    t = time.process_time()
    src = DatarootSamples(str(root), [version], net.config.image_size)
    t_open = time.process_time() - t
    name, tokens = scene_of(src)
    t = time.process_time()
    for s in range(0, len(tokens), batch_size):
        encode_batch(net, src.batch(tokens[s:s + batch_size]), torch.device("cpu"))
    t_stream = time.process_time() - t
    return {"samples": len(src.order), "scene": name, "n": len(tokens), "open_s": t_open,
            "per_sample_s": t_stream / len(tokens)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", type=Path, default=None, help="demo city (default: synthesised here)")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--small-preset", default="tiny", help="preset of the smaller synthetic dataset")
    args = ap.parse_args()

    import torch

    import models
    from crplace_cli.dataroot import DatarootSamples

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench-query-scene-") as tmp:
        tmp = Path(tmp)
        city = args.city
        if city is None:
            print("synthesising the demo city (a few minutes) ...", file=sys.stderr)
            city = synth(tmp / "city", "demo")
        ckpt = tmp / "small.pt"
        torch.manual_seed(0)
        net = models.build_model("crplace", preset="small")
        models.save_checkpoint(ckpt, net)
        h, w = net.config.image_size
        src = DatarootSamples(str(city), [args.version], (h, w))
        q_scene, q_tokens = scene_of(src)
        m_scene, m_tokens = scene_of(src, skip=1)
        common = ["--version", args.version, "--threads", 1, "-q"]

        # 1. one scene from the dataroot vs the whole-dataroot preprocess it used to need
        t_map = crplace("build-db", city, "--sample", "-", "--checkpoint", ckpt, "-o", tmp / "map.h5", *common,
                        stdin="\n".join(m_tokens[:8]))
        t_query = crplace("query", tmp / "map.h5", city, "--scene", q_scene, "--json", *common)
        t_one = crplace("query", tmp / "map.h5", city, "--sample", q_tokens[0], "--json", *common)
        t_prep = crplace("preprocess", city, "--version", args.version, "-o", tmp / "cache", "--image-size", f"{h}x{w}",
                         "--workers", 0, "-q")
        print(f"dataset {city}: {len(src.order)} samples; model small (untrained) at {h}x{w}, CPU, 1 thread")
        print(f"{'':48} {'wall [s]':>9} {'CPU [s]':>9}")
        for label, (wall, cpu) in ((f"map: build-db --sample - (8 of {m_scene})", t_map),
                                   (f"query --scene {q_scene} ({len(q_tokens)} samples)", t_query),
                                   ("  its fixed part: query --sample (1 sample)", t_one),
                                   ("preprocess the whole dataroot (1 process)", t_prep)):
            print(f"{label:48} {wall:9.1f} {cpu:9.1f}")
        print(f"{'ratio query / whole preprocess (goal <= 0.2)':48} {t_query[0] / t_prep[0]:9.3f} {t_query[1] / t_prep[1]:9.3f}")

        # 2. per-sample cost of a streamed query on two dataset sizes (same camera image size)
        small = synth(tmp / "small", args.small_preset, image_size=camera_size(city, args.version))
        rows = [(args.small_preset, per_sample_cost(small, "v1.0-mini", ckpt)),
                ("demo city", per_sample_cost(city, args.version, ckpt))]
        print("\nstreamed query of one scene (read + preprocess + encode, batches of 8), in process, CPU seconds:")
        print(f"{'dataset':>12} {'samples':>8} {'scene':>12} {'n':>4} {'tables [s]':>11} {'per sample [s]':>15}")
        for label, r in rows:
            print(f"{label:>12} {r['samples']:8d} {r['scene']:>12} {r['n']:4d} {r['open_s']:11.2f} {r['per_sample_s']:15.3f}")
        a, b = rows[0][1], rows[1][1]
        print(f"per-sample cost ratio {b['samples']}-sample / {a['samples']}-sample dataset: "
              f"{b['per_sample_s'] / a['per_sample_s']:.2f}   (goal: ~1, flat in the dataroot's size)")


if __name__ == "__main__":
    main()
