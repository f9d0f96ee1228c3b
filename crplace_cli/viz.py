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


def _validated(ep: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The epochs that hold a value of `y` and those values: with `--val-every N` only every Nth
    epoch is validated, and the recall line should join those, not break at every gap."""
    keep = np.isfinite(y)
    return ep[keep], y[keep]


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
        ax_r.plot(*_validated(ep, 100 * _col(history, f"val_r{n}")), "o-", color=c, label=f"R@{n}")
    ax_r.set_xlabel("epoch")
    ax_r.set_ylabel("validation recall [%]")
    ax_r.set_ylim(0, 102)
    ax_r.grid(True, alpha=0.3)
    ax_r.legend(loc="lower right", fontsize=8)
    ax_r.set_title("validation Recall@N")
    for ax in (ax_l, ax_r):
        ax.xaxis.get_major_locator().set_params(integer=True)
    return save_figure(fig, path)


LINE_STYLES = ("-", "--", ":", "-.")


def plot_learning_curves(runs: dict, path) -> str:
    """Every variant's training loss (left) and validation Recall@1 (right) per epoch in one
    figure; `runs`: {name: history rows as in `plot_training_curves`}."""
    plt = pyplot()
    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for i, (name, rows) in enumerate(runs.items()):
        ep = _col(rows, "epoch")
        # ten colours, then the same colours dashed, dotted, ...: every line stays distinguishable
        style = dict(color=f"C{i % 10}", linestyle=LINE_STYLES[(i // 10) % len(LINE_STYLES)], marker="o",
                     markersize=3, label=name)
        ax_l.plot(ep, _col(rows, "loss"), **style)
        ax_r.plot(*_validated(ep, 100 * _col(rows, "val_r1")), **style)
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


# --------------------------------------------------------------------------- one sample (`crplace show`)

# nuScenes camera order (models.batch.CAMERAS) -> the usual 2 x 3 layout, front row first
CAMERA_LAYOUT = ((2, "CAM_FRONT_LEFT"), (0, "CAM_FRONT"), (1, "CAM_FRONT_RIGHT"),
                 (4, "CAM_BACK_LEFT"), (3, "CAM_BACK"), (5, "CAM_BACK_RIGHT"))


def draw_radar(ax, static_xy: np.ndarray, dynamic_xy: np.ndarray, half_range: float, legend: bool = True) -> None:
    """Radar points in the LIDAR_TOP frame (x right, y up on the page): static blue, dynamic red."""
    ax.scatter(static_xy[:, 0], static_xy[:, 1], s=4, c="tab:blue", label=f"static ({len(static_xy)})", linewidths=0)
    ax.scatter(dynamic_xy[:, 0], dynamic_xy[:, 1], s=10, c="tab:red", marker="x", label=f"dynamic ({len(dynamic_xy)})",
               linewidths=1)
    ax.plot([0], [0], "k^", markersize=6)
    ax.set_xlim(-half_range, half_range)
    ax.set_ylim(-half_range, half_range)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (LiDAR)")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.25)
    if legend:
        ax.legend(loc="upper right", fontsize=7, markerscale=1.5)


def _bev_image(ax, grid: np.ndarray, half_range: float, **kw):
    """Show a [NX, NY] BEV map with x to the right and y up (element [ix, iy] at x_ix, y_iy)."""
    return ax.imshow(np.asarray(grid).T, origin="lower", extent=(-half_range, half_range, -half_range, half_range), **kw)


def draw_network_views(axes, views: dict, dynamic_xy: np.ndarray, half_range: float) -> None:
    """Four panels from a forward pass: the BAMG mask over the BEV, the fused BEV's channel norm,
    the 1-channel polar map and its DFT magnitude (`views`: see cmd_show.network_views)."""
    ax_m, ax_b, ax_p, ax_f = axes
    norm = views["bev_norm"]
    _bev_image(ax_m, norm, half_range, cmap="gray")
    if views.get("mask") is not None:
        masked = np.where(np.asarray(views["mask"]) < 0.5, 1.0, np.nan)
        _bev_image(ax_m, masked, half_range, cmap="autumn", alpha=0.6, vmin=0, vmax=1)
        frac = float((np.asarray(views["mask"]) < 0.5).mean())
        ax_m.set_title(f"BAMG mask over BEV ({100 * frac:.1f}% masked)", fontsize=9)
    else:
        ax_m.set_title("BEV (this model has no BAMG)", fontsize=9)
    ax_m.scatter(dynamic_xy[:, 0], dynamic_xy[:, 1], s=6, c="cyan", marker="x", linewidths=0.8)
    ax_m.set_xlim(-half_range, half_range)
    ax_m.set_ylim(-half_range, half_range)
    im = _bev_image(ax_b, norm, half_range, cmap="viridis")
    ax_b.figure.colorbar(im, ax=ax_b, fraction=0.046, pad=0.02)
    ax_b.set_title("fused BEV, channel norm", fontsize=9)
    for ax in (ax_m, ax_b):
        ax.set_xlabel("x [m]")
    maps = int(views.get("maps", 1))  # the head's polar maps, stacked along the rings: show the first
    pm = np.asarray(views["polar"])
    pm = pm[: pm.shape[0] // maps]
    rings, sectors = pm.shape
    im = ax_p.imshow(pm, origin="lower", aspect="auto", extent=(0, 360, 0, rings), cmap="magma")
    ax_p.figure.colorbar(im, ax=ax_p, fraction=0.046, pad=0.02)
    ax_p.set_xlabel("sector angle [deg]")
    ax_p.set_ylabel("ring")
    ax_p.set_title(f"polar map ({rings} x {sectors})" + (f", 1 of {maps}" if maps > 1 else ""), fontsize=9)
    axes, crop = views.get("axes", "2d"), views.get("crop")
    spec, rect = polar_spectrum(pm, axes, crop, views.get("norm", "none"))
    im = ax_f.imshow(np.log1p(spec), origin="lower", aspect="auto", cmap="magma")
    ax_f.figure.colorbar(im, ax=ax_f, fraction=0.046, pad=0.02)
    if rect:
        from matplotlib.patches import Rectangle

        top, left, h, w = rect
        ax_f.add_patch(Rectangle((left - 0.5, top - 0.5), w, h, fill=False, ec="cyan", lw=1))
    ax_f.set_xlabel("sector frequency")
    ax_f.set_ylabel("ring frequency" if axes == "2d" else "ring")
    ax_f.set_title(("log(1 + |DFT|)" if axes == "2d" else "log(1 + |DFT over sectors|) per ring")
                   + (f", kept {rect[2]}x{rect[3]}" if rect else ""), fontsize=9)


def polar_spectrum(pm: np.ndarray, axes: str = "2d", crop: int | None = None, norm: str = "none"):
    """(|DFT| the DFT head takes of one polar map [rings, S], the block it keeps as (row, col,
    rows, cols) or None): the 2-D spectrum, zero frequency centred, and its central crop x crop;
    or per ring the sector spectrum's S // 2 + 1 distinct frequencies and the first `crop`. Uses
    the head's own normalisation (models/descriptor.py), so the kept block is the descriptor's."""
    import torch

    from models.descriptor import centre_origin, dft_magnitude, normalise_polar_map

    t = normalise_polar_map(torch.as_tensor(np.asarray(pm), dtype=torch.float64), norm)
    rings, sectors = t.shape
    spec = dft_magnitude(t, axes)
    if axes == "2d":
        rect = (*centre_origin(rings, sectors, crop), crop, crop) if crop else None
    else:
        spec = spec[:, : sectors // 2 + 1]
        rect = (0, 0, rings, crop) if crop else None
    return spec.numpy(), rect


def plot_sample(path, images: np.ndarray, static_xy: np.ndarray, dynamic_xy: np.ndarray, title: str,
                half_range: float = 51.2, views: dict | None = None) -> str:
    """`crplace show`: the six cameras (2 x 3), the radar points (static vs dynamic), and with
    `views` the network's BAMG mask, fused BEV, polar map and DFT magnitude (paper Figs. 1-3)."""
    plt = pyplot()
    n_low = 1 + (4 if views is not None else 0)
    fig = plt.figure(figsize=(max(12, 3.6 * n_low), 9.5 if views is None else 8.5), dpi=100, layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=(1.0, 1.25 if views is None else 0.9))
    cams = top.subplots(2, 3)
    for ax, (i, name) in zip(cams.ravel(), CAMERA_LAYOUT):
        ax.imshow(images[i])
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    low = np.atleast_1d(bottom.subplots(1, n_low))
    draw_radar(low[0], static_xy, dynamic_xy, half_range)
    low[0].set_title("radar points, LiDAR frame", fontsize=9)
    if views is not None:
        draw_network_views(low[1:], views, dynamic_xy, half_range)
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


# --------------------------------------------------------------------------- the eval report


def plot_recall_curve(path, recall: dict, radius: float) -> str:
    """Recall@N against N (`recall`: {N: fraction}), in per cent."""
    plt = pyplot()
    ns = sorted(int(n) for n in recall)
    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=120)
    ax.plot(ns, [100 * recall[n] for n in ns], "o-", markersize=3)
    for n in (1, 5, 10):
        if n in recall:
            ax.annotate(f"{100 * recall[n]:.1f}", (n, 100 * recall[n]), textcoords="offset points", xytext=(4, -12), fontsize=8)
    ax.set_xlabel("N (top-N retrieved)")
    ax.set_ylabel("Recall@N [%]")
    ax.set_xlim(0.5, max(ns, default=1) + 0.5)
    ax.set_ylim(0, 102)
    ax.grid(True, alpha=0.3)
    ax.set_title(f"Recall@N (d <= {radius:g} m)")
    return save_figure(fig, path)


def plot_trajectory(path, map_xy, query_xy, match_xy, correct, has_positive) -> str:
    """Map poses grey; queries green (top-1 within the radius) or red (a line to the retrieved
    frame), orange when no map frame lies within the radius."""
    from matplotlib.collections import LineCollection

    plt = pyplot()
    map_xy, query_xy, match_xy = (np.asarray(a, np.float64) for a in (map_xy, query_xy, match_xy))
    correct, has_positive = np.asarray(correct, bool), np.asarray(has_positive, bool)
    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    ax.scatter(map_xy[:, 0], map_xy[:, 1], s=8, c="0.6", label=f"map ({len(map_xy)})", linewidths=0)
    wrong = ~correct
    ax.add_collection(LineCollection(np.stack([query_xy[wrong], match_xy[wrong]], 1), colors="tab:red", linewidths=0.6,
                                     alpha=0.6))
    for sel, colour, label in ((correct, "tab:green", "top-1 correct"), (wrong & has_positive, "tab:red", "top-1 wrong"),
                               (wrong & ~has_positive, "tab:orange", "no map frame near")):
        ax.scatter(query_xy[sel, 0], query_xy[sel, 1], s=12, c=colour, label=f"{label} ({int(sel.sum())})", linewidths=0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (global)")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, markerscale=2)
    ax.set_title("queries and their top-1")
    return save_figure(fig, path)


def plot_pair(path, query: tuple, match: tuple, titles: tuple, half_range: float = 51.2) -> str:
    """One gallery row: (front image, static xy, dynamic xy) of the query and of its top-1, as
    front camera + radar points side by side."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(12, 2.8), dpi=90, gridspec_kw={"width_ratios": (1.6, 1, 1.6, 1)})
    for (img, st, dy), title, (ax_c, ax_r) in zip((query, match), titles, (axes[:2], axes[2:])):
        ax_c.imshow(img)
        ax_c.set_title(f"{title}: CAM_FRONT", fontsize=8)
        ax_c.axis("off")
        draw_radar(ax_r, st, dy, half_range, legend=False)
        ax_r.set_title(f"radar: {len(st)} static, {len(dy)} dynamic", fontsize=8)
        ax_r.tick_params(labelsize=6)
        ax_r.xaxis.label.set_size(7)
        ax_r.yaxis.label.set_size(7)
    return save_figure(fig, path)
