"""Every picture crplace draws (as hloc keeps its visualization.py): training curves, the eval
report's figures, and `crplace show`'s sample sheet.

Plain functions: arrays / dicts in, a PNG path out, each written atomically (`db.plots.save_figure`)
on matplotlib's headless Agg backend. The PR curve itself lives in `db/plots.py` (db/ has no torch)
and is called from here.
"""
from __future__ import annotations

import math

import numpy as np

from db.plots import pyplot, save_figure


def _col(rows: list[dict], key: str) -> np.ndarray:
    """Column `key` of history rows as floats (NaN where missing or empty, as metrics.csv may hold)."""
    out = []
    for r in rows:
        v = r.get(key)
        try:
            out.append(float(v))
        except (TypeError, ValueError):
            out.append(math.nan)
    return np.asarray(out, np.float64)


# --------------------------------------------------------------------------- training


def plot_training_curves(history: list[dict], path) -> str:
    """RUN/curves.png: training loss, learning rate and validation Recall@1/5/10 per epoch.

    `history`: the rows train.py writes to metrics.csv (epoch, loss, lr, val_r1, val_r5, val_r10,
    seconds); values may be strings (read back from the CSV)."""
    plt = pyplot()
    ep = _col(history, "epoch")
    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(9, 3.6), dpi=110)
    ax_l.plot(ep, _col(history, "loss"), "o-", color="C0", label="loss")
    ax_l.set_xlabel("epoch")
    ax_l.set_ylabel("training loss", color="C0")
    ax_l.grid(True, alpha=0.3)
    ax_lr = ax_l.twinx()
    ax_lr.plot(ep, _col(history, "lr"), "s--", color="C3", markersize=3, label="lr")
    ax_lr.set_ylabel("learning rate", color="C3")
    ax_lr.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    ax_l.set_title("loss and learning rate")
    for n, c in ((1, "C0"), (5, "C1"), (10, "C2")):
        ax_r.plot(ep, 100 * _col(history, f"val_r{n}"), "o-", color=c, label=f"R@{n}")
    ax_r.set_xlabel("epoch")
    ax_r.set_ylabel("validation recall [%]")
    ax_r.set_ylim(0, 102)
    ax_r.grid(True, alpha=0.3)
    ax_r.legend(loc="lower right", fontsize=8)
    ax_r.set_title("validation Recall@N")
    for ax in (ax_l, ax_r):
        ax.xaxis.get_major_locator().set_params(integer=True)
    return save_figure(fig, path)


def plot_learning_curves(runs: dict, path) -> str:
    """Every variant's training loss (left) and validation Recall@1 (right) per epoch in one
    figure; `runs`: {name: history rows as in `plot_training_curves`}."""
    plt = pyplot()
    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for i, (name, rows) in enumerate(runs.items()):
        ep = _col(rows, "epoch")
        ax_l.plot(ep, _col(rows, "loss"), "o-", color=f"C{i % 10}", markersize=3, label=name)
        ax_r.plot(ep, 100 * _col(rows, "val_r1"), "o-", color=f"C{i % 10}", markersize=3, label=name)
    ax_l.set_ylabel("training loss")
    ax_r.set_ylabel("validation R@1 [%]")
    ax_r.set_ylim(0, 102)
    for ax in (ax_l, ax_r):
        ax.set_xlabel("epoch")
        ax.grid(True, alpha=0.3)
        ax.xaxis.get_major_locator().set_params(integer=True)
    if runs:
        ax_r.legend(loc="best", fontsize=8)
    ax_l.set_title("training loss")
    ax_r.set_title("validation Recall@1")
    return save_figure(fig, path)
