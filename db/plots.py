"""The PR curve as a PNG (max-F1 point marked) and as CSV; both written atomically.

The other pictures (training curves, the eval report, `crplace show`) are in crplace_cli/viz.py;
this module stays here because db/ must not import torch and its users need only matplotlib."""
from __future__ import annotations

import contextlib
import csv
import os

import numpy as np


def _tmp(path: str) -> str:
    d, b = os.path.split(os.path.abspath(path))
    return os.path.join(d, f".{b}.tmp{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temporary name beside `path`; rename it to `path` on success, remove it on any
    failure (Ctrl-C, full disk), so neither a half-written file nor litter is left."""
    tmp = _tmp(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_pr_csv(path, curve: dict) -> str:
    """Columns threshold, precision, recall, f1 (one row per curve point)."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["threshold", "precision", "recall", "f1"])
        for row in zip(curve["threshold"], curve["precision"], curve["recall"], curve["f1"]):
            w.writerow([f"{v:.9g}" for v in row])
    return path


def read_pr_csv(path) -> dict:
    """The curve dict (threshold, precision, recall, f1 lists) of a file `write_pr_csv` wrote."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {k: [float(r[k]) for r in rows] for k in ("threshold", "precision", "recall", "f1")}


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_pr(path, curves: dict, title: str = "Precision-recall (top-1)") -> str:
    """`curves`: {label: curve dict}; each curve drawn with its max-F1 point marked."""
    fig, ax = pyplot().subplots(figsize=(5, 4.5), dpi=120)
    for label, c in curves.items():
        r, p, f1 = np.asarray(c["recall"]), np.asarray(c["precision"]), np.asarray(c["f1"])
        if len(r) == 0:
            continue
        line, = ax.plot(r, p, label=label)
        j = int(np.argmax(f1))
        ax.plot([r[j]], [p[j]], "o", color=line.get_color(), markersize=7,
                label=f"max F1 = {f1[j]:.3f} ({label})")
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower left", fontsize=8)
    else:                       # every curve empty: an empty plot, without matplotlib's legend warning
        ax.text(0.5, 0.5, "no points to draw", ha="center", va="center",
                transform=ax.transAxes, fontsize=9)
    return save_figure(fig, path)


def save_figure(fig, path) -> str:
    """Write a matplotlib figure atomically (format from the extension: png, pdf, svg; else png),
    creating the folder; the figure is closed either way."""
    import matplotlib.pyplot as plt

    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    ext = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    try:
        if fig.get_layout_engine() is None:  # a figure with its own layout (constrained) keeps it
            fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=ext if ext in ("png", "pdf", "svg") else "png")
    finally:
        plt.close(fig)
    return path
