"""`crplace demo`: the whole pipeline on the synthetic `demo` city, one step after another.

synth -> preprocess -> train (small CRPlace) -> build-db (database set) -> encode the test queries
-> a few queries -> eval with rain/night rows and the PR curve -> the non-learned camera baseline
(thumbnail nearest neighbour, crplace_cli/baselines.py) on the same queries, for comparison. Each step is skipped when its
output is already complete, so a rerun (or a run after an interruption) reuses finished work.
For a model that reads radar, both files also hold the radar BEV maps (build-db --bev-maps), and the
test queries are scored a second time with `--rerank bev-align` (db/rerank.py: ours, not the
paper's), the result in DIR/eval-bev-align.json.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class DemoConfig:
    workdir: str = "demo-work"
    seed: int = 0
    synth_preset: str = "demo"
    model: str = "crplace"
    preset: str = "small"
    # The CPU budget (a few minutes of training): in-batch mining over random batches (the
    # grouped batches of `--mining grouped` led on crplace's validation curves by 1.5 points on
    # average, inside the noise, but a full table with them, docs/results-grouped.md, had lower
    # best validation R@1 for three of the fused models and bevfusion-cr's loss stayed near the
    # k x margin plateau: not adopted), database frames as extra
    # anchors with positives from other runs, SGD lr 0.01, no depth loss, and augmentation
    # (photometric changes, blanked cameras, radar point dropout and jitter), which kept the
    # validation recall rising where the unaugmented model only fitted its anchors (docs/results-fp32.md).
    # The paper's recipe is `crplace train` without options (cached mining, lr 0.001, depth loss
    # weight 3, no augmentation); at this budget the depth loss dominates and the descriptor does
    # not learn.
    epochs: int = 4
    batch_size: int = 8
    mining: str = "inbatch"
    max_queries: int | None = 160
    lr: float = 0.01
    depth_loss: bool = False
    anchors: str = "train+database"
    cross_scene_positives: bool = True
    optimizer: str = "sgd"
    warmup_steps: int = 0
    augment: dict = field(default_factory=lambda: {"photometric": 0.5, "camera_dropout": 0.2,
                                                   "radar_dropout": 0.1, "radar_jitter": 0.1})
    in_memory: bool = True         # decoded samples stay in memory (the demo cache is ~250 MB decoded)
    # Validation re-encodes the 495-frame database (~20 s of a ~55 s epoch on a 2-core Intel Xeon,
    # 30-36 s of ~105 s on a 2-core AMD EPYC). The demo does not validate (val_every 0): best.pt is
    # the last epoch, which a validation after it would not change, and the test table that
    # follows scores that model anyway. Its 4-epoch budget was chosen on the validation curves of
    # the tables (benchmarks/reproduce_tables.py, which then validated every epoch; since f9d8b3f
    # the tables train longer, 16 epochs with extra cities, and validate every 4); in the demo runs
    # of the closing notes the last epoch had the best val R@1 but once (epoch 2 of a
    # grouped-mining trial). None: no validation; N: every N epochs and after the last.
    val_every: int | None = None
    # The image backbone is not trained (its random initialisation, frozen: no gradient, BatchNorm
    # statistics kept; model option backbone_frozen) in every model that has one; the FPN, depth
    # net, view transform, radar stream, BSF and head still train. On 2 cores a step
    # takes ~0.6x the time (no backbone backward), and over two seeds on the demo city's val
    # queries it was level or ahead (issue 9, finding 45: the cropped demo cache, epochs 2 / 4,
    # plain .211 / .254 and .197 / .239, frozen .282 / .296 and .155 / .352): 80 steps of SGD make
    # the backbone's features worse at telling places apart than its random ones (finding 37).
    backbone_frozen: bool = True
    workers: int = 2
    device: str = "auto"
    show_queries: int = 5
    overrides: dict = field(default_factory=dict)


def paths(workdir) -> dict:
    w = Path(workdir)
    return {"city": w / "city", "cache": w / "cache", "run": w / "run", "checkpoint": w / "run" / "best.pt",
            "map": w / "map.h5", "queries": w / "queries.h5", "eval": w / "eval.json", "pr_png": w / "pr.png",
            "pr_csv": w / "pr.csv", "query_results": w / "query_results.jsonl", "baseline": w / "baseline.json",
            "eval_rerank": w / "eval-bev-align.json"}


def _cache_done(cache: Path, image_size, image_fit: str, workdir) -> bool:
    """Is the demo's cache complete and made for this model's images? A cache left by a demo of
    another image size or fit would be reused silently (train adopts a cache's fit), so that is
    an error naming the way out."""
    if not (cache / "split.json").exists():
        return False
    from .cache import SampleCache

    with SampleCache(cache) as c:
        have = (tuple(c.image_size), c.image_fit)
    want = (tuple(image_size), image_fit)
    if have != want:
        from .errors import CRPlaceError

        raise CRPlaceError(f"{cache}: made for {have[0][0]}x{have[0][1]} images ({have[1]} fit) by an earlier demo, "
                           f"this demo's model reads {want[0][0]}x{want[0][1]} ({want[1]} fit); delete {workdir} or "
                           "use another --workdir")
    return True


def _train_finished(run: Path, epochs: int) -> bool:
    import csv

    metrics = run / "metrics.csv"
    if not (metrics.exists() and (run / "best.pt").exists()):
        return False
    rows = list(csv.DictReader(open(metrics)))
    return bool(rows) and int(rows[-1]["epoch"]) >= epochs


def run_demo(cfg: DemoConfig, progress=None, log=print) -> dict:
    """Run (or resume) every step; returns {"paths", "eval", "queries", "seconds"}."""
    import models

    from .baselines import score_cache
    from .encode import encode_cache
    from .evaluate import evaluate_files, query_files
    from .preprocess import PreprocessConfig, preprocess
    from .synth.generate import SynthOptions, generate
    from .errors import CRPlaceError
    from .train import TrainConfig, train

    p = paths(cfg.workdir)
    Path(cfg.workdir).mkdir(parents=True, exist_ok=True)
    version = "v1.0-mini"
    times, peak_mb = {}, {}
    mcfg = models.config_for(cfg.model, cfg.preset, **model_overrides(cfg))
    image_size = tuple(mcfg.image_size)

    def step(name, done, fn):
        t0 = time.time()
        if done():
            log(f"[{name}] up to date, reusing")
        else:
            log(f"[{name}] ...")
            fn()
        times[name] = round(time.time() - t0, 1)
        peak_mb[name] = peak_rss_mb()

    city = p["city"]
    if city.exists() and not (city / version / "scene.json").exists() and (not city.is_dir() or any(city.iterdir())):
        # synth writes a city whole or not at all, so this is not an interrupted demo's: keep it
        raise CRPlaceError(f"{city}: exists but holds no {version} city of the demo; move it away or choose another --workdir")
    step("synth", lambda: (p["city"] / version / "scene.json").exists(),
         lambda: generate(p["city"], SynthOptions(preset=cfg.synth_preset, seed=cfg.seed, version=version,
                                                  workers=cfg.workers, overwrite=True), progress=progress))
    step("preprocess", lambda: _cache_done(p["cache"], image_size, mcfg.image_fit, cfg.workdir),
         lambda: preprocess(p["city"], [version], p["cache"], PreprocessConfig(image_size=image_size, image_fit=mcfg.image_fit),
                            workers=cfg.workers, progress=progress))
    tcfg = train_config(cfg)
    step("train", lambda: _train_finished(p["run"], cfg.epochs),
         lambda: train(p["cache"], p["run"], tcfg, resume=(p["run"] / "last.pt").exists(), progress=progress, log=log))
    bev = reads_radar(cfg.model)  # store the radar BEV maps for the bev-align re-ranking
    step("build-db", lambda: _encoded(p["map"], bev),
         lambda: encode_cache(str(p["cache"]), str(p["map"]), str(p["checkpoint"]), "database", device=cfg.device,
                              bev_maps=bev))
    step("encode queries", lambda: _encoded(p["queries"], bev),
         lambda: encode_cache(str(p["cache"]), str(p["queries"]), str(p["checkpoint"]), "test", device=cfg.device,
                              bev_maps=bev))
    t0 = time.time()
    recs = query_files(str(p["map"]), str(p["queries"]), top_k=5)
    with open(p["query_results"], "w") as f:
        for r in recs:
            f.write(json.dumps(r) + "\n")
    res = evaluate_files(str(p["map"]), str(p["queries"]), by_condition=True, pr_png=str(p["pr_png"]), pr_csv=str(p["pr_csv"]))
    model_name = res.pop("model")  # eval.json is exactly `crplace eval --json`
    _write_json(p["eval"], res)
    reranked = None
    if bev:
        from db.rerank import BEV_ALIGN_K, BEV_ALIGN_SHIFT

        reranked = evaluate_files(str(p["map"]), str(p["queries"]), by_condition=True,
                                  rerank=("bev-align", BEV_ALIGN_K, BEV_ALIGN_SHIFT))
        reranked.pop("model")
        _write_json(p["eval_rerank"], reranked)
    times["query+eval"] = round(time.time() - t0, 1)
    peak_mb["query+eval"] = peak_rss_mb()
    step("baseline", lambda: p["baseline"].exists(), lambda: _write_json(p["baseline"], score_cache(p["city"], version, p["cache"], "test", ("camera",))))
    baseline = json.loads(p["baseline"].read_text())
    evaluate_files(str(p["map"]), str(p["queries"]), report=str(Path(cfg.workdir) / "report"), images=str(p["cache"]))
    return {"paths": {k: str(v) for k, v in p.items()}, "model": model_name, "eval": res, "eval_rerank": reranked,
            "baseline": baseline,
            "queries": recs[: cfg.show_queries], "seconds": times, "peak_rss_mb": peak_mb}


def reads_radar(model: str) -> bool:
    """True for the variants with a radar BEV stream (the ones bev-align can re-rank)."""
    from models.network import USES_RADAR

    return model in USES_RADAR


def _encoded(path: Path, bev: bool) -> bool:
    """A finished descriptor file, with BEV maps when `bev` (a demo of an older crplace has none)."""
    if not path.exists():
        return False
    from db.store import describe

    return not bev or bool(describe(path, verify=False).get("bev_maps"))


def frozen_backbone_overrides(model: str, frozen: bool) -> dict:
    """{"backbone_frozen": True} when `frozen` and variant `model` has an image backbone, else {}
    (the demo's and benchmarks/reproduce_tables.py's budget)."""
    from models.network import HAS_IMAGE_BACKBONE

    return {"backbone_frozen": True} if frozen and model in HAS_IMAGE_BACKBONE else {}


def model_overrides(cfg: DemoConfig) -> dict:
    """The demo's model options: backbone_frozen where the model has an image backbone, then
    `cfg.overrides`."""
    return {**frozen_backbone_overrides(cfg.model, cfg.backbone_frozen), **cfg.overrides}


def train_config(cfg: DemoConfig):
    """The `crplace train` settings of the demo's budget (also measured by benchmarks/bench_demo_memory.py)."""
    from .train import TrainConfig

    return TrainConfig(model=cfg.model, preset=cfg.preset, overrides=model_overrides(cfg), epochs=cfg.epochs,
                       batch_size=cfg.batch_size, mining=cfg.mining, max_queries=cfg.max_queries, seed=cfg.seed,
                       device=cfg.device, lr=cfg.lr, depth_loss=cfg.depth_loss, anchors=cfg.anchors,
                       cross_scene_positives=cfg.cross_scene_positives, optimizer=cfg.optimizer,
                       warmup_steps=cfg.warmup_steps, augment=dict(cfg.augment), in_memory=cfg.in_memory,
                       val_every=cfg.val_every or 0)


def peak_rss_mb() -> dict:
    """Peak resident memory so far (MB): of this process (training, encoding, FAISS run here) and of
    the largest finished child process (synth and preprocess workers). The process figure only
    grows, so the step after which it jumps is the step that set it."""
    from .train import max_rss_mb

    return {"process": max_rss_mb(), "children": max_rss_mb(children=True)}


def _write_json(path: Path, obj) -> None:
    tmp = str(path) + ".partial"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)
