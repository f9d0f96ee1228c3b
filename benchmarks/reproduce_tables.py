"""Our counterparts of the paper's Tables I-IV on the synthetic `demo` city, beside the paper's numbers.

    .venv/bin/python benchmarks/reproduce_tables.py --threads 1 --jobs 2      # every variant, the tables' budget
    .venv/bin/python benchmarks/reproduce_tables.py --city /tmp/dm/city --cache /tmp/dm/cache \\
        --variants crplace,bevfusion-r --epochs 1 --out /tmp/smoke.md        # a smoke run

What it measures: every variant of the network (`crplace`, `crplace-no-bamg`, `bamg-convfuser`,
`bevfusion-cr`, `bevfusion-c`, `bevfusion-r`, `netvlad-front`) and CRPlace with the GeM and NetVLAD
heads (`crplace-gem`, `crplace-netvlad`) is trained on the `demo` world's Boston-split training
queries with one budget and one seed (`small` preset, in-batch mining unless told otherwise), its
best checkpoint encodes the database and the test queries, and the test queries are scored (Recall@1/5/10,
max F1, AP; all queries and the rain / night / clear subsets). The two non-learned baselines of
`benchmarks/synth_difficulty.py` are scored on the same split. The result is `docs/results.md`:
Table I (comparison with SOTA), Table II (BAMG / BSF ablation), Table III (aggregators), Table IV
(rain), each beside the paper's numbers, plus the per-condition R@1, the wall time per variant and
in total, the budget, the exact command, every variant's learning curve (learning_curves.png), and
whether the goals are met (reported, not asserted; a difference smaller than 2 binomial standard
errors is said to be inside the noise): crplace >= the best non-learned baseline + 10 R@1 points on
all, clear and rain queries and >= 30 on night; the orderings of Tables I-III; the rain drops.

Steps are plain functions over paths. `--workdir` (default `demo-work`, the layout of `crplace
demo`, so a demo's city and cache are reused) keeps `city/`, `cache/`, `baselines.json` and one
folder per variant under `tables/`; a rerun reuses the city, the cache, every finished run (a run
with fewer epochs than asked is resumed) and every finished evaluation. `--jobs N` trains and
evaluates N variants at a time in child processes of this script (each with cores / N torch
threads; their logs in WORKDIR/jobs/), then writes the tables from their finished runs: on 2 cores
`--jobs 2 --threads 1` is how the budget's wall time is meant to be measured.

`--seeds N` trains crplace's run (and the rows that read it, `--seed-variants`) again with training
seeds SEED+1 ... SEED+N-1, the same city and budget, as rows `crplace@s1` ... (runs in
WORKDIR/tables/crplace@s1 ...), and results.md gains a table of every seed's test R@1 with their
mean and standard deviation, and goal 1 on the mean: one run of a recipe moves val R@1 by ~5
points with its seed alone (issue 9's note, finding 129), more than the test queries' binomial noise.

Budget: the demo's recipe (`Budget`, crplace_cli/demo.py) on a longer schedule with more anchors,
`TABLES_SCHEDULE`: 16 epochs validated every 4, and the train + database samples of 3 more demo
cities as extra anchors. Chosen on the demo city's validation set (issue 9's note, finding 48c):
at the demo's 4 epochs every variant stops near val R@1 .3, while crplace with the three cities'
anchors and 16 epochs reached the thumbnail's val level (.44-.51 over three seeds). Each of the
three is a flag (`--epochs`, `--val-every`, `--extra-cities 0` for the demo's budget).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from crplace_cli.demo import DemoConfig  # noqa: E402
from db.rerank import BEV_ALIGN_K, BEV_ALIGN_SHIFT  # noqa: E402

_DEMO = DemoConfig()
VERSION = "v1.0-mini"

# name -> (model variant, model overrides); the names are the rows of our tables
VARIANTS = {
    "crplace": ("crplace", {}),
    "crplace-no-bamg": ("crplace-no-bamg", {}),
    "bamg-convfuser": ("bamg-convfuser", {}),
    "bevfusion-cr": ("bevfusion-cr", {}),
    "bevfusion-c": ("bevfusion-c", {}),
    "bevfusion-r": ("bevfusion-r", {}),
    "netvlad-front": ("netvlad-front", {}),
    "crplace-gem": ("crplace", {"aggregator": "gem"}),
    "crplace-netvlad": ("crplace", {"aggregator": "netvlad"}),
    "autoplace": ("autoplace", {}),
    "autoplace-rcshr": ("autoplace", {}),
    "vdisco": ("vdisco", {}),
    "crplace-bevalign": ("crplace", {}),
    "crplace-whiten": ("crplace", {}),
}
# query-time re-ranking of a row (crplace eval --rerank): AutoPlace's RCSHR, and ours (db/rerank.py,
# not in the paper: crplace's top-K re-sorted by their radar BEV maps, K and shift chosen on val)
RERANK = {"autoplace-rcshr": ("rcshr", 20, 0.5), "crplace-bevalign": ("bev-align", BEV_ALIGN_K, BEV_ALIGN_SHIFT)}
SAME_RUN = {"autoplace-rcshr": "autoplace", "crplace-bevalign": "crplace",  # rows that only re-rank another row's model
            "crplace-whiten": "crplace"}                                      # or whiten its descriptor
# rows whose descriptor is the run's whitened (`crplace whiten`, ours, not in the paper): (dims, shrink),
# chosen on the val queries of the main and extra cities (issue 9, finding 123); fitted on the
# train + database samples of the cache and the extra cities, what the run trained on
WHITEN = {"crplace-whiten": (128, 1.0)}
CAMERA_ONLY = ("bevfusion-c", "netvlad-front", "vdisco")
RADAR_ONLY = ("bevfusion-r", "autoplace")
FUSION = ("bevfusion-cr", "crplace")
from crplace_cli.baselines import BASELINES  # noqa: E402  (camera thumbnail, radar occupancy, random-cnn)

# The paper's numbers (crplace-paper.tex Tables I-IV): R@1, R@5, R@10 (%), max F1, AP
PAPER_T1 = {  # nuScenes Boston test
    "NetVLAD/C": (80.8, 86.2, 87.6, 0.91, 0.95), "vDiSCO/C": (86.0, 88.6, 89.2, 0.95, 0.96),
    "BEVFusion/C": (85.5, 87.9, 88.7, 0.94, 0.96), "AutoPlace/R": (77.8, 82.3, 83.7, 0.94, 0.97),
    "BEVFusion/R": (72.5, 79.0, 80.8, 0.89, 0.92), "BEVFusion/C+R": (88.0, 89.9, 90.6, 0.95, 0.96),
    "CRPlace/C+R": (91.2, 92.6, 93.3, 0.96, 0.98),
}
PAPER_T4 = {  # rain subset
    "NetVLAD/C": (65.8, 75.4, 77.1, 0.86, 0.93), "vDiSCO/C": (70.2, 76.6, 80.4, 0.89, 0.94),
    "BEVFusion/C": (69.9, 76.4, 80.1, 0.88, 0.94), "AutoPlace/R": (75.7, 82.0, 83.5, 0.94, 0.96),
    "BEVFusion/R": (71.6, 77.4, 79.7, 0.88, 0.93), "BEVFusion/C+R": (83.8, 87.3, 87.9, 0.93, 0.96),
    "CRPlace/C+R": (85.6, 88.6, 89.1, 0.95, 0.96),
}
PAPER_T2 = {  # (method, BAMG, BSF) -> numbers
    ("(a)", False, False): (88.0, 89.9, 90.6, 0.95, 0.96), ("(b)", True, False): (88.2, 89.9, 90.5, 0.94, 0.96),
    ("(c)", False, True): (90.4, 91.3, 92.2, 0.96, 0.97), ("(d)", True, True): (91.2, 92.6, 93.3, 0.96, 0.98),
}
PAPER_T3 = {"NetVLAD": (87.4, 0.95, 0.96), "GeM": (89.7, 0.96, 0.96), "DFT": (91.2, 0.96, 0.98)}

# Table I / IV rows: paper method, modality, our counterpart (None: none), note
TABLE1_ROWS = [
    ("NetVLAD", "C", "netvlad-front", ""),
    ("vDiSCO", "C", "vdisco", ""),
    ("BEVFusion", "C", "bevfusion-c", ""),
    ("AutoPlace", "R", "autoplace", ""),
    ("AutoPlace", "R", "autoplace-rcshr", ""),
    ("BEVFusion", "R", "bevfusion-r", ""),
    ("BEVFusion", "C+R", "bevfusion-cr", ""),
    ("CRPlace", "C+R", "crplace", ""),
    ("CRPlace + bev-align re-ranking (ours, not in the paper)", "C+R", "crplace-bevalign", ""),
    ("CRPlace + PCA-whitening (ours, not in the paper)", "C+R", "crplace-whiten", ""),
]
TABLE2_ROWS = [("(a)", False, False, "bevfusion-cr"), ("(b)", True, False, "bamg-convfuser"),
               ("(c)", False, True, "crplace-no-bamg"), ("(d)", True, True, "crplace")]
TABLE3_ROWS = [("NetVLAD", "crplace-netvlad"), ("GeM", "crplace-gem"), ("DFT", "crplace")]


TABLES_SCHEDULE = {"epochs": 16, "val_every": 4, "extra_cities": 3}   # see the module docstring

# `--seeds N` trains these rows again with training seeds SEED+1 ... SEED+N-1 (the run's seed only:
# initialisation, sampling, augmentation; the same city, data and budget): rows named "crplace@s1"
SEED_TAG = "@s"
SEED_VARIANTS = ("crplace", "crplace-bevalign", "crplace-whiten")


def split_row(name: str) -> tuple[str, int | None]:
    """'crplace@s2' -> ('crplace', 2): row crplace trained with training seed 2; 'crplace' ->
    ('crplace', None): the budget's seed. ValueError for an unknown row or a bad seed."""
    base, tag, seed = name.partition(SEED_TAG)
    if base not in VARIANTS or (tag and not seed.isdigit()):
        raise ValueError(name)
    return base, (int(seed) if tag else None)


def unit_of(name: str) -> str:
    """The run a row reads: its own, or the run of the row it re-ranks or whitens, same seed."""
    base, seed = split_row(name)
    return SAME_RUN.get(base, base) + ("" if seed is None else f"{SEED_TAG}{seed}")


def seed_rows(results: dict, base: str) -> list[str]:
    """`base` and its `--seeds` rows present in `results`, the budget's seed first, then by seed."""
    more = sorted((seed, n) for n in results for b, seed in [split_row(n)] if b == base and seed is not None)
    return ([base] if base in results else []) + [n for _, n in more]


@dataclass
class Budget:
    """What every variant gets: the same preset, epochs, batch, mining, seed — by default exactly
    the training budget of `crplace demo` (crplace_cli/demo.py, DemoConfig)."""

    preset: str = _DEMO.preset
    epochs: int = _DEMO.epochs
    batch_size: int = _DEMO.batch_size
    mining: str = _DEMO.mining     # the CPU budget; "cached" is the paper's recipe
    max_queries: int | None = _DEMO.max_queries
    lr: float = _DEMO.lr
    depth_loss: bool = _DEMO.depth_loss
    anchors: str = _DEMO.anchors
    cross_scene_positives: bool = _DEMO.cross_scene_positives
    optimizer: str = _DEMO.optimizer
    warmup_steps: int = _DEMO.warmup_steps
    augment: dict = dataclasses.field(default_factory=lambda: dict(_DEMO.augment))
    in_memory: bool = _DEMO.in_memory
    backbone_frozen: bool = _DEMO.backbone_frozen   # image backbones stay at their random initialisation
    seed: int = 0
    device: str = "auto"
    val_every: int = 1             # validate every N epochs (and after the last); best.pt among those
    lr_step: int = 5               # lr x0.5 every lr_step epochs (the paper's 5)
    extra_cities: int = 0          # other demo cities (seeds seed+1 ...) whose samples are extra anchors
    extra_anchors: tuple = ()      # their caches (set by main)


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (runs on different CPUs train differently)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), platform.processor() or "CPU")
    except OSError:
        return platform.processor() or "CPU"


def precision(device) -> str:
    """What `crplace train`'s default amp gives on `device` (crplace_cli/train.py _autocast)."""
    from crplace_cli.train import cpu_has_native_bf16

    if device.type == "cuda" or (device.type == "cpu" and cpu_has_native_bf16()):
        return "bf16 mixed precision, torch.autocast" + ("; the CPU has native bf16" if device.type == "cpu" else "")
    return "fp32"


def log(msg: str) -> None:
    print(msg, flush=True)


# ----------------------------------------------------------------------------------------------
# Steps


def prepare_data(city: Path, cache: Path, seed: int, workers: int, image_size: tuple, image_fit: str = "crop") -> dict:
    """Generate the `demo` city and preprocess it unless they are already complete; returns seconds per step."""
    from crplace_cli.preprocess import PreprocessConfig, preprocess
    from crplace_cli.synth.generate import SynthOptions, generate

    times = {}
    t0 = time.time()
    if (city / VERSION / "scene.json").exists():
        log(f"[synth] {city} exists, reusing")
    else:
        log(f"[synth] generating the demo city into {city} ...")
        generate(city, SynthOptions(preset="demo", seed=seed, version=VERSION, workers=workers, overwrite=True))
    times["synth"] = round(time.time() - t0, 1)
    t0 = time.time()
    if (cache / "split.json").exists():
        log(f"[preprocess] {cache} exists, reusing")
    else:
        log(f"[preprocess] {city} -> {cache} ...")
        preprocess(str(city), [VERSION], str(cache), PreprocessConfig(image_size=tuple(image_size), image_fit=image_fit), workers=workers)
    times["preprocess"] = round(time.time() - t0, 1)
    return times


def prepare_extra_cities(workdir: Path, seed: int, n: int, workers: int, image_size: tuple, image_fit: str = "crop") -> tuple[list[Path], float]:
    """The caches of `n` more `demo` cities (seeds seed+1 ... seed+n), training anchors only
    (`crplace train --extra-anchors`): generated and preprocessed unless complete, each city
    deleted once its cache is written (only the cache is read). Returns (caches, seconds)."""
    import shutil

    t0, caches = time.time(), []
    for k in range(1, n + 1):
        root = workdir / "extra-cities" / f"seed{seed + k}"
        cache = root / "cache"
        if not (cache / "split.json").exists():
            prepare_data(root / "city", cache, seed + k, workers, image_size, image_fit)
        shutil.rmtree(root / "city", ignore_errors=True)
        caches.append(cache)
    return caches, round(time.time() - t0, 1)


def split_counts(cache: Path) -> dict:
    """Samples per split set, with their rain / night counts (from the cache index)."""
    from crplace_cli.cache import COND_NIGHT, COND_RAIN, SampleCache
    from crplace_cli.split import SETS

    out = {}
    with SampleCache(cache) as c:
        for s in SETS:
            toks = c.tokens(s)
            cond = np.asarray(c.meta(toks)["conditions"]).astype(np.uint8) if toks else np.zeros(0, np.uint8)
            out[s] = {"n": len(toks), "rain": int(((cond & COND_RAIN) > 0).sum()),
                      "night": int(((cond & COND_NIGHT) > 0).sum()), "clear": int(((cond & (COND_RAIN | COND_NIGHT)) == 0).sum())}
        out["image_size"] = list(c.image_size)
        out["image_fit"] = c.image_fit
    return out


def train_config(name: str, budget: Budget):
    from crplace_cli.demo import frozen_backbone_overrides
    from crplace_cli.train import TrainConfig

    model, overrides = VARIANTS[name]
    frozen = frozen_backbone_overrides(model, budget.backbone_frozen)
    return TrainConfig(model=model, preset=budget.preset, overrides={**frozen, **overrides}, epochs=budget.epochs,
                       batch_size=budget.batch_size, mining=budget.mining, max_queries=budget.max_queries,
                       lr=budget.lr, seed=budget.seed, device=budget.device, depth_loss=budget.depth_loss,
                       anchors=budget.anchors, cross_scene_positives=budget.cross_scene_positives,
                       optimizer=budget.optimizer, warmup_steps=budget.warmup_steps, augment=dict(budget.augment),
                       in_memory=budget.in_memory, val_initial=True, val_every=budget.val_every, lr_step=budget.lr_step,
                       extra_anchors=[str(Path(c).resolve()) for c in budget.extra_anchors])


def read_metrics(run: Path) -> tuple[dict | None, list[dict]]:
    """(the epoch-0 row of `run/metrics.csv` — the untrained network's validation — or None, the
    rows of the finished trained epochs); (None, []) without a run."""
    path = run / "metrics.csv"
    if not (path.exists() and (run / "last.pt").exists() and (run / "best.pt").exists()):
        return None, []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return next((r for r in rows if int(r["epoch"]) == 0), None), [r for r in rows if int(r["epoch"]) >= 1]


def best_row(history: list[dict]) -> dict:
    """The validated epoch `crplace train` kept as best.pt: the first with the highest val R@1
    (epochs that were not validated, with `--val-every N`, have an empty val_r1)."""
    validated = [h for h in history if h.get("val_r1") not in ("", None)]
    return max(validated, key=lambda h: float(h["val_r1"]))


def check_run_matches(run: Path, cfg) -> None:
    """Refuse to reuse a run trained with another recipe (anything but the epoch count). A setting
    the saved config lacks was added to TrainConfig after the run, whose default is what the run did."""
    path = run / "config.json"
    if not path.exists():
        return
    from crplace_cli.train import config_differences

    want = dataclasses.asdict(cfg)
    saved = {**dataclasses.asdict(type(cfg)()), **json.loads(path.read_text())["train"]}
    diff = config_differences(saved, want, ("epochs", "device"))
    if diff:
        raise SystemExit(f"{path}: run was trained with other settings ({', '.join(f'{k}={saved[k]!r} (asked {want[k]!r})' for k in diff)}); "
                         "use another --workdir or delete the run")


def train_variant(name: str, cache: Path, run: Path, budget: Budget) -> dict:
    """Train (or resume, or reuse) one variant (a "@sK" name: with training seed K); returns
    {"trained_now", "history"}."""
    from crplace_cli.common import progress
    from crplace_cli.train import train

    base, seed = split_row(name)
    if seed is not None:
        budget = dataclasses.replace(budget, seed=seed)
    cfg = train_config(base, budget)
    check_run_matches(run, cfg)
    untrained, rows = read_metrics(run)
    if len(rows) > budget.epochs:
        raise SystemExit(f"{run}: run has {len(rows)} epochs, more than --epochs {budget.epochs}; use another --workdir")
    if len(rows) == budget.epochs:
        log(f"[{name}] training complete ({len(rows)} epochs), reusing {run}")
        return {"trained_now": False, "history": rows, "untrained": untrained}
    resume = bool(rows)
    log(f"[{name}] training {cfg.model}/{cfg.preset}{' ' + json.dumps(cfg.overrides) if cfg.overrides else ''} for {budget.epochs} epoch(s)"
        + (f" (resuming after epoch {len(rows)})" if resume else ""))
    train(str(cache), str(run), cfg, resume=resume, progress=progress, log=lambda m: log(f"[{name}] {m}"))
    untrained, rows = read_metrics(run)
    return {"trained_now": True, "history": rows, "untrained": untrained}


def run_units(names: list[str], args, workdir: Path) -> None:
    """Train and evaluate `names` in `args.jobs` child processes of this script, one unit (a
    trained run with the rows that share it) per child, the next unit starting when one ends.
    Each child writes only its runs and result.json files; the caller then renders everything."""
    units: dict[str, list[str]] = {}
    for n in names:
        units.setdefault(unit_of(n), []).append(n)
    logs = workdir / "jobs"
    logs.mkdir(parents=True, exist_ok=True)
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.jobs)
    common = ["--workdir", str(workdir), "--epochs", str(args.epochs), "--batch-size", str(args.batch_size),
              "--mining", args.mining, "--preset", args.preset, "--seed", str(args.seed), "--device", args.device,
              "--threads", str(threads), "--workers", "1", "--no-baselines", "--jobs", "1"]
    common += ["--max-queries", str(args.max_queries)] if args.max_queries else []
    common += ["--val-every", str(args.val_every), "--lr-step", str(args.lr_step), "--extra-cities", str(args.extra_cities)]
    common += [a for c in args.extra_cache for a in ("--extra-cache", c)]
    common += ["--city", args.city] if args.city else []
    common += ["--cache", args.cache] if args.cache else []
    queue, running, failed = list(units.items()), {}, []
    while queue or running:
        while queue and len(running) < args.jobs:
            unit, rows = queue.pop(0)
            cmd = [sys.executable, os.path.abspath(__file__), *common, "--variants", ",".join(rows),
                   "--out", str(logs / f"{unit}.md"), "--curves", str(logs / f"{unit}.png")]
            f = open(logs / f"{unit}.log", "w")
            running[unit] = (subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT,
                                              env={**os.environ, "OMP_NUM_THREADS": str(threads)}), f, time.time())
            log(f"[jobs] {unit}: started ({', '.join(rows)}; log {logs / (unit + '.log')})")
        time.sleep(2)
        for unit, (proc, f, t0) in list(running.items()):
            if proc.poll() is None:
                continue
            f.close()
            del running[unit]
            log(f"[jobs] {unit}: {'done' if proc.returncode == 0 else f'FAILED (exit {proc.returncode})'} after {time.time() - t0:.0f} s")
            if proc.returncode:
                failed.append(unit)
    if failed:
        raise SystemExit(f"reproduce_tables: {', '.join(failed)} failed; see {logs}/<variant>.log (finished runs are kept; rerun to resume)")


def subset_metrics(map_h5: str, queries_h5: str, radius: float = 9.0, ns=(1, 5, 10)) -> dict:
    """Exact (brute-force L2) metrics for all test queries and the clear ones (neither rain nor night).

    `evaluate_files` scores all / rain / night; this adds the clear subset the goals need, from the
    same descriptor files and the same `db.metrics` code, and the "all" curve for the PR plot."""
    from db.metrics import CONDITIONS, evaluate
    from db.store import load

    m, q = load(map_h5, yaw=False), load(queries_h5, yaw=False)
    d = (q.descriptors ** 2).sum(1)[:, None] - 2.0 * q.descriptors @ m.descriptors.T + (m.descriptors ** 2).sum(1)[None]
    k = min(max(ns), len(m))
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    dist = np.take_along_axis(d, idx, axis=1)
    clear = (np.asarray(q.conditions).astype(np.uint8) & sum(CONDITIONS.values())) == 0
    res_all = evaluate(q.xy, m.xy, idx, dist, radius, ns)
    res_clear = evaluate(q.xy[clear], m.xy, idx[clear], dist[clear], radius, ns) if clear.any() else None
    if res_clear is not None:
        res_clear.pop("curve")
    return {"all": res_all, "clear": res_clear, "dim": int(m.descriptors.shape[1])}


RESULT_FORMAT = 2  # result.json files of another format are evaluated again (2: re-ranked rows' clear subset and curve)


def evaluate_variant(name: str, cache: Path, run: Path, threads: int | None, device: str, out: Path | None = None,
                     fit_caches: tuple = ()) -> dict:
    """Encode the database and test queries with `run/best.pt` and score them into `out` (default
    `run`; a row that re-ranks another row's model has its own); cached in `out/result.json`, which
    is reused while the checkpoint, the file's format and the row's re-ranking setting are the same.

    A plain row's clear subset and PR curve come from `subset_metrics` (brute force; its R@1 checks
    `crplace eval`'s); a re-ranked row's from `crplace eval --rerank` itself, which alone sees the
    re-ranking. A WHITEN row encodes with `run/best.pt` whitened (`crplace whiten`, fitted on
    `cache` and `fit_caches`' train + database samples) into `out/best-whitened.pt`."""
    from crplace_cli.encode import encode_cache, file_sha256
    from crplace_cli.evaluate import evaluate_files
    from db.plots import read_pr_csv

    label, name = name, split_row(name)[0]   # "crplace-whiten@s1" is row crplace-whiten of another seed's run
    ckpt = run / "best.pt"
    sha = file_sha256(str(ckpt))
    run = out or run
    run.mkdir(parents=True, exist_ok=True)
    result_path = run / "result.json"
    if result_path.exists():
        res = json.loads(result_path.read_text())
        rerank = list(RERANK[name]) if name in RERANK else None
        whiten = list(WHITEN[name]) if name in WHITEN else None
        if (res.get("checkpoint_sha256") == sha and res.get("format") == RESULT_FORMAT and res.get("rerank") == rerank
                and res.get("whiten") == whiten):
            log(f"[{label}] evaluation up to date, reusing {result_path}")
            return res
    map_h5, q_h5 = run / "map.h5", run / "queries.h5"
    t0 = time.time()
    for p in (map_h5, q_h5):
        if p.exists():
            p.unlink()  # made with an older checkpoint
    bev = RERANK.get(name, ("none",))[0] == "bev-align"  # the radar BEV maps bev-align re-ranks by
    if name in WHITEN:
        from crplace_cli.whiten import whiten_checkpoint

        dims, shrink = WHITEN[name]
        whitened = run / "best-whitened.pt"
        whiten_checkpoint(ckpt, [cache, *fit_caches], whitened, dims=dims, shrink=shrink, log=lambda m: log(f"[{label}] {m}"))
        ckpt = whitened
    encode_cache(str(cache), str(map_h5), str(ckpt), "database", device=device, threads=threads, bev_maps=bev)
    encode_cache(str(cache), str(q_h5), str(ckpt), "test", device=device, threads=threads, bev_maps=bev)
    t_enc = time.time() - t0
    t0 = time.time()
    ev = evaluate_files(str(map_h5), str(q_h5), by_condition=True, pr_csv=str(run / "pr.csv"), threads=threads,
                        rerank=RERANK.get(name))
    sub = subset_metrics(str(map_h5), str(q_h5))
    t_eval = time.time() - t0
    curve = sub["all"].pop("curve")
    clear = sub["clear"]
    if name in RERANK:  # the brute-force metrics are the plain descriptor's
        curve, clear = read_pr_csv(run / "pr.csv"), ev["conditions"].get("clear")
    elif abs(sub["all"]["recall"]["1"] - ev["recall"]["1"]) > 1e-9:
        log(f"[{label}] warning: brute-force R@1 {sub['all']['recall']['1']:.4f} != evaluate_files R@1 {ev['recall']['1']:.4f}")
    res = {"variant": label, "model": VARIANTS[name][0], "overrides": VARIANTS[name][1], "checkpoint_sha256": sha,
           "format": RESULT_FORMAT, "rerank": RERANK.get(name), "whiten": WHITEN.get(name), "dim": sub["dim"], "eval": ev, "clear": clear, "all_bruteforce": sub["all"], "curve": curve,
           "seconds": {"encode": round(t_enc, 1), "eval": round(t_eval, 1)}}
    tmp = result_path.with_suffix(".json.partial")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, result_path)
    r = ev["recall"]
    log(f"[{label}] test R@1/5/10 {100 * r['1']:.1f}/{100 * r['5']:.1f}/{100 * r['10']:.1f}  "
        f"rain R@1 {_pct(ev['conditions'].get('rain', {}).get('recall', {}).get('1'))}  "
        f"clear R@1 {_pct((sub['clear'] or {}).get('recall', {}).get('1'))}")
    return res


def run_baselines(city: Path, workdir: Path) -> dict:
    """The non-learned baselines of synth_difficulty.py on the city (cached in WORKDIR/baselines.json;
    scored again when the file lacks one of BASELINES)."""
    import synth_difficulty

    path = workdir / "baselines.json"
    if path.exists():
        res = json.loads(path.read_text())
        if res.get("city") == str(city.resolve()) and all(w in res for w in BASELINES):
            log(f"[baselines] reusing {path}")
            return res
    log(f"[baselines] scoring the non-learned baselines on {city} ...")
    res = synth_difficulty.evaluate(city, VERSION)
    res["city"] = str(city.resolve())
    tmp = path.with_suffix(".json.partial")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, path)
    return res


# ----------------------------------------------------------------------------------------------
# Goals and the report


def r1(results: dict, name: str, subset: str = "all"):
    """R@1 of a variant on all / clear / rain / night test queries (None when not run or empty)."""
    res = results.get(name)
    if res is None:
        return None
    if subset == "all":
        return res["eval"]["recall"]["1"]
    if subset == "clear":
        return (res["clear"] or {}).get("recall", {}).get("1")
    return res["eval"]["conditions"].get(subset, {}).get("recall", {}).get("1")


def seed_r1s(results: dict, name: str, subset: str = "all") -> list[float] | None:
    """R@1 of row `name` at each of its training seeds (`seed_rows`); None when one is missing."""
    vals = [r1(results, n, subset) for n in seed_rows(results, name)]
    return None if not vals or any(v is None for v in vals) else vals


def mean_r1(results: dict, name: str, subset: str = "all"):
    """Mean R@1 of row `name` over its training seeds; None when one is missing."""
    vals = seed_r1s(results, name, subset)
    return None if vals is None else float(np.mean(vals))


def seed_spread(results: dict, name: str, subset: str = "all") -> tuple[float, float, int] | None:
    """(mean, sample standard deviation, number of seeds) of row `name`'s R@1 in points; None
    with fewer than two seeds or a missing value."""
    vals = seed_r1s(results, name, subset)
    if vals is None or len(vals) < 2:
        return None
    v = 100 * np.asarray(vals)
    return float(v.mean()), float(v.std(ddof=1)), len(v)


def baseline_r1(baselines: dict | None, which: str, subset: str):
    return None if baselines is None else (baselines.get(which) or {}).get(subset)


def _noise(a: float, b: float, n: int) -> float:
    """Two standard errors (points) of the difference of two R@1 values on n queries (binomial,
    treated as independent): a difference smaller than this is inside the noise."""
    return 200 * ((a * (1 - a) + b * (1 - b)) / max(n, 1)) ** 0.5


def _greater(results, counts, hi: str, lo: str, subset: str = "all"):
    """(met, text) for R@1 hi > lo on `subset`; a met difference inside the noise is said so."""
    a, b = r1(results, hi, subset), r1(results, lo, subset)
    if a is None or b is None:
        return None, f"{hi} or {lo} not run"
    n = counts["test"]["n" if subset == "all" else subset]
    d, z = 100 * (a - b), _noise(a, b, n)
    return a > b, f"{hi} {_pct(a)} vs {lo} {_pct(b)} ({d:+.1f} points{'' if abs(d) >= z else f', inside the noise of ±{z:.1f}'})"


def _goal1(results: dict, baselines: dict | None, name: str, get=r1, label: str | None = None) -> list:
    """Goal 1's parts for row `name`: R@1 >= the best non-learned baseline + 10 points on all /
    clear / rain queries, and >= 30 on night; `get` reads the row's R@1 (`mean_r1`: over seeds)."""
    parts = []
    label = label or name
    for subset in ("all", "clear", "rain"):
        c = get(results, name, subset)
        bl = {w: baseline_r1(baselines, w, subset) for w in BASELINES}
        bl = {w: v for w, v in bl.items() if v is not None}
        if c is None or not bl:
            parts.append((None, f"{subset}: needs {name} and the baselines"))
            continue
        w = max(bl, key=bl.get)
        margin = 100 * (c - bl[w])
        parts.append((margin >= 10, f"{subset}: {label} {_pct(c)} vs {w} baseline {_pct(bl[w])} = {margin:+.1f} points"))
    night = get(results, name, "night")
    parts.append((None if night is None else night >= 0.30, f"night: {label} {_pct(night)} (goal >= 30)"))
    return parts


def check_goals(results: dict, baselines: dict | None, counts: dict) -> list[dict]:
    """The goals of issue "Descriptors that learn places", each {"goal", "met" (True / False /
    None: not evaluable), "detail"}. Reported, never asserted."""
    goals = []

    def add(goal, parts):
        oks = [m for m, _ in parts]
        met = None if any(m is None for m in oks) or not oks else all(oks)
        goals.append({"goal": goal, "met": met, "detail": "; ".join(t for _, t in parts)})

    # 1. crplace >= best non-learned baseline + 10 points on all / clear / rain; night >= 30;
    # the same for the re-ranked row on a line of its own (it is not the paper's method)
    add("1. crplace R@1 >= best non-learned baseline + 10 points on all, clear and rain queries, and >= 30 on night",
        _goal1(results, baselines, "crplace"))
    if "crplace-bevalign" in results:
        add("1r. the same for crplace-bevalign (crplace re-ranked by bev-align; not the paper's method)",
            _goal1(results, baselines, "crplace-bevalign"))
    if "crplace-whiten" in results:
        add("1w. the same for crplace-whiten (crplace's descriptor PCA-whitened; not the paper's method)",
            _goal1(results, baselines, "crplace-whiten"))
    for base in VARIANTS:   # --seeds: the same on the mean over the training seeds (every row render shows seeded)
        k = len(seed_rows(results, base))
        if k > 1:
            add(f"1m. the same for {base}'s mean over {k} training seeds (`--seeds`)",
                _goal1(results, baselines, base, get=mean_r1, label=f"mean of {base}"))

    # 2. the paper's orderings
    singles = [n for n in CAMERA_ONLY + RADAR_ONLY if r1(results, n) is not None]
    add("2a. crplace > bevfusion-cr > each single modality (Table I)",
        [_greater(results, counts, "crplace", "bevfusion-cr")] + [_greater(results, counts, "bevfusion-cr", n) for n in singles])
    add("2b. crplace > crplace-no-bamg and > bamg-convfuser (Table II)",
        [_greater(results, counts, "crplace", n) for n in ("crplace-no-bamg", "bamg-convfuser")])
    add("2c. DFT > GeM and NetVLAD on CRPlace (Table III)",
        [_greater(results, counts, "crplace", n) for n in ("crplace-gem", "crplace-netvlad")])
    parts = []
    for n, rule in (("bevfusion-c", "falls"), ("crplace", "holds")):
        a, b = r1(results, n, "clear"), r1(results, n, "rain")
        if a is None or b is None:
            parts.append((None, f"{n} not run"))
            continue
        drop = 100 * (a - b)
        ok = drop >= 10 if rule == "falls" else drop <= 5
        parts.append((ok, f"{n} clear {_pct(a)} -> rain {_pct(b)} ({-drop:+.1f} points)"))
    add("2d. rain: bevfusion-c falls >= 10 points from clear, crplace <= 5", parts)
    return goals


def _augment_text(aug: dict) -> str:
    on = {k: v for k, v in (aug or {}).items() if v}
    return "none" if not on else "`" + ",".join(k if v is True else f"{k}={v:g}" for k, v in on.items()) + "`"


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _f2(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def _metrics(res: dict | None, subset: str = "all") -> tuple[str, str, str]:
    """("R@1/5/10", "maxF1", "AP") of a variant's subset."""
    if res is None:
        return ("not run", "", "")
    m = res["eval"] if subset == "all" else (res["clear"] if subset == "clear" else res["eval"]["conditions"].get(subset))
    if not m or not m.get("queries"):
        return ("–", "–", "–")
    rec = m["recall"]
    return ("/".join(_pct(rec.get(k)) for k in ("1", "5", "10")), _f2(m["max_f1"]), _f2(m["ap"]))


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _sota_table(results, baselines, paper, subset) -> str:
    rows = []
    for method, mod, ours, note in TABLE1_ROWS:
        p = paper.get(f"{method}/{mod}")
        m = _metrics(results.get(ours) if ours else None, subset) if ours else ("–", "–", "–")
        rows.append([f"{method} ({mod})", *((f"{p[0]}/{p[1]}/{p[2]}", f"{p[3]:.2f}", f"{p[4]:.2f}") if p else ("", "", "")),
                     f"`{ours}`" if ours else note, *m])
    for w, label in BASELINES.items():
        rows.append([f"— ({'R' if w == 'radar' else 'C'})", "", "", "", label,
                     f"{_pct(baseline_r1(baselines, w, subset))} (R@1 only)", "", ""])
    return _table(["Paper method", "Paper R@1/5/10", "maxF1", "AP", "Ours", "R@1/5/10", "maxF1", "AP"], rows)


def _seed_section(results: dict, seeded: list[str], seed: int, counts: dict) -> str:
    """The `--seeds` table: each seeded row's test R@1 per training seed, their mean and spread."""
    subsets = ("all", "clear", "rain", "night")
    rows = []
    for base in seeded:
        for n in seed_rows(results, base):
            s = split_row(n)[1]
            hist = results[n].get("history") or []
            best = best_row(hist) if any(h.get("val_r1") not in ("", None) for h in hist) else None
            rows.append([f"`{base}`", seed if s is None else s, *(_pct(r1(results, n, k)) for k in subsets),
                         f"{best['epoch']} ({_pct(float(best['val_r1']))})" if best else "–"])
        sp = {k: seed_spread(results, base, k) for k in subsets}
        rows.append([f"`{base}` mean ± sd", f"{sp['all'][2]} seeds",
                     *(f"{v[0]:.1f} ± {v[1]:.1f}" if v else "–" for v in sp.values()), ""])
    L = ["## Training-seed spread (`--seeds`)\n",
         "Rows trained again with other training seeds: the same city, data, budget and evaluation; only the run's seed "
         "(initialisation, batch sampling, augmentation) differs. Test R@1 per seed; the mean and the sample standard "
         "deviation (sd) over the seeds, in points. The tables above show the first seed's run.\n",
         _table(["row", "training seed", f"all ({counts['test']['n']})", f"clear ({counts['test']['clear']})",
                 f"rain ({counts['test']['rain']})", f"night ({counts['test']['night']})", "best epoch (val R@1)"], rows) + "\n"]
    for base in seeded:
        m, sd, k = seed_spread(results, base, "all")
        L.append(f"`{base}`: {k} seeds, R@1 {m:.1f} ± {sd:.1f} (sd) on all queries, so two runs of this recipe differ by "
                 f"about {2 ** 0.5 * sd:.1f} points (the sd of a difference) from their seeds alone, on the same queries; a "
                 f"difference under {2 * 2 ** 0.5 * sd:.1f} points between two single-seed rows is within two such standard "
                 "deviations.\n")
    return "\n".join(L)


def render(results: dict, baselines: dict | None, goals: list[dict], ctx: dict) -> str:
    """docs/results.md as a string."""
    b = ctx["budget"]
    counts = ctx["counts"]
    L = []
    L.append("# Synthetic counterparts of the paper's Tables I–IV\n")
    L.append("Written by `benchmarks/reproduce_tables.py`; every number below comes from one run of it, as is.\n")
    if ctx.get("missing") and not ctx["smoke"]:
        L.append(f"> **Partial run.** {len(VARIANTS) - len(ctx['missing'])} of the {len(VARIANTS)} variants, at the full "
                 f"budget; not run: {', '.join(ctx['missing'])}. Goals that need a missing row are not evaluated.\n")
    if ctx["smoke"]:
        L.append(f"> **Smoke run, not the reproduction.** {ctx['smoke']} The numbers only show that the "
                 "script works end to end; do not read them as results.\n")
    L.append("Command:\n\n```\n" + ctx["command"] + "\n```\n")
    L.append(f"Commit `{ctx['commit']}`, {ctx['when']}, {ctx['machine']}.\n")

    L.append("## Data and budget\n")
    L.append(f"The `demo` synthetic city (seed {b.seed}), Boston split, cache images "
             f"{counts['image_size'][0]}×{counts['image_size'][1]} ({counts.get('image_fit', 'crop')} fit, "
             "crplace_cli/nuscenes/images.py):\n")
    L.append(_table(["set", "samples", "rain", "night", "clear"],
                    [[s, counts[s]["n"], counts[s]["rain"], counts[s]["night"], counts[s]["clear"]]
                     for s in ("database", "train", "val", "test")]) + "\n")
    n_anchors = counts["train"]["n"] + (counts["database"]["n"] if b.anchors == "train+database" else 0)
    extra = counts.get("extra", [])
    n_extra = sum(c["train"]["n"] + (c["database"]["n"] if b.anchors == "train+database" else 0) for c in extra)
    n_anchors += n_extra
    cities = f"other demo cities (seeds {b.seed + 1}-{b.seed + b.extra_cities})" if b.extra_cities else ""
    if len(extra) > b.extra_cities:
        cities += (" and " if cities else "") + ", ".join(f"`{c}`" for c in b.extra_anchors[b.extra_cities:])
    extra_text = (f" + {n_extra} training and database samples of {len(extra)} other cache(s) ({cities}; "
                  "`crplace train --extra-anchors`: positives inside each cache, validation and test on this city)") if extra else ""
    not_demo = [t for t, differs in (("the extra anchors", bool(extra)), (f"lr step {b.lr_step}", b.lr_step != Budget.lr_step),
                                     (f"validation every {b.val_every} epochs", b.val_every != Budget.val_every),
                                     ("trained image backbones", b.backbone_frozen != Budget.backbone_frozen)) if differs]
    steps = -(-min(n_anchors, b.max_queries or n_anchors) // b.batch_size)
    L.append(f"Budget, the same for every variant: preset `{b.preset}`, {b.epochs} epochs × {steps} steps of "
             f"{b.batch_size} tuples (anchors: {counts['train']['n']} training queries{' + the database frames' if b.anchors == 'train+database' else ''}{extra_text}{'' if not b.max_queries else f', at most {b.max_queries} per epoch'}), "
             f"`{b.mining}` mining{' (in-batch negatives, each batch filled with places that looked alike at the last validation)' if b.mining == 'grouped' else ''} ({'the paper' if b.mining == 'cached' else 'not the paper'}'s recipe; the paper mines "
             f"k = 10 hard negatives from cached descriptors), {b.optimizer.upper() if b.optimizer == 'sgd' else 'AdamW'} lr {b.lr}{f' with {b.warmup_steps} warm-up steps' if b.warmup_steps else ''} x0.5 every {b.lr_step} epochs, augmentation {_augment_text(b.augment)}, depth loss {'on (weight 3)' if b.depth_loss else 'off'}, "
             f"anchors `{b.anchors}`{', positives from other scenes only' if b.cross_scene_positives else ''}"
             f"{', image backbones frozen at their random initialisation (`backbone_frozen`; not the paper)' if b.backbone_frozen else ''} "
             f"(the demo's budget, crplace_cli/demo.py{', except ' + ', '.join(not_demo) if not_demo else ''}), seed {b.seed}, device `{ctx['device']}` ({ctx.get('precision', 'fp32')}), "
             f"torch threads {ctx['threads']}. The best epoch by validation R@1{f' (validated every {b.val_every} epochs and after the last)' if b.val_every > 1 else ''} is the one evaluated.\n")
    L.append("Metrics (DESIGN §8): a retrieval is correct when the database frame lies within 9 m; R@N in %, "
             "max F1 and AP from the top-1 PR curve. Paper: nuScenes Boston test set (3696 queries); ours: "
             f"{counts['test']['n']} synthetic test queries ({counts['test']['rain']} rain, {counts['test']['night']} night, "
             f"{counts['test']['clear']} clear), so one query is {100 / max(counts['test']['n'], 1):.1f} points of R@1 "
             f"on all queries and {100 / max(counts['test']['rain'], 1):.1f} on rain; the binomial standard error of a "
             f"R@1 near 50 % is about {100 * (0.25 / max(counts['test']['rain'], 1)) ** 0.5:.0f} points on rain and "
             f"{100 * (0.25 / max(counts['test']['clear'], 1)) ** 0.5:.0f} on clear.\n")

    L.append("## Goals (reported, not asserted)\n")
    for g in goals:
        flag = {True: "**met**", False: "**not met**", None: "**not evaluated**"}[g["met"]]
        L.append(f"- {g['goal']}: {flag}. {g['detail']}.")
    L.append("")

    L.append("## Table I — comparison with the state of the art (all test queries)\n")
    L.append(_sota_table(results, baselines, PAPER_T1, "all") + "\n")

    L.append("## Table II — ablation of BAMG and BSF (all test queries)\n")
    rows = []
    for meth, bamg, bsf, ours in TABLE2_ROWS:
        p = PAPER_T2[(meth, bamg, bsf)]
        rows.append([meth, "✓" if bamg else "", "✓" if bsf else "", f"{p[0]}/{p[1]}/{p[2]}", f"{p[3]:.2f}", f"{p[4]:.2f}",
                     f"`{ours}`", *_metrics(results.get(ours))])
    L.append(_table(["Method", "BAMG", "BSF", "Paper R@1/5/10", "maxF1", "AP", "Ours", "R@1/5/10", "maxF1", "AP"], rows) + "\n")

    L.append("## Table III — feature aggregation on CRPlace (all test queries)\n")
    rows = []
    for agg, ours in TABLE3_ROWS:
        p = PAPER_T3[agg]
        m = _metrics(results.get(ours))
        rows.append([agg, f"{p[0]}", f"{p[1]:.2f}", f"{p[2]:.2f}", f"`{ours}`", m[0].split("/")[0], m[1], m[2]])
    L.append(_table(["Aggregation", "Paper R@1", "maxF1", "AP", "Ours", "R@1", "maxF1", "AP"], rows) + "\n")

    L.append("## Table IV — rain queries\n")
    L.append(_sota_table(results, baselines, PAPER_T4, "rain") + "\n")

    L.append("## R@1 by condition (ours only; the paper reports all and rain)\n")
    rows = []
    for name in VARIANTS:
        res = results.get(name)
        rows.append([f"`{name}`"] + ([_pct(r1(results, name, s)) for s in ("all", "clear", "rain", "night")] if res else ["not run", "", "", ""]))
    for w, label in BASELINES.items():
        rows.append([label] + [_pct(baseline_r1(baselines, w, s)) for s in ("all", "clear", "rain", "night")])
    L.append(_table(["", f"all ({counts['test']['n']})", f"clear ({counts['test']['clear']})", f"rain ({counts['test']['rain']})",
                     f"night ({counts['test']['night']})"], rows) + "\n")
    seeded = [n for n in VARIANTS if len(seed_rows(results, n)) > 1]
    if seeded:
        L.append(_seed_section(results, seeded, b.seed, counts))
    if baselines and (baselines.get("database"), baselines.get("test")) != (counts["database"]["n"], counts["test"]["n"]):
        L.append(f"Note: the baselines saw {baselines.get('database')} database / {baselines.get('test')} test samples, "
                 f"the cache {counts['database']['n']} / {counts['test']['n']}.\n")

    L.append("## Wall time\n")
    rows, total, total_seeds = [], 0.0, 0.0
    for name in [n for n in VARIANTS if n in results] + [n for n in results if split_row(n)[1] is not None]:
        res = results[name]
        hist = res["history"]
        u = res.get("untrained")
        # an epoch's seconds in metrics.csv include its validation pass, and the untrained
        # network's validation counts too; 0 for a row re-ranking another's run
        t_train = 0.0 if split_row(name)[0] in SAME_RUN else sum(float(h["seconds"]) for h in hist) + (float(u["val_seconds"]) if u else 0.0)
        t = t_train + res["seconds"]["encode"] + res["seconds"]["eval"]
        total += t
        total_seeds += t if split_row(name)[1] is not None else 0.0
        best = best_row(hist)
        rows.append([f"`{name}`", res.get("dim", "?"), len(hist), f"{t_train:.0f}", f"{t_train / max(len(hist), 1):.1f}",
                     f"{res['seconds']['encode'] + res['seconds']['eval']:.0f}", f"{t:.0f}",
                     _pct(float(u["val_r1"])) if u else "not run",
                     f"{best['epoch']} ({_pct(float(best['val_r1']))})", f"{float(hist[-1]['loss']):.3f}"])
    L.append(_table(["variant", "descriptor dim", "epochs", "train + val s", "s / epoch", "encode + eval s", "total s",
                     "val R@1 untrained", "best epoch (val R@1)", "last loss"], rows) + "\n")
    L.append("`val R@1 untrained`: the freshly initialised network (seed of the budget) validated before its first step "
             "(`crplace train --val-initial`); a trained variant that does not beat it learned nothing its random "
             "features did not already hold. It is never the evaluated model.\n")
    prep = ctx["prep_seconds"]
    extra_s = f", the extra cities {prep['extra cities']} s" if "extra cities" in prep else ""
    seeds_text = f", of which the `--seeds` rows {total_seeds:.0f} s ({total_seeds / 60:.1f} min)" if total_seeds else ""
    L.append(f"Variants together: {total:.0f} s ({total / 60:.1f} min){seeds_text}; data (synth {prep['synth']} s, preprocess "
             f"{prep['preprocess']} s{extra_s}, 0 when reused), non-learned baselines {ctx['baseline_seconds']} s; this "
             f"invocation ran {ctx['invocation_seconds']:.0f} s of wall time ({ctx['invocation_seconds'] / 60:.1f} min, "
             f"{ctx.get('jobs', 1)} variant(s) at a time; reused steps cost "
             f"nothing here, their time is the one recorded when they ran). Load average (1 min) at start / end: "
             f"{ctx['load'][0]:.1f} / {ctx['load'][1]:.1f} on {os.cpu_count()} cores — times depend on what else ran.\n")

    L.append("## Reading notes (facts from this run)\n")
    trained = [n for n in VARIANTS if n in results and n not in SAME_RUN]
    still = [n for n in trained if int(best_row(results[n]["history"])["epoch"]) == len(results[n]["history"])]
    L.append(f"- Training data: {counts['train']['n']} training queries against {counts['database']['n']} database "
             f"samples, {counts['train']['rain']} of the training queries rain and {counts['train']['night']} night "
             f"(the database has {counts['database']['rain']} rain samples); {b.epochs * steps} optimiser steps per variant.")
    if still and b.epochs > 1:
        L.append(f"- Best validation epoch = last epoch (still improving when the budget ran out): {', '.join(still)}.")
    L.append(f"- Validation has {counts['val']['n']} queries, so the best-epoch choice is noisy.")
    L.append(f"- Per-variant runs, descriptor files, `result.json` and `pr.csv` are in `{ctx['tables_dir']}`.")
    return "\n".join(L) + "\n"


def plot_curves(results: dict, path: Path) -> None:
    from db.plots import plot_pr

    curves = {n: r["curve"] for n, r in results.items() if r.get("curve") and r["curve"]["threshold"]}
    if curves:
        plot_pr(str(path), curves, title="Top-1 PR, synthetic demo test queries (d <= 9 m)")


def _git_commit() -> str:
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True, text=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# ----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default="demo-work", help="city, cache, baselines and runs live here (default: demo-work)")
    ap.add_argument("--city", help="the generated demo city (default WORKDIR/city; generated when missing)")
    ap.add_argument("--cache", help="its preprocess cache (default WORKDIR/cache; made when missing)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated subset of {', '.join(VARIANTS)}")
    ap.add_argument("--epochs", type=int, default=TABLES_SCHEDULE["epochs"], help=f"default {TABLES_SCHEDULE['epochs']} (the demo: {Budget.epochs})")
    ap.add_argument("--batch-size", type=int, default=Budget.batch_size)
    ap.add_argument("--mining", choices=("grouped", "inbatch", "cached"), default=Budget.mining)
    ap.add_argument("--max-queries", type=int, default=Budget.max_queries, help="cap on training queries per epoch")
    ap.add_argument("--preset", default=Budget.preset)
    ap.add_argument("--seed", type=int, default=0, help="the city's seed and the runs' training seed (default 0)")
    ap.add_argument("--seeds", type=int, default=1,
                    help="train the --seed-variants rows N times, with training seeds SEED ... SEED+N-1 on the same city and budget, "
                         "and report each seed, the mean and the spread (rows named ROW@sK; default 1: the budget's seed only)")
    ap.add_argument("--seed-variants", default=",".join(SEED_VARIANTS),
                    help=f"the rows --seeds repeats (default {','.join(SEED_VARIANTS)}: crplace's run and the rows that read it)")
    ap.add_argument("--val-every", type=int, default=TABLES_SCHEDULE["val_every"],
                    help=f"validate every N epochs (crplace train --val-every); best.pt is chosen among them (default {TABLES_SCHEDULE['val_every']})")
    ap.add_argument("--lr-step", type=int, default=Budget.lr_step, help="lr x0.5 every N epochs (crplace train --lr-step; paper 5)")
    ap.add_argument("--extra-cities", type=int, default=TABLES_SCHEDULE["extra_cities"],
                    help="train every variant also on the train + database samples of N other demo cities (seeds SEED+1 ...; "
                         "crplace train --extra-anchors); made under WORKDIR/extra-cities when missing. Validation and test stay on the main city "
                         f"(default {TABLES_SCHEDULE['extra_cities']}; 0 for the demo's budget)")
    ap.add_argument("--extra-cache", action="append", default=[], metavar="CACHE",
                    help="an existing preprocess cache whose train + database samples are extra anchors (repeatable; after the --extra-cities ones)")
    ap.add_argument("--train-backbone", action="store_true",
                    help="train the image backbones too (the demo's budget keeps them frozen at their random initialisation)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=None, help="torch / FAISS threads (default: torch's)")
    ap.add_argument("--workers", type=int, default=2, help="processes for synth / preprocess")
    ap.add_argument("--jobs", type=int, default=1, help="variants trained side by side in child processes (default 1)")
    ap.add_argument("--no-baselines", action="store_true", help="skip the non-learned baselines (goal (c) not evaluated)")
    ap.add_argument("--out", default=str(REPO / "docs" / "results.md"))
    ap.add_argument("--curves", default=None, help="learning curves PNG (default: learning_curves.png beside --out)")
    args = ap.parse_args(argv)

    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    seeded = [n.strip() for n in args.seed_variants.split(",") if n.strip()]
    unknown = []
    for n in names + seeded:
        try:
            split_row(n)
        except ValueError:
            unknown.append(n)
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)} (ROW{SEED_TAG}K: trained with seed K)")
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    names += [f"{n}{SEED_TAG}{args.seed + i}" for i in range(1, args.seeds) for n in seeded
              if n in names and f"{n}{SEED_TAG}{args.seed + i}" not in names]
    if args.epochs < 1:
        ap.error("--epochs must be >= 1")
    if args.val_every < 1 or args.lr_step < 1 or args.extra_cities < 0:
        ap.error("--val-every and --lr-step must be >= 1, --extra-cities >= 0")
    for c in args.extra_cache:
        if not (Path(c) / "split.json").exists():
            ap.error(f"--extra-cache {c}: not a preprocess cache (no split.json)")
    t_start = time.time()
    commit = _git_commit()   # before anything is written (curves inside the repo would make it "+dirty")
    load0 = os.getloadavg()[0]
    import torch

    import models
    from crplace_cli.encode import resolve_device

    if args.threads:
        torch.set_num_threads(args.threads)
    budget = Budget(preset=args.preset, epochs=args.epochs, batch_size=args.batch_size, mining=args.mining,
                    max_queries=args.max_queries, seed=args.seed, device=args.device, val_every=args.val_every,
                    lr_step=args.lr_step, extra_cities=args.extra_cities, backbone_frozen=not args.train_backbone)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    city = Path(args.city) if args.city else workdir / "city"
    cache = Path(args.cache) if args.cache else workdir / "cache"
    tables = workdir / "tables"
    mcfg = models.config_for("crplace", args.preset)
    prep = prepare_data(city, cache, args.seed, args.workers, tuple(mcfg.image_size), mcfg.image_fit)
    counts = split_counts(cache)
    extra = []
    if args.extra_cities:
        extra, prep["extra cities"] = prepare_extra_cities(workdir, args.seed, args.extra_cities, args.workers, tuple(mcfg.image_size), mcfg.image_fit)
    extra += [Path(c) for c in args.extra_cache]
    budget.extra_anchors = tuple(extra)
    counts["extra"] = [split_counts(c) for c in extra]

    baselines, t_bl = None, 0.0
    if not args.no_baselines:
        t0 = time.time()
        baselines = run_baselines(city, workdir)
        t_bl = baselines.get("seconds", round(time.time() - t0, 1))

    if args.jobs > 1:
        run_units(names, args, workdir)
    results = {}
    for name in names:
        unit = unit_of(name)
        tr = train_variant(unit, cache, tables / unit, budget)
        res = evaluate_variant(name, cache, tables / unit, args.threads, args.device, out=tables / name, fit_caches=budget.extra_anchors)
        res["history"], res["untrained"] = tr["history"], tr.get("untrained")
        results[name] = res

    goals = check_goals(results, baselines, counts)
    smoke = []
    if args.epochs < Budget.epochs:
        smoke.append(f"{args.epochs} epoch(s) instead of the default {Budget.epochs}.")
    missing = [n for n in VARIANTS if n not in names]
    if args.max_queries and args.max_queries < (Budget.max_queries or args.max_queries + 1):
        smoke.append(f"At most {args.max_queries} training queries per epoch (default {Budget.max_queries}).")
    if smoke and missing:
        smoke.append(f"Only {len(VARIANTS) - len(missing)} of the {len(VARIANTS)} variants.")
    out = Path(args.out)
    pr_png = workdir / "pr_curves.png"
    plot_curves(results, pr_png)
    curves_png = Path(args.curves) if args.curves else out.parent / "learning_curves.png"
    if results:
        from crplace_cli.viz import plot_learning_curves

        # each curve starts at the untrained network's validation (epoch 0), where recorded
        # a row that re-ranks another row's run has that run's curve: drawn once
        plot_learning_curves({n: ([r["untrained"]] if r.get("untrained") else []) + r["history"]
                              for n, r in results.items() if split_row(n)[0] not in SAME_RUN}, curves_png)
    ctx = {"budget": budget, "counts": counts, "smoke": " ".join(smoke), "missing": missing,
           "command": ".venv/bin/python benchmarks/reproduce_tables.py " + shlex.join(sys.argv[1:] if argv is None else argv),
           "commit": commit, "when": time.strftime("%Y-%m-%d %H:%M %Z"),
           "machine": f"{cpu_model()}, {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
           "device": str(resolve_device(args.device)), "precision": precision(resolve_device(args.device)), "threads": torch.get_num_threads(), "prep_seconds": prep,
           "baseline_seconds": t_bl, "invocation_seconds": time.time() - t_start, "load": (load0, os.getloadavg()[0]),
           "tables_dir": str(tables), "jobs": args.jobs}
    text = render(results, baselines, goals, ctx)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, out)
    log(f"wrote {out} (PR curves: {pr_png}, learning curves: {curves_png})")
    for g in goals:
        log(f"  {'met' if g['met'] else ('not met' if g['met'] is False else 'n/a')}: {g['goal']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
