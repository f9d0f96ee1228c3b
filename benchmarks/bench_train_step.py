"""Where one training step of the demo's (and the tables') CRPlace goes, and what channels-last would save.

    .venv/bin/python benchmarks/bench_train_step.py --cache demo-work/cache [--steps 3] [--threads 1]

Issue 9's runs are step-starved (finding 136: twice the steps raised the last epoch's pooled val
R@1 on four seeds of four, four times the steps again on two), so the time of a step is what buys
epochs inside the tables' budget. This times the demo's step (`bench_demo_memory.demo_step`'s
shape: batch_size queries and as many positives, in-batch triplet loss, SGD; the image backbone
frozen, as in the demo and the tables; bf16 autocast where training uses it) split into decoding,
the forward of each part of the network (forward hooks on the network's children and on the
camera stream's: exclusive of nothing, so `camera` includes `camera.backbone`), the backward and
the optimiser step, as the mean over `--steps` steps after two warm-up steps.

Then, side by side in one run, the frozen backbone's forward on the same step's images in the
default (NCHW) memory format and in channels-last (NHWC), interleaved over `--rounds`: their ratio
is what converting the backbone would save on this CPU (not done in the code: the conv kernels
differ, so the rounding and every trained figure would change).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def timed_parts(model) -> dict:
    """Forward hooks adding each child's (and the camera stream's children's) forward seconds to a dict."""
    seconds: dict = {}

    def hook(name, m):
        def pre(_m, _i):
            _m._bench_t0 = time.perf_counter()

        def post(_m, _i, _o):
            seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - _m._bench_t0
        m.register_forward_pre_hook(pre)
        m.register_forward_hook(post)

    for name, child in model.named_children():
        hook(name, child)
        if name == "camera":
            for sub, grandchild in child.named_children():
                hook(f"camera.{sub}", grandchild)
    return seconds


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", required=True, help="a sample cache at the small preset's 64x192 (the demo's)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps (after two warm-up steps)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of the NCHW / NHWC backbone comparison")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    if a.steps < 1 or a.rounds < 1:
        ap.error("--steps and --rounds must be >= 1")
    import torch

    from bench_demo_memory import demo_model, demo_step
    from crplace_cli.cache import SampleCache, collate
    from crplace_cli.train import _autocast, precision

    torch.set_num_threads(a.threads)
    device = torch.device("cpu")
    with SampleCache(a.cache) as cache:
        cfg, model, opt, needs = demo_model(cache)
        tokens = cache.tokens("train")[:2 * cfg.batch_size]
        if len(tokens) < 2 * cfg.batch_size:
            raise SystemExit(f"{a.cache}: needs >= {2 * cfg.batch_size} training samples, has {len(tokens)}")
        amp = precision(device, True) == "bf16"
        parts = timed_parts(model)
        phases: dict = {}
        with _autocast(device, amp):   # as training steps (the descriptor head runs in fp32 inside it)
            for _ in range(2):
                demo_step(cfg, model, opt, cache, tokens, needs)
            parts.clear()
            for _ in range(a.steps):
                step = {}
                demo_step(cfg, model, opt, cache, tokens, needs, seconds=step)
                for k, v in step.items():
                    phases[k] = phases.get(k, 0.0) + v / a.steps
        total = sum(phases.values())
        print(f"{model.__class__.__name__} ({cfg.model}, {cfg.preset}), {len(tokens)} samples a step, "
              f"{'bf16' if amp else 'fp32'}, {a.threads} thread(s): step {total:.3f} s")
        print("  " + ", ".join(f"{k} {v:.3f} s ({v / total:.0%})" for k, v in phases.items()))
        print("  forward by part: " + ", ".join(f"{k} {v / a.steps:.3f} s" for k, v in
                                                sorted(parts.items(), key=lambda kv: -kv[1]) if v / a.steps >= 0.001))

        backbone = model.camera.backbone
        images = collate([cache.decode(t, needs) for t in tokens]).images
        x = images.flatten(0, 1).float()
        xc = x.contiguous(memory_format=torch.channels_last)
        times = {"nchw": [], "nhwc": []}
        with torch.no_grad(), _autocast(device, amp):
            for _ in range(a.rounds):
                for fmt, inp in (("nchw", x), ("nhwc", xc)):
                    backbone.to(memory_format=torch.channels_last if fmt == "nhwc" else torch.contiguous_format)
                    backbone(inp)  # warm-up of this format's primitives
                    t0 = time.perf_counter()
                    backbone(inp)
                    times[fmt].append(time.perf_counter() - t0)
        backbone.to(memory_format=torch.contiguous_format)
        nchw, nhwc = statistics.median(times["nchw"]), statistics.median(times["nhwc"])
        print(f"frozen backbone forward on the step's {x.shape[0]} images: NCHW {nchw:.3f} s, channels-last {nhwc:.3f} s, "
              f"NCHW / channels-last {nchw / nhwc:.2f}x (median of {a.rounds} interleaved rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
