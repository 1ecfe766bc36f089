"""Figures of a run (matplotlib, Agg): reconstructions against the ground truth, per-scene CD bars.

``scene_views`` draws one test scene: one row per method (SSD, VIRDO,
nearest, then any other), three orthographic views as columns (VIEWS: front
x-z, side y-z where the blade's bending shows, oblique), the long z axis
horizontal. Each reconstruction is coloured by every vertex's (or, for
``SurfacePoints``, every point's) squared distance to the nearest
ground-truth surface point x 1e3 (``vertex_errors``): the units of the
table's Chamfer x 1e3, on one fixed colour range (ERROR_MAX) for every method
and every figure, with one colour bar. The ground-truth points are drawn over
it as small dark dots. A view's axis limits come from the ground truth, the
same for every method of the scene, and fill the panel; the side view of a
thin object stretches its vertical (y) axis by the factor its header states.
Meshes are drawn as their projected triangles sorted by depth (painter's
algorithm), each face coloured by the mean of its vertices' values and lit by
a fixed light. Each row's title gives the method's CD x 1e3, F-score at the
smallest threshold and normal consistency; a failure is a text panel with its
reason.

``cd_bars`` draws every test scene's Chamfer x 1e3 per method, in rows of at
most BARS_PER_ROW scenes, failures marked. ``pick_figure_scenes`` chooses
the scenes drawn: spread over SSD's CD ranking (best, median, worst for 3).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib
import numpy as np
from matplotlib import colors as mcolors
from matplotlib import ticker as mticker
from matplotlib import transforms as mtransforms
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from scipy.spatial import cKDTree

from experiments.paper_numbers import METHOD_NAMES
from ssd_jax.methods import SurfacePoints

METHOD_ORDER = ("ssd", "virdo", "nearest")  # rows and bars in this order, then any other method
RANKING_METHOD = "ssd"  # the method whose CD ranking picks the figure scenes

# (name, horizontal axis, vertical axis, may stretch the vertical axis); depth = horizontal x vertical
VIEWS = (
    ("front (x-z)", (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), False),
    ("side (y-z)", (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), True),
    ("oblique", (0.3, 0.4, 1.0), (1.0, -0.8, 0.0), False),
)
MAX_STRETCH = 10.0  # the most a thin view's vertical axis is stretched
STRETCHES = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0)  # stretch factors offered (the largest that fits)
PANEL_SIZE = (4.0, 1.35)  # inches (width, height) of one view
ROW_TITLE = 0.28  # inches above each row for its title
MARGIN = 0.08  # share of the drawn extent left around it in a panel
REACH = 0.25  # a reconstruction widens a view's limits by at most this share of the GT's extent per side
MAX_GT_POINTS = 3000  # GT points drawn per panel
GT_STYLE = {"s": 0.35, "c": "black", "alpha": 0.35, "linewidths": 0}
ERROR_MAX = 2.0  # colour range top, squared distance x 1e3 (distance ~0.045); above it saturates
ERROR_CMAP = "YlOrRd"  # low error light, high error dark red
ERROR_TICKS = (0.0, 0.05, 0.2, 0.5, 1.0, 2.0)
LIGHT = np.array([-0.1, 0.1, 1.0]) / np.linalg.norm([-0.1, 0.1, 1.0])  # view coordinates, near the viewer
DPI = 100
LOG_SCALE_SPAN = 30.0  # log y axis when max/min of the bars exceeds this
BARS_PER_ROW = 50  # scenes per row of the bar chart


def _label(object_id: int, deform_id: int | None) -> str:
    return f"object {object_id}, " + ("nominal" if deform_id is None else f"deform {deform_id}")


def _name(method: str) -> str:
    return METHOD_NAMES.get(method, method)


def ordered_methods(methods) -> list[str]:
    """``methods`` in METHOD_ORDER, then the others in their given order."""
    methods = list(methods)
    return [m for m in METHOD_ORDER if m in methods] + [m for m in methods if m not in METHOD_ORDER]


def vertex_errors(points: np.ndarray, surface: np.ndarray | cKDTree) -> np.ndarray:
    """(N,) squared distance x 1e3 from each point to its nearest ground-truth surface point.

    Args:
      points: (N, 3) mesh vertices or surface points.
      surface: (S, 3) ground-truth surface points, or a cKDTree of them.
    """
    tree = surface if isinstance(surface, cKDTree) else cKDTree(np.asarray(surface, np.float64))
    distances, _ = tree.query(np.asarray(points, np.float64))
    return 1e3 * distances**2


def _basis(horizontal, vertical) -> np.ndarray:
    """(3, 3) rows: unit horizontal, vertical and depth (towards the viewer) directions."""
    h = np.asarray(horizontal, np.float64)
    h = h / np.linalg.norm(h)
    v = np.asarray(vertical, np.float64)
    v = v - (v @ h) * h
    v = v / np.linalg.norm(v)
    return np.stack([h, v, np.cross(h, v)])


def _nice_stretch(ratio: float) -> float:
    return max(s for s in STRETCHES if s <= max(1.0, min(ratio, MAX_STRETCH)))


def view_frames(surface: np.ndarray, others: Sequence[np.ndarray] = ()) -> list[dict]:
    """Per view: its basis, vertical stretch and axis limits, one frame for every method of a scene.

    The stretch comes from the ground truth ``surface``; the limits cover it
    and the reconstructions' points ``others`` as far as REACH of the ground
    truth's extent beyond it, at equal scale after the stretch and at the
    panel's aspect (PANEL_SIZE).
    """
    width, height = PANEL_SIZE
    frames = []
    for name, horizontal, vertical, may_stretch in VIEWS:
        basis = _basis(horizontal, vertical)
        projected = surface @ basis[:2].T
        low, high = projected.min(axis=0), projected.max(axis=0)
        extent = np.maximum(high - low, 1e-6)
        stretch = _nice_stretch(extent[0] / extent[1] * height / width) if may_stretch else 1.0
        for points in others:
            if len(points):
                other = np.asarray(points, np.float64) @ basis[:2].T
                low = np.minimum(low, np.maximum(other.min(axis=0), low - REACH * extent))
                high = np.maximum(high, np.minimum(other.max(axis=0), high + REACH * extent))
        extent = np.maximum(high - low, 1e-6)
        extent = extent * (1 + 2 * MARGIN) * np.array([1.0, stretch])
        centre = (low + high) / 2 * np.array([1.0, stretch])
        scale = max(extent[0] / width, extent[1] / height)  # data units per inch
        half = np.array([width, height]) * scale / 2
        frames.append({"name": name, "basis": basis, "stretch": stretch,
                       "xlim": (centre[0] - half[0], centre[0] + half[0]),
                       "ylim": (centre[1] - half[1], centre[1] + half[1])})
    return frames


def _project(points: np.ndarray, frame: dict) -> np.ndarray:
    """(N, 3) panel coordinates (horizontal, stretched vertical, depth) of world points."""
    projected = np.asarray(points, np.float64) @ frame["basis"].T
    projected[:, 1] *= frame["stretch"]
    return projected


def _shade(colours: np.ndarray, normals: np.ndarray | None, frame: dict) -> np.ndarray:
    if normals is None:
        return colours
    normals = np.asarray(normals, np.float64) @ frame["basis"].T
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    brightness = 0.65 + 0.35 * np.abs(normals @ LIGHT)
    return np.clip(colours * brightness[:, None], 0.0, 1.0)


def _draw_mesh(axis, mesh, errors: np.ndarray, frame: dict, norm, cmap) -> None:
    faces = np.asarray(mesh.faces)
    triangles = _project(mesh.vertices, frame)[faces]
    order = np.argsort(triangles[:, :, 2].mean(axis=1))  # far faces first
    colours = cmap(norm(errors[faces].mean(axis=1)))[:, :3]
    colours = _shade(colours, mesh.face_normals, frame)
    axis.add_collection(PolyCollection(triangles[order, :, :2], facecolors=colours[order],
                                       edgecolors="none", linewidths=0, antialiased=False))


def _draw_points(axis, points: np.ndarray, normals, errors: np.ndarray, frame: dict, norm, cmap) -> None:
    projected = _project(points, frame)
    order = np.argsort(projected[:, 2])
    colours = _shade(cmap(norm(errors))[:, :3], normals, frame)
    axis.scatter(projected[order, 0], projected[order, 1], s=1.2, c=colours[order], linewidths=0)


def _as_points(reconstruction) -> tuple[np.ndarray, np.ndarray | None] | None:
    """(points, normals or None) of a reconstruction drawn as points, None for a mesh with faces."""
    if isinstance(reconstruction, SurfacePoints):
        return np.asarray(reconstruction.points), np.asarray(reconstruction.normals)
    if len(getattr(reconstruction, "faces", ())) == 0:  # e.g. a point cloud read back as a mesh
        return np.asarray(reconstruction.vertices), None
    return None


def _metrics_title(method: str, entry: dict | None) -> str:
    if entry is None:
        return _name(method)
    parts = [_name(method), f"CD {entry['cd']:.3g}"]
    fscores = entry.get("fscore") or {}
    if fscores:
        tau = min(fscores, key=float)
        parts.append(f"F@{tau} {fscores[tau]:.2f}")
    if entry.get("normal_consistency") is not None:
        parts.append(f"NC {entry['normal_consistency']:.2f}")
    return "   ".join(parts)


def scene_views(scene, reconstructions: dict, entries: dict, path: Path) -> Path:
    """Writes one scene's figure: a row per method, three views, coloured by distance to the GT.

    Args:
      scene: the test ``Scene`` (its ``surface`` (S, 3) is the ground truth).
      reconstructions: method → ``trimesh.Trimesh``, ``SurfacePoints`` or a failure reason (str).
      entries: method → its per-scene metrics entry (``cd``, ``fscore``,
        ``normal_consistency``); absent for failures. A bare number is read as the CD.
      path: PNG file to write.
    """
    surface = np.asarray(scene.surface, np.float64)
    tree = cKDTree(surface)
    shown_gt = surface
    if len(surface) > MAX_GT_POINTS:
        shown_gt = surface[np.random.default_rng(0).choice(len(surface), MAX_GT_POINTS, replace=False)]
    methods = ordered_methods(reconstructions)
    drawn = {m: _as_points(r) for m, r in reconstructions.items() if not isinstance(r, str)}
    frames = view_frames(surface, [r.vertices if drawn[m] is None else drawn[m][0] for m, r in
                                   reconstructions.items() if m in drawn])
    norm = mcolors.PowerNorm(gamma=0.5, vmin=0.0, vmax=ERROR_MAX)  # colour linear in distance
    cmap = matplotlib.colormaps[ERROR_CMAP]

    width, height = PANEL_SIZE
    gap, left, colourbar = 0.1, 0.1, 1.0
    top, bottom = 0.62, 0.08
    fig_w = left + len(frames) * width + (len(frames) - 1) * gap + colourbar
    fig_h = top + len(methods) * (ROW_TITLE + height) + bottom
    figure = Figure(figsize=(fig_w, fig_h), dpi=DPI)

    def rect(x0, y_from_top, w, h):  # inches from the top-left corner → figure fraction
        return (x0 / fig_w, 1 - (y_from_top + h) / fig_h, w / fig_w, h / fig_h)

    figure.text(left / fig_w, 1 - 0.1 / fig_h, _label(scene.object_id, scene.deform_id),
                ha="left", va="top", fontsize=11, weight="bold")
    figure.text((fig_w - colourbar) / fig_w, 1 - 0.12 / fig_h,
                "colour: squared distance to the nearest GT point x 1e3 (Chamfer x 1e3 units);  "
                "black dots: GT surface points", ha="right", va="top", fontsize=8, color="0.3")
    for column, frame in enumerate(frames):
        header = frame["name"] + (f", y stretched x{frame['stretch']:g}" if frame["stretch"] != 1 else "")
        figure.text((left + column * (width + gap) + width / 2) / fig_w, 1 - (top - 0.05) / fig_h, header,
                    ha="center", va="bottom", fontsize=9, color="0.3")
    for row, method in enumerate(methods):
        y = top + row * (ROW_TITLE + height)
        reconstruction = reconstructions[method]
        entry = entries.get(method)
        if entry is not None and not isinstance(entry, dict):
            entry = {"cd": float(entry)}
        if isinstance(reconstruction, str):
            axis = figure.add_axes(rect(left, y + ROW_TITLE, fig_w - left - colourbar, height))
            axis.text(0.5, 0.5, f"{_name(method)} failed on this scene:\n{reconstruction}", ha="center",
                      va="center", fontsize=9, wrap=True, transform=axis.transAxes)
            axis.set_facecolor("0.95")
            axis.set_xticks([])
            axis.set_yticks([])
            for spine in axis.spines.values():
                spine.set_color("0.8")
            figure.text(left / fig_w, 1 - (y + ROW_TITLE - 0.04) / fig_h, f"{_name(method)}   no reconstruction",
                        ha="left", va="bottom", fontsize=10, weight="bold")
            continue
        figure.text(left / fig_w, 1 - (y + ROW_TITLE - 0.04) / fig_h, _metrics_title(method, entry),
                    ha="left", va="bottom", fontsize=10, weight="bold")
        as_points = drawn[method]
        errors = vertex_errors(as_points[0] if as_points is not None else reconstruction.vertices, tree)
        for column, frame in enumerate(frames):
            axis = figure.add_axes(rect(left + column * (width + gap), y + ROW_TITLE, width, height))
            if as_points is None:
                _draw_mesh(axis, reconstruction, errors, frame, norm, cmap)
            else:
                _draw_points(axis, as_points[0], as_points[1], errors, frame, norm, cmap)
            gt = _project(shown_gt, frame)
            axis.scatter(gt[:, 0], gt[:, 1], **GT_STYLE)
            axis.set_xlim(*frame["xlim"])
            axis.set_ylim(*frame["ylim"])
            axis.set_xticks([])
            axis.set_yticks([])
            for spine in axis.spines.values():
                spine.set_color("0.85")
    bar_x = fig_w - colourbar + 0.15
    bar = figure.add_axes(rect(bar_x, top + ROW_TITLE, 0.13, fig_h - top - ROW_TITLE - bottom))
    colour_bar = figure.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), cax=bar, extend="max")
    colour_bar.set_ticks(ERROR_TICKS)
    colour_bar.ax.tick_params(labelsize=8)
    colour_bar.set_label("squared distance to GT x 1e3 (CD units)", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def cd_bars(scene_keys: Sequence[tuple], metrics: dict, path: Path) -> Path:
    """Writes the per-scene Chamfer x 1e3 of every method as grouped bars (failures marked 'x').

    Rows of at most BARS_PER_ROW scenes share one y scale (log when the values
    span more than LOG_SCALE_SPAN); a failure is a red 'x' at the bottom of its
    method's slot.

    Args:
      scene_keys: (object_id, deform_id) of every test scene, in order.
      metrics: method → its ``metrics.json`` entry (``per_scene``, ``failures``).
      path: PNG file to write.
    """
    methods = ordered_methods(metrics)
    keys = list(scene_keys)
    heights = {}
    for method in methods:
        by_key = {(e["object_id"], e["deform_id"]): e["cd"] for e in metrics[method]["per_scene"]}
        heights[method] = np.array([by_key.get(key, np.nan) for key in keys], dtype=float)
    values = np.concatenate([h[np.isfinite(h)] for h in heights.values()] + [np.zeros(0)])
    positive = values[values > 0]
    log = positive.size > 0 and positive.max() / positive.min() > LOG_SCALE_SPAN
    num_rows = max(1, -(-len(keys) // BARS_PER_ROW))
    per_row = -(-len(keys) // num_rows) if keys else 1
    width_in = max(6.0, min(13.0, 0.26 * per_row + 1.5))
    figure = Figure(figsize=(width_in, 0.6 + 2.3 * num_rows))
    axes = figure.subplots(num_rows, 1, squeeze=False)
    width = 0.8 / max(1, len(methods))
    colours = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    for row, axis in enumerate(axes[:, 0]):
        chunk = slice(row * per_row, min(len(keys), (row + 1) * per_row))
        positions = np.arange(chunk.stop - chunk.start)
        marker = mtransforms.blended_transform_factory(axis.transData, axis.transAxes)
        for index, method in enumerate(methods):
            part = heights[method][chunk]
            offset = (index - (len(methods) - 1) / 2) * width
            failed = ~np.isfinite(part)
            axis.bar(positions[~failed] + offset, part[~failed], width, color=colours[index % len(colours)],
                     label=_name(method))
            axis.plot(positions[failed] + offset, np.full(failed.sum(), 0.04), "x", color="red", markersize=4,
                      markeredgewidth=1.2, transform=marker,
                      label="failed" if failed.any() else None)
        previous = None
        for position, key in zip(positions, keys[chunk]):  # a faint line between objects
            if previous is not None and key[0] != previous:
                axis.axvline(position - 0.5, color="0.85", linewidth=0.8, zorder=0)
            previous = key[0]
        if log:
            axis.set_yscale("log")
            axis.set_ylim(positive.min() / 1.5, positive.max() * 1.5)
            axis.yaxis.set_major_locator(mticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            axis.yaxis.set_major_formatter(mticker.FuncFormatter(lambda value, _: f"{value:g}"))
            axis.yaxis.set_minor_formatter(mticker.NullFormatter())
        elif positive.size:
            axis.set_ylim(0, positive.max() * 1.08)
        axis.set_xlim(-0.6, per_row - 0.4)
        axis.set_xticks(positions, [("o{} nom" if key[1] is None else "o{} d{}").format(*key) for key in keys[chunk]],
                        rotation=90, fontsize=6)
        axis.tick_params(axis="y", labelsize=8)
        axis.set_ylabel("Chamfer x 1e3", fontsize=8)
        axis.grid(axis="y", color="0.92", linewidth=0.6)
        axis.set_axisbelow(True)
    handles = {}
    for axis in axes[:, 0]:  # one entry per method, then 'failed' where any scene failed
        for handle, label in zip(*axis.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    labels = [_name(m) for m in methods if _name(m) in handles] + (["failed"] if "failed" in handles else [])
    axes[0, 0].legend([handles[label] for label in labels], labels, fontsize=7, ncol=len(labels),
                      loc="lower left", bbox_to_anchor=(0, 1.0), frameon=False)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def _ranking(metrics: dict) -> list[dict]:
    """The per-scene entries that rank the scenes: SSD's, else the first method's with any."""
    candidates = [RANKING_METHOD] + [m for m in ordered_methods(metrics) if m != RANKING_METHOD]
    for method in candidates:
        if method in metrics and metrics[method]["per_scene"]:
            return metrics[method]["per_scene"]
    return []


def pick_figure_scenes(scene_keys: Sequence[tuple], metrics: dict, count: int) -> list[tuple]:
    """``count`` scenes spread evenly over SSD's CD ranking: best, median and worst for 3.

    Ranked by the first method with scored scenes when SSD has none; in the
    given order when no method has any.
    """
    if count <= 0 or not scene_keys:
        return []
    ranked = [(e["object_id"], e["deform_id"]) for e in sorted(_ranking(metrics), key=lambda e: e["cd"])]
    ranked = ranked or list(scene_keys)
    chosen = np.unique(np.linspace(0, len(ranked) - 1, min(count, len(ranked))).round().astype(int))
    return [ranked[i] for i in chosen]


def write_run_figures(figure_dir: Path, scenes: Sequence, meshes: dict, metrics: dict,
                      count: int) -> list[Path]:
    """A run's figures: the per-scene CD bars and ``count`` scenes from three views.

    Args:
      figure_dir: where the PNGs go.
      scenes: the test scenes, in order.
      meshes: method → {scene key → trimesh.Trimesh or SurfacePoints} (successful scenes).
      metrics: method → its ``metrics.json`` entry.
      count: how many scenes get a three-view figure.
    """
    keys = [scene.key for scene in scenes]
    paths = [cd_bars(keys, metrics, figure_dir / "cd_per_scene.png")]
    by_key = {scene.key: scene for scene in scenes}
    for key in pick_figure_scenes(keys, metrics, count):
        shown, entries = {}, {}
        for method in ordered_methods(metrics):
            entry = metrics[method]
            scored = next((e for e in entry["per_scene"] if (e["object_id"], e["deform_id"]) == key), None)
            if scored is not None and key in meshes.get(method, {}):
                shown[method], entries[method] = meshes[method][key], scored
            else:
                shown[method] = next((f["reason"] for f in entry.get("failures", [])
                                      if (f["object_id"], f["deform_id"]) == key), "no reconstruction recorded")
        stem = "obj{}_nominal".format(key[0]) if key[1] is None else f"obj{key[0]}_def{key[1]}"
        paths.append(scene_views(by_key[key], shown, entries, figure_dir / f"views_{stem}.png"))
    return paths
