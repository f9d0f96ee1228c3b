"""`crplace train` and `crplace demo`."""
from __future__ import annotations

import click

import os

from .common import command, emit_json, info, progress
from .guards import check_output_folder, check_outputs

TRAIN_EPILOG = """\b
Examples:
  crplace train cache -o run                                  # paper recipe, small CRPlace
  crplace train cache -o run --model bevfusion-cr --epochs 20
  crplace train cache -o run --preset paper --device cuda     # the paper's network on a GPU
  crplace train cache -o run --mining inbatch --epochs 3      # cheap CPU budget
  crplace train cache -o run --resume                         # continue where it stopped (same options)
  torchrun --nproc_per_node 4 -m crplace_cli.cli train cache -o run --preset paper
  crplace train cache -o run --preset paper --set backbone_weights=imagenet --chunk 12 --checkpointing all
  crplace train cache -o run --val-every 2 --val-database 500 --loader-workers 2 --in-memory
  crplace train cache -o run --val-initial --margin 0.2       # epoch 0 = the untrained network
  crplace train cache -o run --val-every 0 --epochs 4         # no validation: best.pt = last epoch
  crplace train cache -o run --extra-anchors ../city2/cache   # train on the places of a second map too
  crplace train cache -o run --epochs 24 --lr-step 8          # a longer run, lr halved every 8 epochs
  crplace train cache -o run --mining inbatch --loss infonce --temperature 0.1   # InfoNCE, not the paper's loss
"""


def parse_init_options(items) -> dict:
    """`--init part=checkpoint` pairs -> {part: checkpoint}; one checkpoint per part."""
    out = {}
    for it in items:
        part, sep, path = it.partition("=")
        if not (sep and part and path):
            raise click.BadParameter(f"{it!r}: expected PART=CHECKPOINT, e.g. camera=run/best.pt", param_hint="--init")
        if part in out and out[part] != path:
            raise click.BadParameter(f"{part} given twice ({out[part]}, {path})", param_hint="--init")
        out[part] = path
    return out


def parse_set_options(items) -> dict:
    """`--set key=value` pairs -> dict; values parsed as JSON when they parse, `HxW` as a pair."""
    import json
    import re

    out = {}
    for it in items:
        if "=" not in it:
            raise click.BadParameter(f"{it!r}: expected key=value", param_hint="--set")
        k, v = it.split("=", 1)
        if re.fullmatch(r"\d+x\d+", v):
            out[k] = tuple(int(x) for x in v.split("x"))
            continue
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def register(group) -> None:
    register_train(group)
    register_whiten(group)
    register_demo(group)


def register_whiten(group) -> None:
    @command(group, "whiten", help="PCA-whiten a trained model's descriptor (not in the paper): fit on the train and "
             "database samples of CACHE (the samples a model trains on; val and test never), keep the top --dims "
             "principal directions, each divided by sqrt(its variance + --shrink x their mean variance), unit length "
             "after. Writes OUTPUT, a checkpoint like any other (the whitening is part of the network), for build-db, "
             "query and eval. Trained descriptors hold most of their variance in a few directions; whitening lets "
             "the others count in the distance (issue 9: +1 to +8 val R@1 points over 253 queries for the 11 trained "
             "models tried, --dims 128 --shrink 1, chosen on val).",
             epilog="\b\nExamples:\n  crplace whiten run/best.pt cache -o run/best-whitened.pt\n"
                    "  crplace whiten run/best.pt cache ../city2/cache -o w.pt --dims 64   # fitted on two caches\n"
                    "  crplace build-db cache --set database --checkpoint run/best-whitened.pt -o map.h5")
    @click.argument("checkpoint", type=click.Path())
    @click.argument("caches", nargs=-1, required=True, type=click.Path())
    @click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="The whitened checkpoint.")
    @click.option("--dims", default=128, show_default=True, type=click.IntRange(1), help="Principal directions kept (at most the samples - 1 and the descriptor's size).")
    @click.option("--shrink", default=1.0, show_default=True, type=click.FloatRange(0), metavar="A",
                  help="Divide each direction by sqrt(variance + A x mean variance): 0 is full whitening, a larger A keeps more of the spectrum's shape.")
    @click.option("--device", default="cpu", show_default=True, type=click.Choice(["cpu", "cuda"]))
    @click.option("--batch-size", default=16, show_default=True, type=click.IntRange(1), help="Samples encoded at a time.")
    @click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
    def whiten_cmd(checkpoint, caches, output, dims, shrink, device, batch_size, as_json):
        from .whiten import whiten_checkpoint

        check_outputs([output], [checkpoint, *caches])
        summary = whiten_checkpoint(checkpoint, list(caches), output, dims=dims, shrink=shrink, device=device,
                                    batch_size=batch_size, log=info)
        if as_json:
            emit_json(summary)
        else:
            click.echo(f"{output}: descriptor {summary['descriptor_dim']} -> {summary['dims']} dims, fitted on "
                       f"{sum(summary['samples'].values())} samples (the first direction held "
                       f"{100 * summary['first_direction_variance_share']:.0f} % of the variance)")


def register_train(group) -> None:
    @command(group, "train", help="Train a CRPlace model (or a baseline) on a preprocess cache.\n\n"
             "Default is the paper's recipe (DESIGN §7): triplet loss m=0.1, best positive within 9 m, "
             "k=10 hard negatives beyond 18 m mined from descriptors cached each epoch (--mining cached), "
             "batch 4 tuples, SGD 0.001/0.9/0.001, lr x0.5 every 5 epochs, depth loss weight 3 when the "
             "cache has LiDAR depth. --mining inbatch is a cheaper in-batch mode for CPU budgets (not the "
             "paper's). RUN receives config.json, last.pt, best.pt (best validation Recall@1), curves.png, metrics.csv "
             "(per epoch: loss, lr, val R@1/5/10, seconds, the process's peak memory so far and what --in-memory holds, in MiB) "
             "and, with --save-every, epochN.pt.",
             epilog=TRAIN_EPILOG)
    @click.argument("cache", type=click.Path())
    @click.option("-o", "--output", "run_dir", required=True, type=click.Path(file_okay=False), help="Run directory.")
    @click.option("--model", default="crplace", show_default=True, help="Variant: crplace, crplace-no-bamg, bamg-convfuser, bevfusion-cr, bevfusion-c, bevfusion-r, netvlad-front, autoplace (radar, AutoPlace), vdisco (camera, vDiSCO).")
    @click.option("--preset", default="small", show_default=True, type=click.Choice(["paper", "small", "tiny"]), help="Model size preset.")
    @click.option("--aggregator", default=None, type=click.Choice(["dft", "gem", "netvlad"]), help="Descriptor head (default: the variant's).")
    @click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override a model config field (repeatable), e.g. --set bsf_blocks=1.")
    @click.option("--epochs", default=10, show_default=True, type=click.IntRange(1))
    @click.option("--batch-size", default=4, show_default=True, type=click.IntRange(1), help="Tuples per step (paper: 4).")
    @click.option("--lr", default=1e-3, show_default=True, type=float)
    @click.option("--lr-step", default=5, show_default=True, type=click.IntRange(1), help="Multiply the lr by --lr-gamma every this many epochs (paper: 5).")
    @click.option("--lr-gamma", default=0.5, show_default=True, type=click.FloatRange(0, 1, min_open=True), help="Factor of the step lr schedule (paper: 0.5; 1 keeps the lr constant).")
    @click.option("--mining", default="cached", show_default=True, type=click.Choice(["cached", "inbatch", "grouped"]), help="cached = the paper's; inbatch = cheap; grouped = inbatch with batches of look-alike places.")
    @click.option("--negatives", default=10, show_default=True, type=click.IntRange(1), help="k negatives per query.")
    @click.option("--loss", default="triplet", show_default=True, type=click.Choice(["triplet", "infonce"]),
                  help="triplet = the paper's eq. (7) with --margin; infonce = a softmax over the negatives at --temperature "
                       "(not the paper: every negative weighs in, the nearer the more; with inbatch mining all in-batch negatives, not k).")
    @click.option("--temperature", default=0.05, show_default=True, type=click.FloatRange(0, min_open=True),
                  help="InfoNCE temperature on the cosine of unit descriptors (--loss infonce).")
    @click.option("--margin", default=0.1, show_default=True, type=click.FloatRange(0, min_open=True),
                  help="Triplet margin m on the Euclidean distance of unit descriptors (paper: 0.1).")
    @click.option("--anchors", default="train", show_default=True, type=click.Choice(["train", "train+database"]), help="Anchor samples: the training queries (paper), or also the database frames.")
    @click.option("--cross-scene-positives", is_flag=True, help="Positives only from other scenes than the anchor (not in the paper; helps small datasets).")
    @click.option("--positive-heading", default=None, type=click.FloatRange(0, 180), metavar="DEG",
                  help="Positives only within DEG degrees of the anchor's heading (not in the paper; default: any heading within 9 m). A random in-batch positive is otherwise as often a view from the other direction.")
    @click.option("--extra-anchors", "extra_anchors", multiple=True, type=click.Path(),
                  help="Another preprocess cache (a second city, another nuScenes location) whose train and database samples become extra training anchors, with positives from that cache only; validation stays on CACHE. Repeatable. Use it to train on more places than one map holds.")
    @click.option("--main-share", default=None, type=click.FloatRange(0, 1), metavar="F",
                  help="With --extra-anchors: draw this fraction of each epoch's anchors from CACHE, the rest from the extra caches (each without replacement, cycling where a cache has fewer). Default: one draw over all anchors, so CACHE's share is its share of the anchors (not in the paper).")
    @click.option("--max-queries", default=None, type=click.IntRange(1), help="Use at most this many training queries per epoch.")
    @click.option("--no-depth-loss", is_flag=True, help="Ignore LiDAR depth supervision.")
    @click.option("--stream-loss", default=0.0, show_default=True, type=click.FloatRange(0), metavar="W",
                  help="Fusion models: add W x the same tuple loss on the descriptors of the camera BEV and of the radar BEV alone, so each stream stays a place descriptor by itself (not in the paper). The per-stream descriptors come from the main head (`--set stream_heads=shared`, the default with W > 0) or a head per stream (`--set stream_heads=separate`, unused at inference).")
    @click.option("--optimizer", default="sgd", show_default=True, type=click.Choice(["sgd", "adamw"]),
                  help="sgd = the paper's (momentum 0.9); adamw suits short CPU budgets (not the paper's). BAMG's r is never weight-decayed.")
    @click.option("--warmup", "warmup_steps", default=0, show_default=True, type=click.IntRange(0), help="Linear lr warm-up over this many optimiser steps.")
    @click.option("--backbone-lr-scale", default=1.0, show_default=True, type=click.FloatRange(0, min_open=True), metavar="F",
                  help="The image backbone trains at lr x F, the rest at lr (not in the paper, which has one lr).")
    @click.option("--augment", default="none", show_default=True, metavar="SPEC",
                  help="Training augmentation (not in the paper), comma-separated KEY[=VALUE]: yaw (random turn of the whole sample), "
                       "photometric=P (brightness/contrast/fog/blur/noise, probability per sample), camera_dropout=P (blank the "
                       "cameras of fusion models), radar_dropout=F (fraction of radar points), radar_jitter=M (metres), radar_blank=P "
                       "(drop all static radar points of a fusion model's sample, never one whose cameras are blanked, so the "
                       "camera stream must carry the descriptor alone).")
    @click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"]))
    @click.option("--no-amp", is_flag=True, help="Train and validate in fp32: no bf16 mixed precision (on by default on CUDA and on CPUs with native bf16, AMX or AVX512-BF16, where a training step ran ~2x faster with the image backbone trained, 1.07x with it frozen as in the demo; fp32 on other CPUs either way). The first log line names the precision that runs.")
    @click.option("--workers", default=0, show_default=True, type=click.IntRange(0), help="torch intra-op threads (0: torch default).")
    @click.option("--loader-workers", default=None, type=click.IntRange(0),
                  help="Processes that read and decode samples ahead of the model (not --workers); 0 = in this process. Only what the model uses is read (no JPEGs for bevfusion-r, no radar for bevfusion-c). [default: on CUDA one per two CPU cores, at most 8; on CPU 0]")
    @click.option("--in-memory", is_flag=True, help="Keep decoded samples in memory after their first use (1,000 samples at 64x192 take about 220 MB), up to --in-memory-gb for all caches together; decoding then runs in this process.")
    @click.option("--in-memory-gb", default=None, type=click.FloatRange(0, min_open=True),
                  help="Cap of what --in-memory keeps, in GiB, for the main cache and every --extra-anchors cache together. Once full, nothing more is stored: the other samples are decoded on every use (slower, same results). Needs --in-memory. [default: 2]")
    @click.option("--chunk", default=None, type=click.IntRange(1),
                  help="GradCache: encode a step's samples (tuples x (2 + k)) without a graph, take the triplet loss's gradient with respect to the descriptors, then re-encode CHUNK samples at a time with a graph; memory is one chunk's. Gradients equal the unchunked step's, except that BatchNorm in training mode normalises by each chunk's statistics (its running statistics move once per chunk). [default: --preset paper: 12 on CPU and on an 80 GB GPU, scaled down with the GPU's memory; small/tiny: the whole step, no chunking]")
    @click.option("--checkpointing", default=None, type=click.Choice(["backbone", "all"]),
                  help="Activation checkpointing: keep only the inputs of each unit and recompute its activations in the backward, one unit at a time. backbone: every block of the image backbone (Swin-T: patch embedding, its 12 transformer blocks and 3 patch mergings; ResNet: its residual blocks). all: those, plus the FPN neck, the camera view transform (depth net, frustum cells, the softmax-depth x context lift and the BEV pooling, the BEV downsample convs) and every BSF block. Same gradients and BatchNorm statistics, less memory, about one more forward of those layers.")
    @click.option("--val-every", default=1, show_default=True, type=click.IntRange(0), help="Validate every N epochs (and after the last); best.pt is chosen among validated epochs. 0: never validate, best.pt is the last epoch (saves re-encoding the database). Paper: 1.")
    @click.option("--val-database", default=None, type=click.IntRange(1),
                  help="Validate against a fixed subset of this many database samples (every database positive of a validation query, then a fixed random draw) instead of the whole database (the paper's); recall on a subset reads higher, it is a cheap proxy for picking best.pt.")
    @click.option("--val-initial", is_flag=True,
                  help="Also validate the untrained network first (epoch 0 in metrics.csv and curves.png), to see whether training improves on its random features; best.pt is chosen among trained epochs only.")
    @click.option("--save-every", default=0, show_default=True, type=click.IntRange(0),
                  help="Also keep the model of every N-th epoch as RUN/epochN.pt, to evaluate intermediate epochs (encode, query, eval, benchmarks) after the run; 0: only last.pt and best.pt.")
    @click.option("--init", "inits", multiple=True, metavar="PART=CKPT",
                  help="Start this part of the network (camera, radar, bamg, bsf, bev_encoder, head, ...) from the part of the same name in another run's checkpoint, e.g. --init camera=cam-run/best.pt --init radar=radar-run/best.pt for a fusion model on separately trained streams (staged training; not in the paper, which trains end to end). The rest starts from --seed's initialisation. Repeatable; model options that differ between the runs are logged as a warning.")
    @click.option("--freeze", "freezes", multiple=True, metavar="PART",
                  help="Keep this part's weights and BatchNorm statistics as initialised or loaded by --init (no gradient, eval mode; a frozen camera drops the depth loss). Repeatable. Not in the paper.")
    @click.option("--seed", default=0, show_default=True, type=int)
    @click.option("--resume", is_flag=True, help="Continue from RUN/last.pt, with the run's own options: only --epochs, the validation, saving and loading options and --device / --no-amp may differ (any other difference is refused).")
    @click.option("--json", "as_json", is_flag=True, help="Print the training summary as JSON.")
    def train_cmd(cache, run_dir, model, preset, aggregator, sets, epochs, batch_size, lr, lr_step, lr_gamma, mining, negatives, loss, temperature, margin, anchors, cross_scene_positives, positive_heading, extra_anchors, main_share, max_queries, no_depth_loss, stream_loss, optimizer, warmup_steps, backbone_lr_scale, augment, device, no_amp, workers,
                  loader_workers, in_memory, in_memory_gb, chunk, checkpointing, val_every, val_database, val_initial, save_every, inits, freezes, seed, resume, as_json):
        from . import train as T
        from .augment import Augment

        augment = Augment.parse(augment).to_dict() if augment != "none" else {}
        if workers:
            import torch

            torch.set_num_threads(workers)
        if in_memory_gb is not None and not in_memory:
            raise click.UsageError("--in-memory-gb needs --in-memory")
        if main_share is not None and not extra_anchors:
            raise click.UsageError("--main-share needs --extra-anchors")
        overrides = parse_set_options(sets)
        init = parse_init_options(inits)
        if aggregator:
            overrides["aggregator"] = aggregator
        check_output_folder(run_dir, [cache, *extra_anchors], "run")
        check_outputs([os.path.join(run_dir, n) for n in ("config.json", "last.pt", "best.pt", "metrics.csv")],
                      [cache, *extra_anchors, overrides.get("backbone_weights"), *init.values()])
        cfg = T.TrainConfig(model=model, preset=preset, overrides=overrides, epochs=epochs, batch_size=batch_size, lr=lr, lr_step=lr_step, lr_gamma=lr_gamma,
                            mining=mining, negatives=negatives, loss=loss, temperature=temperature, margin=margin, anchors=anchors, cross_scene_positives=cross_scene_positives, positive_heading=positive_heading, extra_anchors=list(extra_anchors), main_share=main_share, max_queries=max_queries, depth_loss=not no_depth_loss, stream_loss=stream_loss,
                            seed=seed, device=device, amp=not no_amp, optimizer=optimizer, warmup_steps=warmup_steps, backbone_lr_scale=backbone_lr_scale, augment=augment,
                            loader_workers=loader_workers, in_memory=in_memory, in_memory_gb=T.TrainConfig.in_memory_gb if in_memory_gb is None else in_memory_gb,
                            chunk=chunk, checkpointing=checkpointing, val_every=val_every, val_database=val_database, val_initial=val_initial, save_every=save_every,
                            init=init, freeze=list(dict.fromkeys(freezes)))
        summary = T.train(cache, run_dir, cfg, resume=resume, progress=progress, log=info)
        if as_json:
            emit_json(summary)
        else:
            b = summary["best"]
            if "val_r1" not in b:
                click.echo(f"last epoch {b['epoch']} (not validated) -> {summary['best_checkpoint']}")
            else:
                click.echo(f"best epoch {b['epoch']}: val R@1 {b['val_r1']:.3f}  R@5 {b['val_r5']:.3f}  R@10 {b['val_r10']:.3f}  -> {summary['best_checkpoint']}")


DEMO_EPILOG = """\b
Examples:
  crplace demo                          # everything under ./demo-work
  crplace demo --workdir /tmp/crp --epochs 8
  crplace demo --json | jq .eval.recall
Then go on with the files it leaves:
  crplace query demo-work/map.h5 demo-work/queries.h5 --top-k 3
  crplace eval demo-work/map.h5 demo-work/queries.h5 --by-condition
"""


def print_baseline_comparison(ev: dict, baseline: dict, model: str, reranked: dict | None = None) -> None:
    """R@1 of the trained model (and of it re-ranked by bev-align, when given) beside the
    non-learned camera baseline, per condition."""
    from rich.console import Console
    from rich.table import Table

    from .baselines import BASELINES

    t = Table(title="R@1 [%]: trained model vs a non-learned baseline on the same test queries")
    t.add_column("method", justify="left")
    conds = ["all"] + [c for c in ("clear", "rain", "night") if c in ev["conditions"]]
    for c in conds:
        t.add_column(c, justify="right")

    def pct(v):
        return "-" if v is None else f"{100 * v:.1f}"

    mine = [ev["recall"]["1"]] + [ev["conditions"][c]["recall"]["1"] for c in conds[1:]]
    t.add_row(f"{model} (trained)", *[pct(v) for v in mine])
    if reranked is not None:
        t.add_row(f"{model} + bev-align re-ranking (not the paper)",
                  *[pct(reranked["recall"]["1"] if c == "all" else reranked["conditions"][c]["recall"]["1"]) for c in conds])
    for name, r in baseline.items():
        t.add_row(BASELINES[name], *[pct(r.get(c)) for c in conds])
    Console().print(t)


def register_demo(group) -> None:
    @command(group, "demo", help="Run the whole pipeline on the synthetic demo city on the CPU; it prints the time of each step.\n\n"
             "Generates the `demo` city (crplace synth), preprocesses it, trains the small CRPlace model "
             "(a CPU budget: in-batch mining, database anchors, lr 0.01, no depth loss, photometric / camera-dropout / radar augmentation, the image backbone frozen at its random initialisation (a step in ~0.6x the time, val recall level), no validation (best.pt is the last epoch); bf16 on CPUs with native bf16 as in `crplace train`; `crplace train` defaults to the paper recipe), builds the map database from the database set, encodes the "
             "test queries, prints a few query results, the evaluation table with clear, rain and night rows and the "
             "trained model's R@1 beside a non-learned camera baseline on the same queries; for a model that reads radar also "
             "the R@1 after the bev-align re-ranking (`crplace eval --rerank bev-align`, ours, not the paper's: the top-20 "
             "re-sorted by their radar BEV maps, DIR/eval-bev-align.json). "
             "Leaves DIR/map.h5, DIR/queries.h5, DIR/run/best.pt (and run/curves.png), DIR/eval.json (the `crplace eval --json` "
             "output), DIR/pr.png and the HTML report DIR/report/. A rerun reuses every finished step.", epilog=DEMO_EPILOG)
    @click.option("--workdir", default="demo-work", show_default=True, type=click.Path(file_okay=False), help="Where everything goes.")
    @click.option("--epochs", default=None, type=click.IntRange(1), help="Training epochs (default: the demo's budget).")
    @click.option("--model", default="crplace", show_default=True, help="Variant to train.")
    @click.option("--seed", default=0, show_default=True, type=int)
    @click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"]))
    @click.option("--json", "as_json", is_flag=True, help="Print the summary (paths, metrics, timings) as JSON.")
    def demo_cmd(workdir, epochs, model, seed, device, as_json):
        from .cmd_db import print_eval_table, print_query_table
        from .demo import DemoConfig, run_demo

        cfg = DemoConfig(workdir=workdir, model=model, seed=seed, device=device)
        if epochs:
            cfg.epochs = epochs
        res = run_demo(cfg, progress=progress, log=info)
        if as_json:
            emit_json(res)
            return
        print_query_table(res["queries"])
        print_eval_table(res["eval"], [1, 5, 10], res["model"], 9.0)
        print_baseline_comparison(res["eval"], res["baseline"], res["model"], res.get("eval_rerank"))
        p = res["paths"]
        click.echo(f"PR curve: {p['pr_png']}")
        files = ("map", "queries", "checkpoint", "eval") + (("eval_rerank",) if res.get("eval_rerank") else ()) + ("pr_csv", "query_results")
        click.echo("files: " + ", ".join(p[k] for k in files))
        click.echo("timings [s]: " + ", ".join(f"{k} {v}" for k, v in res["seconds"].items()))
        click.echo("peak memory [MB, this process / largest worker] after each step: "
                   + ", ".join(f"{k} {v['process']}/{v['children']}" for k, v in res["peak_rss_mb"].items()))
