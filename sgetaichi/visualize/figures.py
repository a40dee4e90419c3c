"""The paper's pictures of a model's run over one scene, drawn with matplotlib (headless, Agg).

Every panel is a bird's-eye view of the ego grid in metres: ego forward (+x) up, left
(+y) to the left, the ego vehicle a black triangle at the origin. The functions take the
:class:`~.scene_run.FrameRecord` lists of :func:`~.scene_run.run_scene` and write one PNG each:

- :func:`gaussian_pca_figure`: the Gaussians' centres coloured by a PCA of their query
  features (one :class:`~.pca.FeaturePCA` for all panels, so colours compare across frames);
- :func:`opacity_figure`: the splatted opacity (max over z) and the centres coloured by
  opacity, with the ground truth's things outlined: the low-opacity shadows behind them;
- :func:`trajectory_figure`: a sample of the streaming state's slots followed over the
  frames they survive, in the first frame's ego frame, line width proportional to rho;
- :func:`occlusion_strip_figure`: ground truth, the per-frame model and SGE over frames
  where a region becomes occluded, the hidden voxels (:mod:`.hidden`) outlined.
"""
from __future__ import annotations

import os

import numpy as np

from sgetaichi.data.visualize import bev_semantics

PANEL_IN = 3.1     # panel size, inches
DPI = 100
HIDDEN_COLOR = "#00e5ff"


# --------------------------------------------------------------------------- helpers
def _figure(rows: int, cols: int, width: float = PANEL_IN, height: float = PANEL_IN, extra_h: float = 0.5):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(cols * width, rows * height + extra_h), dpi=DPI)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig, path) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight", pad_inches=0.08)
    return str(path)


def _extent(rng):
    """imshow extent of an oriented BEV (rows x descending, columns y descending)."""
    x0, y0, _, x1, y1, _ = (float(v) for v in rng)
    return (y1, y0, x0, x1)


def _orient(a: np.ndarray) -> np.ndarray:
    return a[::-1, ::-1]


def _bev_axes(ax, rng, view=None, title: str = ""):
    x0, y0, _, x1, y1, _ = (float(v) for v in rng)
    if view is not None:
        x0, y0, x1, y1 = view
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6, length=2, pad=1)
    if title:
        ax.set_title(title, fontsize=8, pad=3)


def _ego(ax, size: float = 1.6, pose=None, color="k"):
    tri = np.array([[size, 0.0], [-0.6 * size, 0.6 * size], [-0.6 * size, -0.6 * size]])  # (x, y) in ego
    if pose is not None:
        tri = tri @ pose[:2, :2].T + pose[:2, 3]
    from matplotlib.patches import Polygon

    ax.add_patch(Polygon(tri[:, ::-1], closed=True, color=color, zorder=5))


def _centres(rng, shape):
    x0, y0, _, x1, y1, _ = (float(v) for v in rng)
    xs = x0 + (np.arange(shape[0]) + 0.5) * (x1 - x0) / shape[0]
    ys = y0 + (np.arange(shape[1]) + 0.5) * (y1 - y0) / shape[1]
    return xs, ys


def _outline(ax, mask2d: np.ndarray, rng, color, lw=1.0, zorder=4):
    """Outline the True cells of an (X, Y) mask (a contour at 0.5 between cell centres)."""
    if not mask2d.any():
        return
    xs, ys = _centres(rng, mask2d.shape)
    pad = np.pad(mask2d.astype(np.float32), 1)
    dx, dy = xs[1] - xs[0] if len(xs) > 1 else 1.0, ys[1] - ys[0] if len(ys) > 1 else 1.0
    xs = np.concatenate([[xs[0] - dx], xs, [xs[-1] + dx]])
    ys = np.concatenate([[ys[0] - dy], ys, [ys[-1] + dy]])
    ax.contour(ys, xs, pad, levels=[0.5], colors=[color], linewidths=lw, zorder=zorder)


def _faded(img: np.ndarray, amount: float) -> np.ndarray:
    """Blend an RGB uint8 picture towards white by ``amount`` in [0, 1]."""
    return (img.astype(np.float32) * (1 - amount) + 255 * amount).astype(np.uint8)


def _records_by_frame(records) -> dict:
    return {int(r.frame_index): r for r in records}


def _pick(records, frames):
    by = _records_by_frame(records)
    missing = [f for f in frames if f not in by]
    if missing:
        raise ValueError(f"frames {missing} were not streamed (have {sorted(by)[:3]}..{sorted(by)[-1:]})")
    return [by[f] for f in frames]


def thing_columns(semantics: np.ndarray, table) -> np.ndarray:
    """(X, Y, Z) class ids -> (X, Y) bool: columns holding a thing class."""
    return np.isin(semantics, table.thing_classes).any(axis=2)


def fit_pca(records, frames):
    """A :class:`~.pca.FeaturePCA` fitted once on the query features of ``frames``."""
    from .pca import FeaturePCA

    return FeaturePCA().fit([r.gaussians.feats for r in _pick(records, frames)])


# --------------------------------------------------------------------------- (a)
def gaussian_pca_figure(records, frames, pca, table, grid_range, path, title: str = "") -> str:
    """A row of BEV panels: the Gaussians' centres coloured by the PCA of their query features.

    The ground truth's semantics, faded, lie underneath; points are drawn low to high
    (the top one of a column wins) and sized by the Gaussian's horizontal scale.
    """
    recs = _pick(records, frames)
    fig, axes = _figure(1, len(recs))
    for ax, r in zip(axes[0], recs):
        under = bev_semantics(r.semantics, table.colors, table.free_class)
        ax.imshow(_faded(under, 0.8), extent=_extent(grid_range), interpolation="nearest", zorder=0)
        g = r.gaussians
        order = np.argsort(g.means[:, 2])
        rgb = pca.colors(g.feats)[order]
        size = np.clip(np.mean(g.scales[order, :2], axis=1) * 14.0, 2.0, 30.0)
        ax.scatter(g.means[order, 1], g.means[order, 0], c=rgb, s=size, linewidths=0, zorder=2)
        _ego(ax)
        _bev_axes(ax, grid_range, title=f"frame {r.frame_index}  ({len(g.means)} Gaussians)")
    fig.suptitle(title or "Gaussians coloured by a PCA of their query features (one PCA for all frames)",
                 fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------- (b)
def opacity_figure(records, frames, table, grid_range, path, title: str = "") -> str:
    """Two rows of BEV panels: the splatted opacity (max over z), and the centres coloured by opacity.

    The ground truth's thing columns are outlined (cyan): behind them, out of the cameras'
    sight, the Gaussians have low opacity.
    """
    from matplotlib import colormaps

    recs = _pick(records, frames)
    fig, axes = _figure(2, len(recs), extra_h=0.7)
    cmap = colormaps["magma"]
    im = None
    for c, r in enumerate(recs):
        things = thing_columns(r.semantics, table)
        top, bottom = axes[0, c], axes[1, c]
        im = top.imshow(_orient(r.occupancy_bev), extent=_extent(grid_range), cmap=cmap, vmin=0.0, vmax=1.0,
                        interpolation="nearest")
        g = r.gaussians
        order = np.argsort(g.opacities)
        bottom.set_facecolor("black")
        bottom.scatter(g.means[order, 1], g.means[order, 0], c=g.opacities[order], cmap=cmap, vmin=0.0, vmax=1.0,
                       s=5, linewidths=0)
        for ax, name in ((top, "splatted opacity, max over z"), (bottom, "centres by opacity")):
            _outline(ax, things, grid_range, HIDDEN_COLOR, lw=0.8)
            _ego(ax, color="w")
            _bev_axes(ax, grid_range, title=f"frame {r.frame_index}: {name}")
    if im is not None:
        cb = fig.colorbar(im, ax=axes.ravel().tolist(), fraction=0.015, pad=0.01)
        cb.ax.tick_params(labelsize=6)
        cb.set_label("opacity", fontsize=7)
    fig.suptitle(title or "Opacity in bird's-eye view (cyan: ground-truth objects)", fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------- (c)
def slot_tracks(records, first: int, last: int) -> dict:
    """{slot_id: [(frame, (x, y, z) in the first frame's ego frame, rho, class id), ...]} over frames first..last."""
    recs = [r for r in records if first <= r.frame_index <= last]
    if not recs or recs[0].gaussians.slot_id is None:
        raise ValueError("slot trajectories need a streaming (SGE) model: the records have no slot ids")
    to_first = np.linalg.inv(recs[0].ego_to_global)
    tracks: dict = {}
    for r in recs:
        g = r.gaussians
        m = to_first @ r.ego_to_global
        p = g.means.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        for sid, xyz, rho, cls in zip(g.slot_id.tolist(), p, g.rho.tolist(), g.classes.tolist()):
            tracks.setdefault(int(sid), []).append((r.frame_index, xyz, float(rho), int(cls)))
    return tracks


def sample_tracks(tracks: dict, n: int, min_frames: int = 2, seed: int = 0) -> list[int]:
    """Up to ``n`` slot ids, drawn without replacement (seeded) among those living ``min_frames``
    or more; slots that live longest are drawn first when there are more than ``n``."""
    ids = sorted(s for s, t in tracks.items() if len(t) >= min_frames)
    if len(ids) <= n:
        return ids
    rng = np.random.default_rng(seed)
    life = np.array([len(tracks[s]) for s in ids], np.float64)
    p = life / life.sum()
    return sorted(int(s) for s in rng.choice(ids, size=n, replace=False, p=p))


def trajectory_figure(records, first: int, last: int, table, grid_range, path, n: int = 300, seed: int = 0,
                      title: str = "", max_width: float = 3.0) -> str:
    """One BEV panel in the first frame's ego frame: sampled slots' centres over the frames they survive.

    Each segment is as wide as the slot's confidence rho at its later frame (``max_width``
    points at rho = 1) and coloured by the slot's class; a dot marks where a slot ends.
    The ego path is the dashed black line; the first frame's ground truth lies underneath.
    """
    from matplotlib.collections import LineCollection

    tracks = slot_tracks(records, first, last)
    chosen = sample_tracks(tracks, n, seed=seed)
    recs = [r for r in records if first <= r.frame_index <= last]
    to_first = np.linalg.inv(recs[0].ego_to_global)
    fig, axes = _figure(1, 1, width=6.0, height=6.0, extra_h=0.4)
    ax = axes[0, 0]
    under = bev_semantics(recs[0].semantics, table.colors, table.free_class)
    ax.imshow(_faded(under, 0.75), extent=_extent(grid_range), interpolation="nearest", zorder=0)
    colors = np.asarray(table.colors, np.float64) / 255.0
    segs, widths, cols, ends, end_cols = [], [], [], [], []
    for sid in chosen:
        t = tracks[sid]
        for a, b in zip(t[:-1], t[1:]):
            segs.append([(a[1][1], a[1][0]), (b[1][1], b[1][0])])
            widths.append(max(0.15, max_width * b[2]))
            cols.append(colors[b[3]])
        ends.append((t[-1][1][1], t[-1][1][0]))
        end_cols.append(colors[t[-1][3]])
    if segs:
        ax.add_collection(LineCollection(segs, linewidths=widths, colors=cols, zorder=2, capstyle="round"))
        e = np.asarray(ends)
        ax.scatter(e[:, 0], e[:, 1], c=end_cols, s=6, edgecolors="k", linewidths=0.3, zorder=3)
    ego = np.array([(to_first @ r.ego_to_global)[:3, 3] for r in recs])
    ax.plot(ego[:, 1], ego[:, 0], "k--", lw=1.0, zorder=4)
    _ego(ax, pose=to_first @ recs[-1].ego_to_global)
    _bev_axes(ax, grid_range, title=f"frames {first}-{last}: {len(chosen)} of {len(tracks)} slots "
                                    f"(width: confidence rho)")
    fig.suptitle(title or "Slot trajectories in the first frame's ego frame", fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------- (d)
def hidden_scores(pred_sem: np.ndarray, gt_sem: np.ndarray, hidden: np.ndarray, free_class: int) -> dict:
    """On the hidden voxels: their count, occupancy IoU, and the class accuracy on GT-occupied ones."""
    h = hidden.astype(bool)
    g_occ, p_occ = (gt_sem != free_class) & h, (pred_sem != free_class) & h
    union = (g_occ | p_occ).sum()
    n_occ = g_occ.sum()
    return {"hidden": int(h.sum()), "gt_occupied": int(n_occ),
            "iou": float((g_occ & p_occ).sum() / union) if union else float("nan"),
            "accuracy": float((pred_sem[g_occ] == gt_sem[g_occ]).mean()) if n_occ else float("nan")}


def strip_view(hidden_cols, grid_range, margin: float = 6.0, min_size: float = 24.0):
    """(x0, y0, x1, y1) metres around the hidden columns of the strip's frames (the whole grid if none)."""
    x0, y0, _, x1, y1, _ = (float(v) for v in grid_range)
    m = np.any(np.asarray(hidden_cols), axis=0)
    if not m.any():
        return (x0, y0, x1, y1)
    xs, ys = _centres(grid_range, m.shape)
    ix, iy = np.nonzero(m)
    lo = np.array([xs[ix].min(), ys[iy].min()]) - margin
    hi = np.array([xs[ix].max(), ys[iy].max()]) + margin
    grow = np.maximum(min_size - (hi - lo), 0.0) / 2
    lo, hi = lo - grow, hi + grow
    side = max(hi - lo)          # square panels
    mid = (lo + hi) / 2
    lo, hi = mid - side / 2, mid + side / 2
    lo = np.maximum(lo, [x0, y0])
    hi = np.minimum(hi, [x1, y1])
    return (lo[0], lo[1], hi[0], hi[1])


def occlusion_strip_figure(sge_records, frames, hidden, table, grid_range, path, baseline_records=None,
                           sge_name: str = "SGE", baseline_name: str = "per-frame", zoom: bool = True,
                           title: str = "") -> str:
    """Rows GT | per-frame model (when given) | SGE over ``frames``, the hidden voxels outlined.

    ``hidden`` maps a frame index to its (X, Y, Z) hidden-voxel mask; a column is outlined
    when any of its voxels is hidden. Columns neither seen now nor hidden (never observed)
    are shaded. Each model panel's title gives the occupancy IoU and the class accuracy on
    the hidden voxels.
    """
    sge = _pick(sge_records, frames)
    rows = [("ground truth", None)]
    if baseline_records is not None:
        rows.append((baseline_name, _pick(baseline_records, frames)))
    rows.append((sge_name, sge))
    hid_cols = [hidden[f].any(axis=2) for f in frames]
    view = strip_view(hid_cols, grid_range) if zoom else None
    fig, axes = _figure(len(rows), len(frames), extra_h=0.6)
    for c, (f, r) in enumerate(zip(frames, sge)):
        seen_now = r.mask_camera.any(axis=2)
        never = ~seen_now & ~hid_cols[c]
        for rr_, (name, recs) in enumerate(rows):
            ax = axes[rr_, c]
            sem = r.semantics if recs is None else recs[c].pred_semantics
            img = bev_semantics(sem, table.colors, table.free_class).astype(np.float32)
            shade = _orient(never)
            img[shade] = img[shade] * 0.45 + 60 * 0.55
            ax.imshow(img.astype(np.uint8), extent=_extent(grid_range), interpolation="nearest")
            _outline(ax, hid_cols[c], grid_range, HIDDEN_COLOR, lw=1.1)
            _ego(ax)
            if recs is None:
                label = f"{name}, frame {f}: {int(hidden[f].sum())} hidden voxels"
            else:
                s = hidden_scores(recs[c].pred_semantics, r.semantics, hidden[f], table.free_class)
                label = f"{name}, frame {f}: hidden IoU {s['iou']:.2f}, acc {s['accuracy']:.2f}"
            _bev_axes(ax, grid_range, view, title=label)
    fig.suptitle(title or "A region becomes occluded: hidden voxels (seen before, not visible now) outlined in "
                          "cyan; never-seen columns shaded", fontsize=9)
    return _save(fig, path)


__all__ = ["gaussian_pca_figure", "opacity_figure", "trajectory_figure", "occlusion_strip_figure", "fit_pca",
           "slot_tracks", "sample_tracks", "hidden_scores", "strip_view", "thing_columns"]
