"""build-db speed against the model's own forward speed, side by side in one run (issue 14 item 3),
and the loader's decode speed alone (issue 10 item 4).

    .venv/bin/python benchmarks/bench_encode.py                          # small preset, 64x192
    .venv/bin/python benchmarks/bench_encode.py --cache /work/exp/cache --passes 1
    .venv/bin/python benchmarks/bench_encode.py --preset paper --variant bevfusion-r --passes 1

Figures, each in samples/s at the same batch size, on the same samples:
- `forward`: the model alone on batches decoded beforehand (inference mode): the ceiling, timed
  just before and just after each build-db row (mean), as the machine may be shared;
- `loader`: `loader.iter_batches` alone (HDF5 read + JPEG decode + collate), per worker count;
- `in-memory loader`: the same batches from a cache opened with `keep_decoded` (train
  --in-memory) once every sample was decoded, and the decoded bytes it holds per sample;
- `build-db`: `encode.encode_cache` end to end (loader overlapped with the model, descriptor file
  and FAISS index written), per worker count; `ratio` = build-db / forward (goal >= 0.8).
The cache is only read. Without `--cache`, a tiny synthetic city (crplace synth --preset tiny) is
made and preprocessed at the preset's image size in a temporary directory. Every sample of the
cache's sets is encoded once per pass (`--passes`, each pass its own output file).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def make_cache(tmp: str, image_size) -> str:
    from crplace_cli.preprocess import PreprocessConfig, preprocess
    from crplace_cli.synth.generate import SynthOptions, generate

    city, cache = os.path.join(tmp, "city"), os.path.join(tmp, "cache")
    generate(city, SynthOptions(preset="tiny", seed=0, version="v1.0-mini", overwrite=True))
    preprocess(city, ["v1.0-mini"], cache, PreprocessConfig(image_size=tuple(image_size)))
    return cache


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cache", default=None, help="Sample cache to read (default: make a tiny synthetic one).")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--variant", default="crplace")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--max-samples", type=int, default=None, help="Use at most this many samples of the cache.")
    ap.add_argument("--workers", default="0,1,2", help="Loader worker counts to time.")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    import numpy as np
    import torch

    import models
    from crplace_cli import encode
    from crplace_cli.cache import Needs, SampleCache
    from crplace_cli.loader import iter_batches

    torch.manual_seed(0)
    cfg = models.config_for(a.variant, a.preset)
    with tempfile.TemporaryDirectory(prefix="bench-encode-") as tmp:
        cache_path = a.cache or make_cache(tmp, cfg.image_size)
        with SampleCache(cache_path) as c:
            net = models.build_model(a.variant, a.preset, image_size=tuple(c.image_size)).eval()
            tokens = list(dict.fromkeys(t for s in c.split for t in c.split[s]))  # build-db --scene order
            names = c.meta(tokens)["scene_names"]
            scenes = []
            for sc in dict.fromkeys(names):  # whole scenes, up to --max-samples
                if a.max_samples and scenes and sum(x in scenes for x in names) >= a.max_samples:
                    break
                scenes.append(sc)
            tokens = [t for t, sc in zip(tokens, names) if sc in scenes]
            ckpt = os.path.join(tmp, "model.pt")
            models.save_checkpoint(ckpt, net)
            needs = Needs.of(net)
            groups = [tokens[s:s + a.batch_size] for s in range(0, len(tokens), a.batch_size)]
            n = len(tokens) * a.passes

            batches = [c.batch(g, needs=needs) for g in groups]

            def forward_rate():
                with torch.inference_mode():
                    t = time.perf_counter()
                    for _ in range(a.passes):
                        for b in batches:
                            net(b)
                    return n / (time.perf_counter() - t)

            forward_rate()  # warm-up
            res = {"cache": os.path.abspath(cache_path) if a.cache else "tiny synthetic city", "preset": a.preset,
                   "variant": a.variant, "image_size": list(c.image_size), "batch_size": a.batch_size,
                   "samples": len(tokens), "passes": a.passes, "torch_threads": torch.get_num_threads(),
                   "needs": needs._asdict(), "rows": []}
            for w in [int(x) for x in a.workers.split(",")]:
                row = {"loader_workers": w}
                t = time.perf_counter()
                for _ in range(a.passes):
                    for _b in iter_batches(c, groups, needs, workers=w):
                        pass
                row["loader"] = n / (time.perf_counter() - t)
                fwd = [forward_rate()]  # forward just before and just after build-db: a noisy machine
                t = time.perf_counter()
                for p in range(a.passes):
                    out = os.path.join(tmp, f"db-{w}-{p}.h5")
                    encode.encode_cache(cache_path, out, ckpt, scenes=scenes, batch_size=a.batch_size, device="cpu",
                                        loader_workers=w, dataset="bench")
                    os.remove(out)
                row["build_db"] = n / (time.perf_counter() - t)
                fwd.append(forward_rate())
                row["forward"] = float(np.mean(fwd))
                row["ratio"] = row["build_db"] / row["forward"]
                res["rows"].append({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()})
            with SampleCache(cache_path, keep_decoded=True) as mem:  # --in-memory: decoded once, then collate only
                for _b in iter_batches(mem, groups, needs):
                    pass
                t = time.perf_counter()
                for _ in range(a.passes):
                    for _b in iter_batches(mem, groups, needs):
                        pass
                res["loader_in_memory"] = round(n / (time.perf_counter() - t), 2)
                res["in_memory_kb_per_sample"] = round(mem._decoded.nbytes / len(mem._decoded) / 1024, 1)
    if a.json:
        print(json.dumps(res))
    else:
        print(f"{res['variant']}/{res['preset']} at {res['image_size'][0]}x{res['image_size'][1]}, batch {a.batch_size}, "
              f"{res['samples']} samples x {a.passes} passes, {res['torch_threads']} torch threads, cache {res['cache']}")
        print(f"reads: {res['needs']}")
        print(f"{'loader workers':>15} {'loader/s':>9} {'build-db/s':>11} {'forward/s':>10} {'build-db/forward':>17}")
        for r in res["rows"]:
            print(f"{r['loader_workers']:>15} {r['loader']:>9.1f} {r['build_db']:>11.1f} {r['forward']:>10.1f} {r['ratio']:>17.2f}")
        print(f"in-memory loader (--in-memory, after the first pass): {res['loader_in_memory']:.1f} samples/s, "
              f"{res['in_memory_kb_per_sample']:.0f} KB held per sample")
    return res


if __name__ == "__main__":
    main()
