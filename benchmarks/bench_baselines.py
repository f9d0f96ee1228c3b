"""CPU forward time per sample of the AutoPlace and vDiSCO variants beside BEVFusion's single-modality ones.

    .venv/bin/python benchmarks/bench_baselines.py                 # small preset (the demo's 64x192 images)
    .venv/bin/python benchmarks/bench_baselines.py --preset tiny --repeat 3

One process, one thread, batch 1 (an example batch of the preset), eval mode, no gradients; the
variants are timed in turns (median of `--repeat` rounds) so that a busy machine slows them alike.
AutoPlace is timed with its full 3-frame sequence (history of 2 previous frames).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

VARIANTS = ("bevfusion-r", "autoplace", "bevfusion-c", "vdisco")


def main() -> None:
    import torch

    import models

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    torch.set_num_threads(1)
    nets, batches = {}, {}
    for v in VARIANTS:
        torch.manual_seed(0)
        nets[v] = models.build_model(v, a.preset).eval()
        b = models.example_batch(nets[v].config, batch_size=1)
        steps = models.autoplace.history_steps(nets[v].config) if v == "autoplace" else 0
        if steps:
            past = models.example_batch(nets[v].config, batch_size=steps, seed=1)
            b.history_points, b.history_index, b.history_steps = past.radar_points, past.radar_batch, steps
        batches[v] = b
    times = {v: [] for v in VARIANTS}
    with torch.no_grad():
        for v in VARIANTS:
            nets[v](batches[v])  # warm-up
        for _ in range(a.repeat):
            for v in VARIANTS:
                t = time.perf_counter()
                nets[v](batches[v])
                times[v].append(time.perf_counter() - t)
    print(f"preset {a.preset}, 1 thread, batch 1, median of {a.repeat}")
    print(f"{'variant':<12} {'params M':>9} {'dim':>6} {'ms/sample':>10}  ratio")
    ref = {"autoplace": "bevfusion-r", "vdisco": "bevfusion-c"}
    med = {v: statistics.median(ts) for v, ts in times.items()}
    for v in VARIANTS:
        n = sum(p.numel() for p in nets[v].parameters()) / 1e6
        ratio = f"{med[v] / med[ref[v]]:.2f} x {ref[v]}" if v in ref else ""
        print(f"{v:<12} {n:>9.2f} {nets[v].descriptor_dim:>6} {1e3 * med[v]:>10.1f}  {ratio}")


if __name__ == "__main__":
    main()
