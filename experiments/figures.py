"""Figures of a run (matplotlib, Agg): GT points against reconstructions, and per-scene CD bars.

``scene_views`` is the paper's Fig. 5 layout: the ground-truth point cloud in
the top row, one row per method's reconstructed mesh below, three viewing
angles as columns. ``cd_bars`` draws every test scene's Chamfer x 1e3 per
method (log scale when the values span orders of magnitude).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from experiments.paper_numbers import METHOD_NAMES  # noqa: E402

VIEWS = ((20.0, -60.0), (20.0, 30.0), (80.0, 0.0))  # (elevation, azimuth) in degrees
MAX_GT_POINTS = 4000  # GT points drawn per panel
LOG_SCALE_SPAN = 30.0  # log y axis when max/min of the bars exceeds this


def _label(object_id: int, deform_id: int | None) -> str:
    return f"object {object_id}, " + ("nominal" if deform_id is None else f"deform {deform_id}")


def _set_view(axis, bounds: np.ndarray, view: tuple[float, float]) -> None:
    centre, half = bounds.mean(axis=0), (bounds[1] - bounds[0]).max() / 2 + 1e-6
    axis.set_xlim(centre[0] - half, centre[0] + half)
    axis.set_ylim(centre[1] - half, centre[1] + half)
    axis.set_zlim(centre[2] - half, centre[2] + half)
    axis.set_box_aspect((1, 1, 1))
    axis.view_init(elev=view[0], azim=view[1])
    axis.set_axis_off()


def _shaded_faces(mesh) -> Poly3DCollection:
    """Every face of ``mesh``, lit by a fixed light so the shape reads in 3-D."""
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    brightness = 0.35 + 0.6 * np.abs(mesh.face_normals @ light)
    colours = np.clip(brightness[:, None] * np.array([0.45, 0.6, 0.9]), 0.0, 1.0)
    return Poly3DCollection(mesh.vertices[mesh.faces], facecolors=colours, edgecolor="none",
                            linewidths=0)


def scene_views(scene, meshes: dict, cds: dict, path: Path) -> Path:
    """Writes one scene's figure: GT points, then each method's mesh (or its failure), 3 views.

    Args:
      scene: the test ``Scene`` (its ``surface`` (S, 3) is drawn).
      meshes: method → ``trimesh.Trimesh`` or a failure reason (str).
      cds: method → Chamfer x 1e3 of that mesh (absent for failures).
      path: PNG file to write.
    """
    rng = np.random.default_rng(0)
    surface = scene.surface
    if len(surface) > MAX_GT_POINTS:
        surface = surface[rng.choice(len(surface), MAX_GT_POINTS, replace=False)]
    clouds = [scene.surface] + [m.vertices for m in meshes.values() if not isinstance(m, str)]
    bounds = np.stack([np.min([c.min(axis=0) for c in clouds], axis=0),
                       np.max([c.max(axis=0) for c in clouds], axis=0)])
    rows = ["gt"] + list(meshes)
    figure = plt.figure(figsize=(3.2 * len(VIEWS), 3.0 * len(rows)))
    for row, name in enumerate(rows):
        for column, view in enumerate(VIEWS):
            axis = figure.add_subplot(len(rows), len(VIEWS), row * len(VIEWS) + column + 1,
                                      projection="3d")
            if name == "gt":
                axis.scatter(*surface.T, s=1.0, c=surface[:, 1], cmap="viridis", linewidths=0)
                title = "ground truth points"
            elif isinstance(meshes[name], str):
                axis.text2D(0.5, 0.5, f"failed:\n{meshes[name]}", ha="center", va="center",
                            transform=axis.transAxes, fontsize=7, wrap=True)
                title = f"{METHOD_NAMES[name]}: no mesh"
            else:
                axis.add_collection3d(_shaded_faces(meshes[name]))
                title = f"{METHOD_NAMES[name]}: CD {cds[name]:.4g}"
            _set_view(axis, bounds, view)
            if column == 0:
                axis.set_title(title, fontsize=8)
    figure.suptitle(_label(scene.object_id, scene.deform_id), fontsize=10)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def cd_bars(scene_keys: Sequence[tuple], metrics: dict, path: Path) -> Path:
    """Writes the per-scene Chamfer x 1e3 of every method as grouped bars (failures marked 'x').

    Args:
      scene_keys: (object_id, deform_id) of every test scene, in order.
      metrics: method → its ``metrics.json`` entry (``per_scene``, ``failures``).
      path: PNG file to write.
    """
    methods = list(metrics)
    positions = np.arange(len(scene_keys))
    width = 0.8 / max(1, len(methods))
    figure, axis = plt.subplots(figsize=(max(6.0, 0.22 * len(scene_keys) + 2), 3.2))
    values = []
    for index, method in enumerate(methods):
        by_key = {(e["object_id"], e["deform_id"]): e["cd"] for e in metrics[method]["per_scene"]}
        heights = np.array([by_key.get(key, np.nan) for key in scene_keys], dtype=float)
        offset = (index - (len(methods) - 1) / 2) * width
        axis.bar(positions + offset, np.nan_to_num(heights), width, label=METHOD_NAMES[method])
        failed = np.isnan(heights)
        axis.plot(positions[failed] + offset, np.zeros(failed.sum()), "rx", markersize=5)
        values.extend(heights[~failed].tolist())
    positive = [v for v in values if v > 0]
    if positive and max(positive) / min(positive) > LOG_SCALE_SPAN:
        axis.set_yscale("log")
    axis.set_xticks(positions, [_label(*key).replace("object ", "o").replace(", deform ", " d")
                                for key in scene_keys], rotation=90, fontsize=6)
    axis.set_ylabel("Chamfer x 1e3")
    axis.legend(fontsize=7)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def pick_figure_scenes(scene_keys: Sequence[tuple], metrics: dict, count: int) -> list[tuple]:
    """``count`` scenes spread over the first method's CD ranking (best, median, worst...)."""
    if count <= 0 or not scene_keys:
        return []
    ranked = []
    for entry in metrics.values():
        ranked = [(e["object_id"], e["deform_id"]) for e in sorted(entry["per_scene"],
                                                                   key=lambda e: e["cd"])]
        if ranked:
            break
    ranked = ranked or list(scene_keys)
    chosen = np.unique(np.linspace(0, len(ranked) - 1, min(count, len(ranked))).round().astype(int))
    return [ranked[i] for i in chosen]


def write_run_figures(figure_dir: Path, scenes: Sequence, meshes: dict, metrics: dict,
                      count: int) -> list[Path]:
    """A run's figures: the per-scene CD bars and ``count`` scenes from three angles.

    Args:
      figure_dir: where the PNGs go.
      scenes: the test scenes, in order.
      meshes: method → {scene key → trimesh.Trimesh} (successful scenes).
      metrics: method → its ``metrics.json`` entry.
      count: how many scenes get a three-angle figure.
    """
    keys = [scene.key for scene in scenes]
    paths = [cd_bars(keys, metrics, figure_dir / "cd_per_scene.png")]
    by_key = {scene.key: scene for scene in scenes}
    for key in pick_figure_scenes(keys, metrics, count):
        shown, cds = {}, {}
        for method, entry in metrics.items():
            if key in meshes[method]:
                shown[method] = meshes[method][key]
                cds[method] = next(e["cd"] for e in entry["per_scene"]
                                   if (e["object_id"], e["deform_id"]) == key)
            else:
                shown[method] = next(f["reason"] for f in entry["failures"]
                                     if (f["object_id"], f["deform_id"]) == key)
        stem = "obj{}_nominal".format(key[0]) if key[1] is None else f"obj{key[0]}_def{key[1]}"
        paths.append(scene_views(by_key[key], shown, cds, figure_dir / f"views_{stem}.png"))
    return paths
