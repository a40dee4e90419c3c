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
DPI = 110
HIDDEN_COLOR = "#00e5ff"
THING_COLOR = "#ff1f1f"


# --------------------------------------------------------------------------- helpers
def _figure(rows: int, cols: int, width: float = PANEL_IN, height: float = PANEL_IN, extra_h: float = 0.5):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(cols * width, rows * height + extra_h), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig, path) -> str:
    """Write the figure as a PNG of at most 256 colours (a quarter of the bytes of full RGB)."""
    import io

    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight", pad_inches=0.08)
    buf.seek(0)
    img = Image.open(buf).convert("RGB")
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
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
    """Outline the True cells of an (X, Y) mask along the cell edges (one segment per edge between
    a True cell and a False one or the grid's border)."""
    from matplotlib.collections import LineCollection

    m = np.pad(np.asarray(mask2d, bool), 1)
    if not m.any():
        return
    x0, y0, _, x1, y1, _ = (float(v) for v in rng)
    dx, dy = (x1 - x0) / mask2d.shape[0], (y1 - y0) / mask2d.shape[1]
    segs = []
    # edges between rows i-1 and i (constant x = x0 + i dx), over column j: y in [y0 + j dy, y0 + (j+1) dy]
    ii, jj = np.nonzero(m[1:, 1:-1] != m[:-1, 1:-1])
    for i, j in zip(ii.tolist(), jj.tolist()):
        x = x0 + i * dx
        segs.append([(y0 + j * dy, x), (y0 + (j + 1) * dy, x)])
    ii, jj = np.nonzero(m[1:-1, 1:] != m[1:-1, :-1])
    for i, j in zip(ii.tolist(), jj.tolist()):
        y = y0 + j * dy
        segs.append([(y, x0 + i * dx), (y, x0 + (i + 1) * dx)])
    ax.add_collection(LineCollection(segs, colors=[color], linewidths=lw, zorder=zorder))


def _faded(img: np.ndarray, amount: float) -> np.ndarray:
    """Blend an RGB uint8 picture towards white by ``amount`` in [0, 1]."""
    return (img.astype(np.float32) * (1 - amount) + 255 * amount).astype(np.uint8)


def _hatch(ax, mask2d: np.ndarray, rng, up: int = 4, zorder=3):
    """Dark diagonal stripes over the True cells of an (X, Y) mask (what the colours under it keep)."""
    m = np.repeat(np.repeat(_orient(np.asarray(mask2d, bool)), up, 0), up, 1)
    if not m.any():
        return
    i, j = np.indices(m.shape)
    stripe = m & (((i + j) % (2 * up)) < max(1, up // 2))
    rgba = np.zeros(m.shape + (4,), np.float32)
    rgba[stripe] = (0.1, 0.1, 0.1, 0.75)
    ax.imshow(rgba, extent=_extent(rng), interpolation="nearest", zorder=zorder)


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

    The ground truth's semantics, faded, lie underneath; points are drawn from the least
    to the most opaque (the opaque ones, which make the surfaces, end on top) and sized by
    the Gaussian's horizontal scale.
    """
    recs = _pick(records, frames)
    fig, axes = _figure(1, len(recs))
    for ax, r in zip(axes[0], recs):
        under = bev_semantics(r.semantics, table.colors, table.free_class)
        ax.imshow(_faded(under, 0.8), extent=_extent(grid_range), interpolation="nearest", zorder=0)
        g = r.gaussians
        order = np.argsort(g.opacities, kind="stable")
        rgb = pca.colors(g.feats)[order]
        size = np.clip(np.mean(g.scales[order, :2], axis=1) * 8.0, 1.5, 16.0)
        ax.scatter(g.means[order, 1], g.means[order, 0], c=rgb, s=size, linewidths=0, zorder=2)
        _ego(ax)
        _bev_axes(ax, grid_range, title=f"frame {r.frame_index}  ({len(g.means)} Gaussians)")
    fig.suptitle(title or "Gaussians coloured by a PCA of their query features (one PCA for all frames)",
                 fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------- (b)
def ground_level(semantics: np.ndarray, free_class: int) -> int:
    """The z level most often occupied in the ground truth (the road / terrain layer)."""
    return int(np.argmax((semantics != free_class).reshape(-1, semantics.shape[2]).mean(axis=0)))


def opacity_figure(records, frames, table, grid_range, path, title: str = "") -> str:
    """Two rows of BEV panels: the splatted opacity above the ground (max over z), and the fine
    Gaussians' centres coloured by opacity.

    The splat is the model's occupancy volume (every Gaussian) over the z levels above
    :func:`ground_level` (the ground layer is opaque everywhere and would hide the rest).
    The ground truth's thing columns are outlined (cyan): behind them, out of the cameras'
    sight, the opacity falls.
    """
    from matplotlib import colormaps

    recs = _pick(records, frames)
    fig, axes = _figure(2, len(recs), height=PANEL_IN * 0.9, extra_h=0.4)
    cmap = colormaps["magma"]
    im = None
    for c, r in enumerate(recs):
        things = thing_columns(r.semantics, table)
        top, bottom = axes[0, c], axes[1, c]
        z0 = ground_level(r.semantics, table.free_class) + 1
        occ = r.occupancy[..., z0:].astype(np.float32)
        bev = occ.max(axis=2) if occ.shape[2] else np.zeros(occ.shape[:2], np.float32)
        im = top.imshow(_orient(bev), extent=_extent(grid_range), cmap=cmap, vmin=0.0, vmax=1.0,
                        interpolation="nearest")
        g = r.gaussians
        order = np.argsort(g.opacities, kind="stable")
        bottom.set_facecolor("black")
        bottom.scatter(g.means[order, 1], g.means[order, 0], c=g.opacities[order], cmap=cmap, vmin=0.0, vmax=1.0,
                       s=5, linewidths=0)
        for ax in (top, bottom):
            _outline(ax, things, grid_range, HIDDEN_COLOR, lw=0.8)
            _ego(ax, color="w")
        _bev_axes(top, grid_range, title=f"frame {r.frame_index}")
        _bev_axes(bottom, grid_range)
        if c == 0:
            top.set_ylabel(f"splatted opacity, max over\nz levels above {z0 - 1} (ground)", fontsize=7)
            bottom.set_ylabel("fine Gaussians' centres\nby opacity", fontsize=7)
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


def step_lengths(tracks: dict) -> np.ndarray:
    """Horizontal distances (m) a slot's centre moves between consecutive frames, over all slots
    (in the common frame, so a slot that stays on a static surface moves ~0)."""
    steps = [np.hypot(*(b[1][:2] - a[1][:2])) for t in tracks.values() for a, b in zip(t[:-1], t[1:])
             if b[0] == a[0] + 1]
    return np.asarray(steps, np.float64)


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
    steps = step_lengths(tracks)
    med = f", median step {np.median(steps):.2f} m/frame" if len(steps) else ""
    _bev_axes(ax, grid_range, title=f"frames {first}-{last}: {len(chosen)} of {len(tracks)} slots "
                                    f"(width: confidence rho){med}")
    fig.suptitle(title or "Slot trajectories in the first frame's ego frame", fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------- (d)
def hidden_scores(pred_sem: np.ndarray, gt_sem: np.ndarray, hidden: np.ndarray, free_class: int,
                  thing_classes=()) -> dict:
    """On the hidden voxels: their count, the occupancy IoU, the class accuracy on the GT-occupied ones
    and on the GT thing ones (NaN where there are none)."""
    h = hidden.astype(bool)
    g_occ, p_occ = (gt_sem != free_class) & h, (pred_sem != free_class) & h
    g_thing = np.isin(gt_sem, list(thing_classes)) & h
    union = (g_occ | p_occ).sum()
    n_occ, n_thing = int(g_occ.sum()), int(g_thing.sum())
    return {"hidden": int(h.sum()), "gt_occupied": n_occ, "gt_things": n_thing,
            "iou": float((g_occ & p_occ).sum() / union) if union else float("nan"),
            "accuracy": float((pred_sem[g_occ] == gt_sem[g_occ]).mean()) if n_occ else float("nan"),
            "thing_accuracy": float((pred_sem[g_thing] == gt_sem[g_thing]).mean()) if n_thing else float("nan")}


def strip_view(counts2d, grid_range, side: float | None = None):
    """(x0, y0, x1, y1) metres: the square of ``side`` metres (default half the grid's x extent)
    holding the most of ``counts2d`` (X, Y), e.g. the hidden occupied voxels of the strip's
    frames; the whole grid when there are none or ``side`` covers it."""
    x0, y0, _, x1, y1, _ = (float(v) for v in grid_range)
    c = np.asarray(counts2d, np.float64)
    side = (x1 - x0) / 2 if side is None else float(side)
    nx = min(c.shape[0], max(1, int(round(side / (x1 - x0) * c.shape[0]))))
    ny = min(c.shape[1], max(1, int(round(side / (y1 - y0) * c.shape[1]))))
    if not c.any() or (nx == c.shape[0] and ny == c.shape[1]):
        return (x0, y0, x1, y1)
    integ = np.pad(c.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    sums = integ[nx:, ny:] - integ[:-nx, ny:] - integ[nx:, :-ny] + integ[:-nx, :-ny]
    i, j = np.unravel_index(int(np.argmax(sums)), sums.shape)
    dx, dy = (x1 - x0) / c.shape[0], (y1 - y0) / c.shape[1]
    return (x0 + i * dx, y0 + j * dy, x0 + (i + nx) * dx, y0 + (j + ny) * dy)


def occlusion_strip_figure(sge_records, frames, hidden, table, grid_range, path, baseline_records=None,
                           sge_name: str = "SGE", baseline_name: str = "per-frame", zoom: float | None = None,
                           title: str = "") -> str:
    """Rows GT | per-frame model (when given) | SGE over ``frames``, the hidden voxels outlined.

    ``hidden`` maps a frame index to its (X, Y, Z) hidden-voxel mask. A column is outlined
    (cyan) when one of its hidden voxels is occupied in the ground truth (hidden free space,
    most of the air behind buildings, has nothing to show from above), and in red when one
    holds a thing class (a hidden object); columns neither seen now nor hidden (never
    observed) are hatched. Each model panel gives, over all the frame's hidden voxels, the
    occupancy IoU and the class accuracy on the GT-occupied and on the GT thing voxels. The panels show
    the ``zoom`` metres square (default half the grid) holding the most hidden occupied voxels,
    a hidden thing voxel counting 20 (:func:`strip_view`; ``zoom=0``: the whole grid).
    """
    sge = _pick(sge_records, frames)
    rows = [("ground truth", None)]
    if baseline_records is not None:
        rows.append((baseline_name, _pick(baseline_records, frames)))
    rows.append((sge_name, sge))
    hid_vox = [hidden[f] & (r.semantics != table.free_class) for f, r in zip(frames, sge)]
    hid_thing = [hidden[f] & np.isin(r.semantics, table.thing_classes) for f, r in zip(frames, sge)]
    hid_occ = [h.any(axis=2) for h in hid_vox]
    weight = sum(h.sum(axis=2) for h in hid_vox) + 20 * sum(h.sum(axis=2) for h in hid_thing)
    view = None if zoom == 0 else strip_view(weight, grid_range, zoom)
    fig, axes = _figure(len(rows), len(frames), extra_h=0.5)
    box = dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.85)
    for c, (f, r) in enumerate(zip(frames, sge)):
        never = ~r.mask_camera.any(axis=2) & ~hidden[f].any(axis=2)
        for k, (name, recs) in enumerate(rows):
            ax = axes[k, c]
            sem = r.semantics if recs is None else recs[c].pred_semantics
            img = bev_semantics(sem, table.colors, table.free_class)
            ax.imshow(img, extent=_extent(grid_range), interpolation="nearest")
            _hatch(ax, never, grid_range)
            _outline(ax, hid_occ[c], grid_range, HIDDEN_COLOR, lw=0.7)
            _outline(ax, hid_thing[c].any(axis=2), grid_range, THING_COLOR, lw=1.6, zorder=5)
            _ego(ax)
            if recs is None:
                label = f"{int(hidden[f].sum())} hidden voxels"
            else:
                sc = hidden_scores(recs[c].pred_semantics, r.semantics, hidden[f], table.free_class,
                                   table.thing_classes)
                label = f"hidden: IoU {sc['iou']:.2f}, acc {sc['accuracy']:.2f}, objects {sc['thing_accuracy']:.2f}"
            _bev_axes(ax, grid_range, view, title=f"frame {f}" if k == 0 else "")
            ax.text(0.02, 0.02, label, transform=ax.transAxes, fontsize=7, va="bottom", ha="left", bbox=box,
                    zorder=6)
            if c == 0:
                ax.set_ylabel(name, fontsize=8)
    fig.suptitle(title or "A region becomes occluded: columns with hidden occupied voxels (seen before, not "
                          "visible now) outlined in cyan, hidden objects in red; never-seen columns hatched",
                 fontsize=9)
    return _save(fig, path)


__all__ = ["gaussian_pca_figure", "opacity_figure", "trajectory_figure", "occlusion_strip_figure", "fit_pca",
           "slot_tracks", "sample_tracks", "step_lengths", "hidden_scores", "strip_view", "thing_columns", "ground_level"]
