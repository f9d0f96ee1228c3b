"""Peak memory of one training step at the paper preset against tuples per step, GradCache chunk
size and activation checkpointing (issue 10 item 5), and the predicted memory of the paper's step.

    .venv/bin/python benchmarks/bench_train_memory.py                       # CPU: bounded, ~minutes
    .venv/bin/python benchmarks/bench_train_memory.py --device cuda --tuples 1,2,4 --chunks 4,12,48 --negatives 10
    .venv/bin/python benchmarks/bench_train_memory.py --checkpointing all,none --chunks 1,3 --tuples 1,2 --tuples-chunk 1

It prints one line per configuration, then a table of the rows, the flatness in tuples per step
(peak at each tuples count against the fewest, same chunk) and the predicted paper step per
checkpointing mode.

Each configuration runs one step (GradCache phases 1-3 of crplace_cli/gradcache.py, SGD with
momentum, depth loss on) in its own subprocess on random `models.example_batch` samples. Memory:
CUDA `torch.cuda.max_memory_allocated`; CPU the peak RSS (getrusage) minus the RSS before the
step (model, optimiser and the step's input batch already in memory: the step's own
activations and gradients). On CPU the paper preset costs seconds per sample, so the defaults are
one tuple with one negative; the prediction for the paper's step (4 tuples x (2 + 10) = 48
samples) is base + 48 x input + activations(chunk), with activations per sample fitted on the
measured chunks (they grow linearly in the chunk) and the input batch per sample measured.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def child(tuples: int, negatives: int, chunk: int, ckpt: str | None, device: str, bf16: bool) -> dict:
    import torch

    import models
    from crplace_cli.gradcache import enable_checkpointing, grad_cache_step
    from crplace_cli.train import triplet_loss
    from models.depth import depth_loss, depth_targets

    torch.manual_seed(0)
    dev = torch.device(device)
    net = models.build_model("crplace", "paper").to(dev).train()
    enable_checkpointing(net, ckpt)
    opt = torch.optim.SGD(net.parameters(), lr=1e-3, momentum=0.9, weight_decay=1e-3)
    n = tuples * (2 + negatives)
    batch = models.example_batch("paper", batch_size=n).to(dev)
    cfg = net.config

    def loss_fn(d):
        return triplet_loss(d[:tuples], d[tuples:2 * tuples], d[2 * tuples:].reshape(tuples, negatives, -1), 0.1)

    def depth_term(out, sub):
        return depth_loss(out["depth"].float(), sub.depth, cfg), int((depth_targets(sub.depth, cfg).amax(-1) > 0).sum())

    def autocast():
        import contextlib

        return torch.autocast(dev.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated() / 2**20
    else:
        before = _rss_mb()
    t = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss = grad_cache_step(net, batch, loss_fn, chunk, dev, depth_term, autocast=autocast)
    opt.step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    input_mb = sum(v.numel() * v.element_size() for v in vars(batch).values() if torch.is_tensor(v)) / 2**20
    return {"tuples": tuples, "negatives": negatives, "samples": n, "chunk": min(chunk, n), "checkpointing": ckpt or "none",
            "device": device, "bf16": bf16, "before_mb": round(before, 1), "peak_mb": round(peak, 1),
            "step_mb": round(peak - before, 1), "input_mb_per_sample": round(input_mb / n, 2),
            "seconds": round(time.perf_counter() - t, 1), "loss": round(float(loss), 4)}


def run_child(args) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(args)]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": ROOT})
    if out.returncode:
        return {**args, "error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else f"exit {out.returncode}"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def predict(rows: list, tuples: int = 4, negatives: int = 10, chunk: int = 12) -> dict:
    """Paper step memory from the measured rows of one checkpointing mode: step memory is linear
    in the chunk (activations) -> fit on the measured chunks; plus the inputs of 48 samples."""
    ok = [r for r in rows if "error" not in r]
    if len({r["chunk"] for r in ok}) < 2:
        return {}
    xs = [r["chunk"] for r in ok]
    ys = [r["step_mb"] for r in ok]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    inter = my - slope * mx
    base = min(r["before_mb"] for r in ok) - ok[0]["input_mb_per_sample"] * ok[0]["samples"]
    n = tuples * (2 + negatives)
    total = base + n * ok[0]["input_mb_per_sample"] + inter + slope * chunk
    return {"activation_mb_per_chunk_sample": round(slope, 1), "fixed_step_mb": round(inter, 1),
            "model_and_process_mb": round(base, 1), "paper_step_samples": n, "chunk": chunk,
            "predicted_peak_gb": round(total / 1024, 2)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--tuples", default="1")
    ap.add_argument("--negatives", type=int, default=1)
    ap.add_argument("--chunks", default="1,3")
    ap.add_argument("--checkpointing", default="none,backbone")
    ap.add_argument("--tuples-chunk", type=int, default=None,
                    help="run tuples counts above the fewest only at this chunk (the flatness check), "
                         "the other chunks at the fewest tuples only")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast (CUDA)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(**json.loads(a.child))))
        return
    modes, tuples, chunks = a.checkpointing.split(","), [int(x) for x in a.tuples.split(",")], [int(x) for x in a.chunks.split(",")]
    rows = []
    for ck in modes:
        for t in tuples:
            for c in chunks:
                if a.tuples_chunk is not None and t != min(tuples) and c != a.tuples_chunk:
                    continue
                r = run_child({"tuples": t, "negatives": a.negatives, "chunk": c, "ckpt": None if ck == "none" else ck,
                               "device": a.device, "bf16": a.bf16})
                rows.append(r)
                print(json.dumps(r) if a.json else
                      f"{r.get('checkpointing', ck):>9} tuples {t} samples {r.get('samples')} chunk {r.get('chunk', c):>2}: "
                      + (f"error {r['error']}" if "error" in r else
                         f"peak {r['peak_mb']:.0f} MB, step {r['step_mb']:.0f} MB over {r['before_mb']:.0f} MB before, {r['seconds']} s"),
                      flush=True)
    if not a.json:
        summary(rows, modes)
        return
    for ck in modes:
        p = predict([r for r in rows if r.get("checkpointing", ck) == ck and r.get("tuples") == min(tuples)])
        if p:
            print(json.dumps({"checkpointing": ck, **p}))


def summary(rows: list, modes: list) -> None:
    """The measured rows, the flatness in tuples per step (peak at each tuples count against the
    fewest, same chunk and checkpointing; goal +<=10 %) and the predicted paper step per mode."""
    ok = [r for r in rows if "error" not in r]
    print("\n| checkpointing | tuples | samples | chunk | peak MB | step MB | s |\n|---|---|---|---|---|---|---|")
    for r in ok:
        print(f"| {r['checkpointing']} | {r['tuples']} | {r['samples']} | {r['chunk']} | {r['peak_mb']:.0f} | {r['step_mb']:.0f} | {r['seconds']} |")
    flat = []
    for ck in modes:
        for c in sorted({r["chunk"] for r in ok}):
            same = sorted((r for r in ok if r["checkpointing"] == ck and r["chunk"] == c), key=lambda r: r["tuples"])
            for r in same[1:]:
                flat.append(f"| {ck} | {c} | {same[0]['tuples']} -> {r['tuples']} | {same[0]['peak_mb']:.0f} -> {r['peak_mb']:.0f} | "
                            f"{100 * (r['peak_mb'] / same[0]['peak_mb'] - 1):+.1f} % |")
    if flat:
        print("\nflatness in tuples per step (goal +<=10 %):\n| checkpointing | chunk | tuples | peak MB | change |\n|---|---|---|---|---|")
        print("\n".join(flat))
    preds = []
    for ck in modes:
        fewest = min((r["tuples"] for r in ok if r["checkpointing"] == ck), default=None)
        p = predict([r for r in ok if r["checkpointing"] == ck and r["tuples"] == fewest])
        if p:
            preds.append(f"| {ck} | {p['activation_mb_per_chunk_sample']} | {p['fixed_step_mb']} | {p['model_and_process_mb']} | "
                         f"{p['predicted_peak_gb']} | {'yes' if p['predicted_peak_gb'] < 40 else 'no'} |")
    if preds:
        print("\npredicted paper step (4 tuples x (2 + 10) = 48 samples, chunk 12; fitted on the measured chunks):\n"
              "| checkpointing | MB per chunk sample | fixed step MB | model+process MB | predicted peak GB | < 40 GB |\n|---|---|---|---|---|---|")
        print("\n".join(preds))


if __name__ == "__main__":
    main()
