"""Where a trained run's surface is wrong: Chamfer split into accuracy and completeness, per object
and per region, with figures of where the template's vertices land.

    python -m experiments.diagnose --run DIR [--scenes test|train|all] [--data PATH] [--split NAME]
                                   [--option k=v ...] [--points N] [--bounds 0.45,0.65]
                                   [--out DIR] [--quiet]

``--run`` is a trained run folder: a harness run (``results/<experiment>/<name>/runs/<method>``,
whose data, split, options and sample count are read from the ``metrics.json`` two folders up,
the first three replaced by the run's ``cli.json`` where it has one) or a
``python -m ssd_jax train`` run (its ``cli.json``). ``--data``, ``--split`` and ``--option``
override what the run records, and are needed where it records nothing. The method is the
record's, else the run folder's name. Default ``--out``: ``DIR/diagnosis``.

What is measured, per scene (every number in Chamfer x 1e3 units unless it is a distance):

* the reconstruction is sampled as the tables' metric samples it
  (``ssd_jax.scoring.sample_reconstruction``: ``--points`` points, default the harness's
  ``eval.num_points``, seed ``scoring.EVAL_SEED``), and the exact nearest distances both ways
  are taken (``ssd_jax.chamfer.nearest_distances_kdtree``);
* ``accuracy``: mean squared distance mesh samples -> GT surface x 1e3;
  ``completeness``: GT surface -> mesh samples x 1e3; ``cd`` = their mean (the tables' CD);
  ``completeness_surface``: GT surface -> the mesh's triangles themselves x 1e3 (libigl), the
  completeness without the samples' spacing;
* ``gt_to_mesh`` and ``mesh_to_gt``: the 50th, 90th and 99th percentiles of those distances
  (unsquared, normalised units); ``recall`` and ``precision``: the shares within
  ``scoring.FSCORE_TAUS[0]``;
* per region, the same numbers over the GT points and the mesh samples that lie in it;
* ``sampling_floor``: the same numbers for ``--points`` of the GT's own points against the
  rest: what a perfect mesh scores, the samples' spacing alone (its accuracy a little high);
* for SSD, the same numbers for the template projected onto the GT (``projected_template``:
  every template vertex moved to its nearest GT surface point, the faces kept): the error SSD's
  design leaves with an exact closest-point field OD, up to the GT cloud's spacing;
* for meshes, the vertices: per region their count, the mesh's area there (faces by centroid),
  their mean edge length (edges by midpoint), and the share of the GT's area there (GT surface
  points are drawn uniformly by area, so the share of GT points is the share of area).
  ``density_ratio`` = vertex share / GT area share: 1 where the vertices are spread over the
  true surface evenly, below 1 where they are sparser than that. For SSD, the share of each
  region's vertices that come from the template's caps, and the template's extent against
  every object's nominal shape (the share of its surface outside the template cylinder).

Regions. Each object's regions come from its nominal shape (its ``surface`` cloud): its long
axis is the axis of the largest extent, and every point gets its position along that axis as a
fraction t of the nominal extent, t = (x_axis - low) / (high - low), 0 at the low end and 1 at
the high end (the simulator's frame: the handle's grasped end at the low end, the tip at the
high end). Regions by t, with ``--bounds a,b`` (default REGION_BOUNDS = 0.45, 0.65, where the
simulator's utensils leave the handle and start the blade or bowl): handle t < a, neck
a <= t < b, tip t >= b; points beyond the nominal extent (a deformed or stray point) belong to
the end region they lie past. A mesh sample and a vertex belong to the region of their own
position, a GT point to its own.

Aggregates (a set, an object, a region) pool the points of their scenes: each mean is the sum
of squared distances over the sum of point counts, so regions recombine to the whole exactly
when weighted by their point counts; with one GT cloud size and one sample count per scene the
pooled means are the means over scenes, as the tables take them.

Writes, in ``--out``: ``diagnosis.json`` (strict JSON; the run named relative to the working
directory, or by its folder's name outside it; the figures by name; the data as
``sim.portable_data_path`` names it), ``diagnosis.md`` (the tables) and
per scene set ``landing_<set>.png`` (per object its worst scene: GT points coloured by their
distance to the mesh, the rendered vertices overlaid, and for SSD where each template height
lands along the object) and ``density_<set>.png`` (per object, along its length: the GT's area
share against the vertices' share, and the accuracy and completeness there).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np

from experiments import cli, common
from ssd_jax import methods, provenance, scoring, sim
from ssd_jax.chamfer import nearest_distances_kdtree
from ssd_jax.data import Dataset, Scene
from ssd_jax.io import markdown_table, read_json, write_json, write_text
from ssd_jax.methods import ReconstructionFailure, SurfacePoints

REGION_NAMES = ("handle", "neck", "tip")
REGION_BOUNDS = (0.45, 0.65)  # fractions of the nominal length where neck and tip start
PERCENTILES = (50, 90, 99)
SCENE_SETS = ("test", "train")
JSON_FILE = "diagnosis.json"
TABLE_FILE = "diagnosis.md"
CLI_FILE = "cli.json"  # what ``python -m ssd_jax train`` records in a run
PROFILE_BINS = 20  # bins along an object's length in the density figure
DISTANCE_MAX = 0.03  # colour range top of the landing figure: GT -> mesh distance, normalised units
MAX_GT_DRAWN = 8000  # GT points drawn per landing panel
DEFAULT_OUT = "diagnosis"  # inside the run folder


# ---------------------------------------------------------------- regions


@dataclasses.dataclass(frozen=True)
class RegionFrame:
    """One object's regions: its long axis and nominal extent along it, and the bounds in t."""

    axis: int
    low: float
    high: float
    bounds: tuple[float, ...] = REGION_BOUNDS

    def position(self, points: np.ndarray) -> np.ndarray:
        """(N,) t of (N, 3) points: their place along the nominal extent, 0 low end, 1 high end."""
        return (np.asarray(points, np.float64)[:, self.axis] - self.low) / (self.high - self.low)

    def label(self, t: np.ndarray) -> np.ndarray:
        """(N,) region index (0 handle, 1 neck, 2 tip) of positions t."""
        return np.searchsorted(np.asarray(self.bounds), t, side="right")


def region_frame(nominal_surface: np.ndarray, bounds: Sequence[float] = REGION_BOUNDS) -> RegionFrame:
    """The regions of an object from its nominal surface cloud (module docstring, "Regions")."""
    points = np.asarray(nominal_surface, np.float64)
    low, high = points.min(axis=0), points.max(axis=0)
    axis = int(np.argmax(high - low))
    return RegionFrame(axis, float(low[axis]), float(high[axis]), tuple(float(b) for b in bounds))


def parse_bounds(text: str) -> tuple[float, float]:
    """An argparse type: ``a,b`` with 0 < a < b < 1."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--bounds {text!r}: expected two numbers a,b") from None
    if len(values) != 2 or not 0 < values[0] < values[1] < 1:
        raise argparse.ArgumentTypeError(f"--bounds {text!r}: expected a,b with 0 < a < b < 1")
    return values


def object_frames(dataset: Dataset, bounds: Sequence[float]) -> dict[int, RegionFrame]:
    """Every object's regions, from its nominal scene (its first scene where it has none)."""
    frames = {}
    for object_id in dataset.object_ids:
        scenes = [s for s in dataset if s.object_id == object_id]
        source = next((s for s in scenes if s.is_nominal), scenes[0])
        frames[object_id] = region_frame(source.surface, bounds)
    return frames


# ---------------------------------------------------------------- one scene's measurements


@dataclasses.dataclass
class MeshParts:
    """A mesh's vertices, faces and edges with their positions t along the object."""

    vertices: np.ndarray  # (V, 3)
    vertex_t: np.ndarray  # (V,)
    face_t: np.ndarray  # (F,) of the face centroids
    face_area: np.ndarray  # (F,)
    edge_t: np.ndarray  # (E,) of the unique edges' midpoints
    edge_length: np.ndarray  # (E,)
    from_cap: np.ndarray | None  # (V,) bool, SSD: the vertex comes from a template cap


@dataclasses.dataclass
class SceneMeasure:
    """The distances of one reconstructed scene and where each point lies (module docstring)."""

    key: tuple[int, int | None]
    frame: RegionFrame
    samples: np.ndarray  # (N, 3) points drawn from the reconstruction
    forward: np.ndarray  # (N,) sample -> GT distance
    backward: np.ndarray  # (S,) GT point -> nearest sample distance
    surface_sq: np.ndarray | None  # (S,) squared GT point -> mesh triangles distance (meshes only)
    gt: np.ndarray  # (S, 3) the GT surface cloud
    mesh: MeshParts | None  # None for SurfacePoints

    @property
    def sample_t(self) -> np.ndarray:
        return self.frame.position(self.samples)

    @property
    def gt_t(self) -> np.ndarray:
        return self.frame.position(self.gt)


def template_caps(template_vertices: np.ndarray, radius: float, height: float) -> np.ndarray:
    """(V,) bool: the template's cap vertices (on a cap plane, inside the rim ring)."""
    v = np.asarray(template_vertices, np.float64)
    on_plane = np.isclose(np.abs(v[:, 2]), height / 2, atol=1e-5)
    return on_plane & (np.hypot(v[:, 0], v[:, 1]) < radius * (1 - 1e-4))


def mesh_parts(mesh, frame: RegionFrame, from_cap: np.ndarray | None) -> MeshParts:
    """The vertices, faces and edges of a trimesh mesh, placed along the object."""
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces)
    edges = np.asarray(mesh.edges_unique)
    if from_cap is not None and len(from_cap) != len(vertices):
        from_cap = None  # not the template's vertices
    return MeshParts(
        vertices=vertices,
        vertex_t=frame.position(vertices),
        face_t=frame.position(vertices[faces].mean(axis=1)),
        face_area=np.asarray(mesh.area_faces, np.float64),
        edge_t=frame.position(vertices[edges].mean(axis=1)),
        edge_length=np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1),
        from_cap=from_cap,
    )


def surface_squared_distances(points: np.ndarray, mesh) -> np.ndarray:
    """(S,) squared distance from each point to the mesh's triangles (libigl's AABB tree)."""
    import igl

    squared, _, _ = igl.point_mesh_squared_distance(
        np.asarray(points, np.float64), np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    return np.asarray(squared, np.float64)


def measure_scene(reconstruction, scene: Scene, frame: RegionFrame, num_points: int, seed: int,
                  from_cap: np.ndarray | None = None) -> SceneMeasure:
    """The measurements of one reconstruction (ValueError where it cannot be sampled)."""
    samples, _ = scoring.sample_reconstruction(reconstruction, num_points, seed)
    forward, backward = nearest_distances_kdtree(samples, scene.surface)
    is_mesh = not isinstance(reconstruction, SurfacePoints) and len(getattr(reconstruction, "faces", ())) > 0
    return SceneMeasure(
        key=scene.key, frame=frame, samples=np.asarray(samples, np.float64), forward=forward,
        backward=backward, surface_sq=surface_squared_distances(scene.surface, reconstruction) if is_mesh else None,
        gt=np.asarray(scene.surface, np.float64),
        mesh=mesh_parts(reconstruction, frame, from_cap) if is_mesh else None,
    )


# ---------------------------------------------------------------- statistics


def _mean_x1e3(squared: np.ndarray) -> float | None:
    return None if squared.size == 0 else 1e3 * float(np.mean(squared))


def _percentiles(distances: np.ndarray) -> dict | None:
    if distances.size == 0:
        return None
    return {f"p{p}": float(v) for p, v in zip(PERCENTILES, np.percentile(distances, PERCENTILES))}


def chamfer_split(forward: np.ndarray, backward: np.ndarray, surface_sq: np.ndarray | None = None,
                  tau: float = scoring.FSCORE_TAUS[0]) -> dict:
    """Accuracy, completeness and their spread from pooled distances (module docstring).

    Args:
      forward: (N,) distances mesh sample -> GT.
      backward: (S,) distances GT point -> mesh samples.
      surface_sq: (S,) squared distances GT point -> mesh triangles, or None.
      tau: the threshold of ``recall`` and ``precision``.

    Returns:
      accuracy, completeness, cd (None where a side has no point), completeness_surface,
      gt_to_mesh / mesh_to_gt percentiles, recall, precision, num_samples, num_gt.
    """
    forward, backward = np.asarray(forward, np.float64), np.asarray(backward, np.float64)
    accuracy, completeness = _mean_x1e3(forward**2), _mean_x1e3(backward**2)
    both = accuracy is not None and completeness is not None
    return {
        "cd": 0.5 * (accuracy + completeness) if both else None,
        "accuracy": accuracy,
        "completeness": completeness,
        "completeness_surface": None if surface_sq is None else _mean_x1e3(np.asarray(surface_sq)),
        "gt_to_mesh": _percentiles(backward),
        "mesh_to_gt": _percentiles(forward),
        "recall": None if backward.size == 0 else float(np.mean(backward < tau)),
        "precision": None if forward.size == 0 else float(np.mean(forward < tau)),
        "num_samples": int(forward.size),
        "num_gt": int(backward.size),
    }


def _pooled(measures: Sequence[SceneMeasure], pick) -> np.ndarray:
    parts = [pick(m) for m in measures]
    return np.concatenate(parts) if parts else np.zeros(0)


def vertex_regions(measures: Sequence[SceneMeasure]) -> dict | None:
    """Per region, pooled over scenes: vertex, area and GT shares, density ratio, edge length, caps.

    None when a scene has no mesh (``SurfacePoints``).
    """
    if not measures or any(m.mesh is None for m in measures):
        return None
    vertex_label = _pooled(measures, lambda m: m.frame.label(m.mesh.vertex_t))
    face_label = _pooled(measures, lambda m: m.frame.label(m.mesh.face_t))
    edge_label = _pooled(measures, lambda m: m.frame.label(m.mesh.edge_t))
    gt_label = _pooled(measures, lambda m: m.frame.label(m.gt_t))
    area = _pooled(measures, lambda m: m.mesh.face_area)
    length = _pooled(measures, lambda m: m.mesh.edge_length)
    caps = None if any(m.mesh.from_cap is None for m in measures) else _pooled(measures, lambda m: m.mesh.from_cap)
    regions = {}
    for index, name in enumerate(REGION_NAMES):
        in_vertices, in_faces, in_edges = vertex_label == index, face_label == index, edge_label == index
        vertex_share = float(np.mean(in_vertices))
        gt_share = float(np.mean(gt_label == index))
        region_area = float(area[in_faces].sum())
        regions[name] = {
            "vertices": int(in_vertices.sum()),
            "vertex_share": vertex_share,
            "gt_area_share": gt_share,
            "mesh_area_share": region_area / float(area.sum()),
            "density_ratio": vertex_share / gt_share if gt_share > 0 else None,
            "vertices_per_area": int(in_vertices.sum()) / region_area if region_area > 0 else None,
            "mean_edge_length": float(length[in_edges].mean()) if in_edges.any() else None,
            "cap_vertex_share": None if caps is None or not in_vertices.any()
            else float(np.mean(caps[in_vertices])),
        }
    return regions


def group_summary(measures: Sequence[SceneMeasure]) -> dict:
    """The whole and per-region ``chamfer_split`` and ``vertex_regions`` of pooled scenes."""
    surfaces = None if any(m.surface_sq is None for m in measures) else _pooled(measures, lambda m: m.surface_sq)
    forward, backward = _pooled(measures, lambda m: m.forward), _pooled(measures, lambda m: m.backward)
    sample_label = _pooled(measures, lambda m: m.frame.label(m.sample_t))
    gt_label = _pooled(measures, lambda m: m.frame.label(m.gt_t))
    regions = {}
    for index, name in enumerate(REGION_NAMES):
        on_gt = gt_label == index
        regions[name] = chamfer_split(forward[sample_label == index], backward[on_gt],
                                      None if surfaces is None else surfaces[on_gt])
    return {"num_scenes": len(measures), "whole": chamfer_split(forward, backward, surfaces),
            "regions": regions, "vertices": vertex_regions(measures)}


def template_coverage(frames: dict[int, RegionFrame], dataset: Dataset, template: Template) -> dict:
    """Per object: its nominal extent and the share of its nominal surface outside its template."""
    coverage = {}
    for object_id in frames:
        scenes = [s for s in dataset if s.object_id == object_id]
        surface = next((s for s in scenes if s.is_nominal), scenes[0]).surface.astype(np.float64)
        if template.kind == "cylinder":
            outside = ((np.hypot(surface[:, 0], surface[:, 1]) > template.radius)
                       | (np.abs(surface[:, 2]) > template.height / 2))
        else:
            outside = ~template.meshes[object_id].contains(surface)
        coverage[str(object_id)] = {
            "low": surface.min(axis=0).tolist(), "high": surface.max(axis=0).tolist(),
            "max_radial": float(np.hypot(surface[:, 0], surface[:, 1]).max()),
            "outside_share": float(np.mean(outside)),
        }
    return coverage


def set_document(measures: Sequence[SceneMeasure], failures: Sequence[dict]) -> dict:
    """One scene set's part of diagnosis.json: the set, each object, each scene, the failures."""
    objects = sorted({m.key[0] for m in measures})
    return {
        "summary": group_summary(measures),
        "objects": {str(o): group_summary([m for m in measures if m.key[0] == o]) for o in objects},
        "scenes": [{"object_id": m.key[0], "deform_id": m.key[1], **group_summary([m])} for m in measures],
        "failures": list(failures),
    }


# ---------------------------------------------------------------- the run and its scenes


@dataclasses.dataclass(frozen=True)
class RunSource:
    """What a run was trained on: method, data, split and options, and the metric's sample count."""

    method: str
    data_path: Path
    split: str
    options: dict
    num_points: int


def harness_record(run_dir: Path) -> dict:
    """What the harness's ``metrics.json`` two folders up (``<out>/runs/<method>``) says of the run:
    method, data, split, options and the metric's sample count; {} where there is none."""
    document = common.harness_document(run_dir.parent.parent / common.METRICS_FILE)
    if document is None or run_dir.parent.name != "runs":
        return {}
    return {"method": run_dir.name, "data": document.get("data"), "split": document.get("split"),
            "options": document.get("options", {}),
            "num_points": (document.get("eval") or {}).get("num_points")}


def run_record(run_dir: Path) -> dict:
    """The run's method, data, split, options and sample count as recorded: the harness's
    ``metrics.json`` (``harness_record``), its fields replaced by the run's ``cli.json`` where
    that has them; {} where neither is there."""
    record = harness_record(run_dir)
    if (run_dir / CLI_FILE).exists():
        cli_record = read_json(run_dir / CLI_FILE)
        if isinstance(cli_record, dict):
            record.update({k: cli_record[k] for k in ("method", "data", "split", "options") if k in cli_record})
    return record


def resolve_source(run_dir: Path, data: Path | None, split: str | None, options: dict | None,
                   num_points: int | None) -> RunSource:
    """The run's ``RunSource``: the options given, else the run's record; ValueError naming what is missing."""
    record = run_record(run_dir)
    method = record.get("method") or run_dir.name
    if method not in methods.REGISTRY:
        raise ValueError(f"{run_dir}: cannot tell its method (no {CLI_FILE} and the folder is not named "
                         f"after one of {', '.join(methods.names())})")
    data_path = data if data is not None else (sim.resolve_data_path(record["data"]) if record.get("data") else None)
    split = split or record.get("split")
    if data_path is None or split is None:
        missing = " and ".join(n for n, v in (("--data", data_path), ("--split", split)) if v is None)
        raise ValueError(f"{run_dir} records no data or split (no {CLI_FILE}, no harness metrics.json two "
                         f"folders up): give {missing}")
    points = num_points or record.get("num_points") or scoring.EVAL_SURFACE_POINTS
    return RunSource(method, Path(data_path), split, dict(record.get("options") or {}) if options is None
                     else dict(options), int(points))


def measure_scenes(module, model, scenes: Sequence[Scene], frames: dict[int, RegionFrame], num_points: int,
                   template: Template | None, progress: bool) -> tuple[list[SceneMeasure], list[dict]]:
    """(measures, failures) of a method's reconstructions of ``scenes`` (``template``: SSD's, whose
    cap vertices are marked)."""
    outputs, _ = common.reconstruct_scenes(module, model, scenes, progress)
    measures, failures = [], []
    for scene, output in zip(scenes, outputs):
        key = {"object_id": scene.object_id, "deform_id": scene.deform_id}
        if isinstance(output, ReconstructionFailure):
            failures.append({**key, "reason": output.reason})
            continue
        try:
            from_cap = None if template is None else template.caps(scene.object_id)
            measures.append(measure_scene(output, scene, frames[scene.object_id], num_points,
                                          scoring.EVAL_SEED, from_cap))
        except ValueError as error:
            failures.append({**key, "reason": str(error)})
    return measures, failures


@dataclasses.dataclass(frozen=True)
class Template:
    """SSD's templates (``ssd_jax.ssd.template``): each object's mesh, the kind and its size."""

    meshes: dict  # object id -> trimesh.Trimesh
    kind: str  # "cylinder" or "envelope"
    radius: float  # the cylinder's (cylinder only)
    height: float  # the cylinder's (cylinder only)
    offset: float  # the envelope's distance from the nominal surface (envelope only)

    def vertices(self, object_id: int) -> np.ndarray:
        return np.asarray(self.meshes[object_id].vertices, np.float64)

    def caps(self, object_id: int) -> np.ndarray | None:
        """(V,) bool: the object's template vertices on a cylinder cap; None for an envelope."""
        if self.kind != "cylinder":
            return None
        return template_caps(self.vertices(object_id), self.radius, self.height)

    def facts(self) -> dict:
        size = ({"radius": self.radius, "height": self.height} if self.kind == "cylinder"
                else {"offset": self.offset})
        return {"kind": self.kind, **size,
                "vertices": {str(o): int(len(m.vertices)) for o, m in sorted(self.meshes.items())}}


def ssd_template(model) -> Template | None:
    """The templates of an SSD model; None for another method."""
    if model.method != "ssd":
        return None
    config = model.config
    return Template(dict(model.extras["templates"]), config.template, float(config.template_radius),
                    float(config.template_height), float(config.template_offset))


def projected_template(template: Template, scene: Scene):
    """The object's template with every vertex moved to its nearest GT surface point: what SSD would
    render with an exact closest-point field (up to the GT cloud's spacing), its faces kept."""
    import trimesh
    from scipy.spatial import cKDTree

    surface = np.asarray(scene.surface, np.float64)
    _, nearest = cKDTree(surface).query(template.vertices(scene.object_id))
    return trimesh.Trimesh(surface[nearest], np.asarray(template.meshes[scene.object_id].faces), process=False)


def sampling_floor(scene: Scene, frame: RegionFrame, num_points: int, seed: int) -> SceneMeasure:
    """The metric's floor on a scene: ``num_points`` of its GT points (drawn with ``seed``) as the
    "mesh samples" against the rest as the GT, two independent samplings of the true surface.

    Its completeness is what a perfect mesh would score (the samples' spacing); its accuracy is a
    little above a perfect mesh's (the rest holds fewer points than the whole cloud).
    """
    surface = np.asarray(scene.surface, np.float64)
    count = min(num_points, len(surface) // 2)
    order = np.random.default_rng(seed).permutation(len(surface))
    samples, rest = surface[order[:count]], surface[order[count:]]
    forward, backward = nearest_distances_kdtree(samples, rest)
    return SceneMeasure(key=scene.key, frame=frame, samples=samples, forward=forward, backward=backward,
                        surface_sq=None, gt=rest, mesh=None)


def projection_document(template: Template, scenes: Sequence[Scene], frames: dict[int, RegionFrame],
                        num_points: int) -> tuple[dict, list[SceneMeasure]]:
    """The set's and each object's ``group_summary`` of ``projected_template`` (the floor of the
    template's design: SSD's error with OD exact), and its measures."""
    measures = [measure_scene(projected_template(template, scene), scene, frames[scene.object_id], num_points,
                              scoring.EVAL_SEED, template.caps(scene.object_id)) for scene in scenes]
    objects = sorted({m.key[0] for m in measures})
    return {"summary": group_summary(measures),
            "objects": {str(o): group_summary([m for m in measures if m.key[0] == o]) for o in objects}}, measures


# ---------------------------------------------------------------- figures


def _object_label(dataset: Dataset, object_id: int) -> str:
    names = dataset.object_names
    return f"object {object_id}" + (f" ({names[object_id]})" if object_id < len(names) else "")


def worst_per_object(measures: Sequence[SceneMeasure]) -> list[SceneMeasure]:
    """Per object (in id order) its scene of the largest CD."""
    worst = {}
    for m in measures:
        cd = float(np.mean(m.forward**2) + np.mean(m.backward**2))
        if m.key[0] not in worst or cd > worst[m.key[0]][0]:
            worst[m.key[0]] = (cd, m)
    return [worst[k][1] for k in sorted(worst)]


def _project(points: np.ndarray, frame: dict) -> np.ndarray:
    """(N, 2) panel coordinates of world points in one of ``figures.view_frames``'s frames."""
    projected = np.asarray(points, np.float64) @ frame["basis"][:2].T
    projected[:, 1] *= frame["stretch"]
    return projected


def landing_figure(measures: Sequence[SceneMeasure], dataset: Dataset, template: Template | None,
                   path: Path) -> Path:
    """Per object its worst scene: front and side views of the GT points coloured by their distance
    to the mesh samples, the rendered vertices (or samples) overlaid as dots; for SSD a third
    panel, each template vertex's height z against the t it lands at (region bounds dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments import figures

    shown = worst_per_object(measures)
    columns = 2 + (template is not None)
    figure, axes = plt.subplots(len(shown), columns, figsize=(4.2 * columns, 1.75 * len(shown) + 1.0),
                                squeeze=False, layout="constrained",
                                gridspec_kw={"width_ratios": [4, 4, 2.6][:columns]})
    cmap = matplotlib.colormaps["viridis"]
    norm = matplotlib.colors.Normalize(0.0, DISTANCE_MAX)
    rng = np.random.default_rng(0)
    for row, m in enumerate(shown):
        dots = m.mesh.vertices if m.mesh is not None else m.samples
        frames = figures.view_frames(m.gt, [dots])[:2]
        drawn = rng.choice(len(m.gt), min(MAX_GT_DRAWN, len(m.gt)), replace=False)
        order = drawn[np.argsort(m.backward[drawn])]  # far points drawn last, on top
        cd = 0.5e3 * (np.mean(m.forward**2) + np.mean(m.backward**2))
        for column, frame in enumerate(frames):
            axis = axes[row, column]
            gt = _project(m.gt[order], frame)
            axis.scatter(gt[:, 0], gt[:, 1], s=1.0, c=cmap(norm(m.backward[order])), linewidths=0)
            ink = _project(dots, frame)
            axis.scatter(ink[:, 0], ink[:, 1], s=0.15, c="crimson", alpha=0.5, linewidths=0)
            axis.set_xlim(*frame["xlim"])
            axis.set_ylim(*frame["ylim"])
            axis.set_xticks([])
            axis.set_yticks([])
            stretch = f", y x{frame['stretch']:g}" if frame["stretch"] != 1 else ""
            label = "" if m.key[1] is None else f" deform {m.key[1]}"
            axis.set_title(f"{_object_label(dataset, m.key[0])}{label}: {frame['name']}{stretch}"
                           + (f"   CD {cd:.3g}" if column == 0 else ""), fontsize=8, loc="left")
        heights = None if template is None else template.vertices(m.key[0])[:, 2]
        if heights is not None and m.mesh is not None and len(heights) == len(m.mesh.vertices):
            axis = axes[row, 2]
            axis.scatter(heights, m.mesh.vertex_t, s=0.3, c="0.2", alpha=0.3, linewidths=0)
            for bound in m.frame.bounds:
                axis.axhline(bound, color="tab:blue", linestyle="--", linewidth=0.8)
            axis.set_ylim(-0.1, 1.1)
            axis.set_xlabel("template vertex's z", fontsize=7)
            axis.set_ylabel("landing t", fontsize=7)
            axis.tick_params(labelsize=7)
            axis.set_title("where each template height lands (t: 0 handle end, 1 tip)", fontsize=7, loc="left")
    figure.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes[-1, :2].tolist(),
                    orientation="horizontal", extend="max", fraction=0.12, aspect=50,
                    label="GT point's distance to the nearest mesh sample (normalised units)")
    figure.suptitle("GT points coloured by distance to the mesh; red dots: the rendered vertices", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def length_profile(measures: Sequence[SceneMeasure], bins: int = PROFILE_BINS) -> dict:
    """Along an object's length (bins of t in [0, 1], the ends clipped in), pooled over scenes:
    GT area share, vertex share, accuracy and completeness x 1e3 per bin."""

    def bin_of(t):
        return np.clip((np.asarray(t) * bins).astype(int), 0, bins - 1)

    gt_bin = _pooled(measures, lambda m: bin_of(m.gt_t)).astype(int)
    sample_bin = _pooled(measures, lambda m: bin_of(m.sample_t)).astype(int)
    backward_sq = _pooled(measures, lambda m: m.backward**2)
    forward_sq = _pooled(measures, lambda m: m.forward**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        completeness = 1e3 * np.bincount(gt_bin, backward_sq, bins) / np.bincount(gt_bin, None, bins)
        accuracy = 1e3 * np.bincount(sample_bin, forward_sq, bins) / np.bincount(sample_bin, None, bins)
    profile = {"centres": (np.arange(bins) + 0.5) / bins, "gt_share": np.bincount(gt_bin, None, bins) / len(gt_bin),
               "accuracy": accuracy, "completeness": completeness, "vertex_share": None}
    if all(m.mesh is not None for m in measures):
        vertex_bin = _pooled(measures, lambda m: bin_of(m.mesh.vertex_t)).astype(int)
        profile["vertex_share"] = np.bincount(vertex_bin, None, bins) / len(vertex_bin)
    return profile


def density_figure(measures: Sequence[SceneMeasure], dataset: Dataset, path: Path,
                   projection: Sequence[SceneMeasure] = (), floor: Sequence[SceneMeasure] = ()) -> Path:
    """Per object (columns), along its length: GT area share against vertex share (top), and
    accuracy and completeness x 1e3 (bottom, log scale), pooled over the set's scenes; with
    ``projection`` (``projected_template``'s measures) its completeness and vertex share dotted,
    with ``floor`` (``sampling_floor``'s) its completeness in grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = sorted({m.key[0] for m in measures})
    figure, axes = plt.subplots(2, len(objects), figsize=(2.6 * len(objects) + 0.6, 5.0), squeeze=False,
                                sharex=True, sharey="row")
    for column, object_id in enumerate(objects):
        mine = [m for m in measures if m.key[0] == object_id]
        profile = length_profile(mine)
        top, bottom = axes[0, column], axes[1, column]
        top.plot(profile["centres"], profile["gt_share"], color="black", label="GT area share")
        if profile["vertex_share"] is not None:
            top.plot(profile["centres"], profile["vertex_share"], color="crimson", label="vertex share")
        bottom.plot(profile["centres"], profile["completeness"], color="tab:blue", marker=".",
                    label="completeness (GT -> mesh)")
        bottom.plot(profile["centres"], profile["accuracy"], color="tab:orange", marker=".",
                    label="accuracy (mesh -> GT)")
        perfect = [m for m in floor if m.key[0] == object_id]
        if perfect:
            spacing = length_profile(perfect)
            bottom.plot(spacing["centres"], spacing["completeness"], color="0.55", linestyle="-.",
                        label="completeness, perfect mesh")
        exact_of = [m for m in projection if m.key[0] == object_id]
        if exact_of:
            exact = length_profile(exact_of)
            top.plot(exact["centres"], exact["vertex_share"], color="crimson", linestyle=":",
                     label="vertex share, template projected")
            bottom.plot(exact["centres"], exact["completeness"], color="tab:blue", linestyle=":",
                        label="completeness, template projected")
        bottom.set_yscale("log")
        bottom.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda value, _: f"{value:g}"))
        bottom.yaxis.set_major_locator(matplotlib.ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        bottom.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        for axis in (top, bottom):
            for bound in mine[0].frame.bounds:
                axis.axvline(bound, color="0.6", linestyle="--", linewidth=0.8)
            axis.tick_params(labelsize=7)
            axis.grid(color="0.93", linewidth=0.6)
        top.set_title(f"{_object_label(dataset, object_id)}, {len(mine)} scenes", fontsize=8)
        bottom.set_xlabel("t along the length (0 handle end, 1 tip)", fontsize=7)
    axes[0, 0].set_ylabel(f"share per 1/{PROFILE_BINS} of length", fontsize=7)
    axes[1, 0].set_ylabel("mean squared distance x 1e3", fontsize=7)
    axes[0, 0].legend(fontsize=6, loc="upper left")
    axes[1, 0].legend(fontsize=6, loc="upper left")
    figure.suptitle("Vertex density against the GT's area along each object (dashed: neck and tip start)",
                    fontsize=9)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


# ---------------------------------------------------------------- the markdown tables


def _cell(value, digits: str = ".4g") -> str:
    return "-" if value is None else format(value, digits)


def _split_row(stats: dict) -> list[str]:
    p = stats["gt_to_mesh"] or {}
    return [_cell(stats["cd"]), _cell(stats["accuracy"]), _cell(stats["completeness"]),
            _cell(stats["completeness_surface"]), *(_cell(p.get(f"p{q}"), ".3g") for q in PERCENTILES),
            _cell(stats["recall"], ".3f"), _cell(stats["precision"], ".3f")]


SPLIT_HEADER = ["CD", "accuracy", "completeness", "compl. to surface",
                *(f"GT->mesh p{q}" for q in PERCENTILES), "recall", "precision"]


def _vertex_row(vertices: dict | None, region: str) -> list[str]:
    if vertices is None:
        return ["-"] * 5
    v = vertices[region]
    return [_cell(v["gt_area_share"], ".3f"), _cell(v["vertex_share"], ".3f"), _cell(v["density_ratio"], ".2f"),
            _cell(v["mean_edge_length"], ".3g"), _cell(v["cap_vertex_share"], ".2f")]


VERTEX_HEADER = ["GT area share", "vertex share", "density ratio", "mean edge", "from caps"]


def set_markdown(name: str, part: dict, dataset: Dataset) -> str:
    """The tables of one scene set."""
    summary = part["summary"]
    lines = [f"## {name} scenes ({summary['num_scenes']}, {len(part['failures'])} failed)\n",
             "### Per object\n",
             markdown_table(["object", "scenes", *SPLIT_HEADER],
                            [[_object_label(dataset, int(o)), s["num_scenes"], *_split_row(s["whole"])]
                             for o, s in part["objects"].items()]
                            + [["all", summary["num_scenes"], *_split_row(summary["whole"])]]),
             "\n### Per region, all objects\n",
             markdown_table(["region", *SPLIT_HEADER, *VERTEX_HEADER],
                            [[r, *_split_row(summary["regions"][r]), *_vertex_row(summary["vertices"], r)]
                             for r in REGION_NAMES]),
             "\n### Per object and region\n",
             markdown_table(["object", "region", "accuracy", "completeness", "GT->mesh p99", *VERTEX_HEADER[:3]],
                            [[_object_label(dataset, int(o)), r, _cell(s["regions"][r]["accuracy"]),
                              _cell(s["regions"][r]["completeness"]),
                              _cell((s["regions"][r]["gt_to_mesh"] or {}).get("p99"), ".3g"),
                              *_vertex_row(s["vertices"], r)[:3]]
                             for o, s in part["objects"].items() for r in REGION_NAMES])]
    floor = part.get("sampling_floor")
    if floor:
        lines += ["\n### Sampling floor (the GT's own points against the rest: a perfect mesh)\n",
                  markdown_table(["region", *SPLIT_HEADER],
                                 [[r, *_split_row(floor["summary"]["regions"][r])] for r in REGION_NAMES]
                                 + [["all", *_split_row(floor["summary"]["whole"])]])]
    if part.get("template_projection"):
        lines.append(projection_markdown(part["template_projection"], dataset))
    return "".join(lines)


def projection_markdown(projection: dict, dataset: Dataset) -> str:
    """The tables of the template projected onto the GT (``projected_template``): per object, per region."""
    summary = projection["summary"]
    return "".join([
        "\n### The template projected onto the GT (each vertex at its nearest GT point: OD exact)\n",
        markdown_table(["object", *SPLIT_HEADER],
                       [[_object_label(dataset, int(o)), *_split_row(s["whole"])]
                        for o, s in projection["objects"].items()] + [["all", *_split_row(summary["whole"])]]),
        "\n",
        markdown_table(["region", *SPLIT_HEADER, *VERTEX_HEADER],
                       [[r, *_split_row(summary["regions"][r]), *_vertex_row(summary["vertices"], r)]
                        for r in REGION_NAMES])])


def render_markdown(document: dict, dataset: Dataset) -> str:
    """diagnosis.md: what was diagnosed, then each scene set's tables and the template's coverage."""
    regions = document["regions"]
    lines = [f"# Surface diagnosis: {document['method']} on split {document['split']}\n\n",
             f"Run `{document['run']}`, data `{document['data']}`, options `{document['options']}`, "
             f"{document['eval']['num_points']} samples per mesh (seed {document['eval']['seed']}). "
             "Accuracy = mesh samples -> GT, completeness = GT -> mesh samples, each a mean squared "
             "distance x 1e3 (CD = their mean); compl. to surface = GT -> the mesh's triangles; "
             "percentiles are distances (normalised units); recall / precision: shares within "
             f"{document['eval']['tau']}. Regions along the long axis as fractions t of the nominal "
             f"length: handle t < {regions['bounds'][0]}, neck to {regions['bounds'][1]}, tip beyond. "
             "Density ratio = vertex share / GT area share.\n\n"]
    for name, part in document["sets"].items():
        lines.append(set_markdown(name, part, dataset) + "\n")
    template = document.get("template")
    if template:
        counts = template["vertices"]
        counts = ", ".join(f"{c}" for c in counts.values()) if isinstance(counts, dict) else str(counts)
        shape = (f"envelope at {template['offset']:g} from each nominal surface" if template.get("kind") == "envelope"
                 else f"cylinder radius {template['radius']:g}, z in +-{template['height'] / 2:g}")
        lines += [f"## Template: {shape}, {counts} vertices\n\n",
                  markdown_table(["object", "nominal x range", "y range", "z range", "largest radial",
                                  "surface outside template"],
                                 [[_object_label(dataset, int(o)), *(f"{c['low'][k]:.3f} .. {c['high'][k]:.3f}"
                                                                     for k in range(3)),
                                   f"{c['max_radial']:.3f}", f"{c['outside_share']:.3f}"]
                                  for o, c in template["objects"].items()])]
    if document["figures"]:
        lines.append("\n" + "".join(f"![{f}]({f})\n" for f in document["figures"]))
    return "".join(lines)


# ---------------------------------------------------------------- the command


def parse_option(text: str) -> tuple[str, object]:
    """An argparse type: a split option ``key=value`` (an integer where it parses as one)."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--option {text!r} is not of the form key=value")
    key, value = text.split("=", 1)
    try:
        return key, int(value)
    except ValueError:
        return key, value


def parser() -> argparse.ArgumentParser:
    """The command's options (module docstring)."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnose",
                                description="split a run's Chamfer into accuracy and completeness, "
                                            "per object and region, with figures")
    p.add_argument("--run", type=Path, required=True, help="a trained run folder")
    p.add_argument("--scenes", choices=(*SCENE_SETS, "all"), default="test",
                   help="the split's test scenes (default), its training scenes, or both")
    p.add_argument("--data", type=Path, default=None, help="dataset (default: the run's record)")
    p.add_argument("--split", default=None, help="split name (default: the run's record)")
    p.add_argument("--option", type=parse_option, action="append", default=None, metavar="KEY=VALUE",
                   help="split option (default: the run's record)")
    p.add_argument("--points", type=common.positive_int, default=None,
                   help="samples per mesh (default: the harness's eval.num_points, else "
                        f"{scoring.EVAL_SURFACE_POINTS})")
    p.add_argument("--bounds", type=parse_bounds, default=REGION_BOUNDS, metavar="A,B",
                   help="where the neck and the tip start, as fractions of the nominal length")
    p.add_argument("--out", type=Path, default=None, help=f"output folder (default: RUN/{DEFAULT_OUT})")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def portable_run(run_dir: Path) -> str:
    """How diagnosis.json names the run: relative to the working directory for a run below it
    (``results/force_gen/highest/runs/ssd``), else by its folder's name only."""
    path, here = Path(run_dir).resolve(), Path.cwd().resolve()
    return path.relative_to(here).as_posix() if path.is_relative_to(here) else path.name


def diagnose(run_dir: Path, source: RunSource, scene_sets: Sequence[str], out_dir: Path,
             bounds: Sequence[float] = REGION_BOUNDS, progress: bool = True) -> dict:
    """Measures the run on each scene set, writes diagnosis.json, diagnosis.md and the figures."""
    dataset = common.load_dataset(source.data_path)
    split = common.make_split(source.split, dataset, **source.options)
    module = methods.get(source.method)
    model = module.load(run_dir)
    frames = object_frames(dataset, bounds)
    template = ssd_template(model)
    sets, figure_paths = {}, []
    for name in scene_sets:
        scenes = list((split.test if name == "test" else split.train).scenes)
        measures, failures = measure_scenes(module, model, scenes, frames, source.num_points, template, progress)
        sets[name] = set_document(measures, failures)
        measured = [s for s in scenes if s.key in {m.key for m in measures}]
        floor = [sampling_floor(s, frames[s.object_id], source.num_points, scoring.EVAL_SEED) for s in measured]
        sets[name]["sampling_floor"] = {"summary": group_summary(floor)}
        projection = []
        if template is not None:
            sets[name]["template_projection"], projection = projection_document(
                template, measured, frames, source.num_points)
        if measures:
            figure_paths.append(landing_figure(measures, dataset, template, out_dir / f"landing_{name}.png"))
            figure_paths.append(density_figure(measures, dataset, out_dir / f"density_{name}.png",
                                               projection, floor))
    document = {
        "about": "accuracy / completeness split of a run's Chamfer distance (experiments.diagnose)",
        "units": "accuracy, completeness, cd: mean squared distance x 1e3; percentiles: distances",
        "method": source.method,
        "run": portable_run(run_dir),
        "data": sim.portable_data_path(source.data_path),
        "split": source.split,
        "options": source.options,
        "eval": {"num_points": source.num_points, "seed": scoring.EVAL_SEED, "tau": scoring.FSCORE_TAUS[0]},
        "regions": {"names": list(REGION_NAMES), "bounds": list(bounds),
                    "axis": {str(o): f.axis for o, f in frames.items()}},
        "template": None if template is None else {
            **template.facts(), "objects": template_coverage(frames, dataset, template)},
        "sets": sets,
        "figures": [path.relative_to(out_dir).as_posix() for path in figure_paths],
        "provenance": provenance.provenance(("experiments.diagnose", methods.REGISTRY[source.method])),
    }
    write_json(document, out_dir / JSON_FILE)
    write_text(render_markdown(document, dataset), out_dir / TABLE_FILE)
    return document


def main(argv: list[str] | None = None) -> dict:
    """Runs the diagnosis; returns the document written."""
    args = parser().parse_args(argv)
    run_dir = Path(args.run)
    if not run_dir.is_dir():
        raise ValueError(f"--run {run_dir}: no such directory")
    source = resolve_source(run_dir, args.data, args.split, None if args.option is None else dict(args.option),
                            args.points)
    scene_sets = SCENE_SETS if args.scenes == "all" else (args.scenes,)
    out_dir = Path(args.out) if args.out is not None else run_dir / DEFAULT_OUT
    document = diagnose(run_dir, source, scene_sets, out_dir, args.bounds, progress=not args.quiet)
    for name, part in document["sets"].items():
        whole = part["summary"]["whole"]
        print(f"{name}: CD x1e3 {_cell(whole['cd'])} = (accuracy {_cell(whole['accuracy'])} + completeness "
              f"{_cell(whole['completeness'])}) / 2 over {part['summary']['num_scenes']} scenes")
    print(f"wrote {out_dir / JSON_FILE}, {TABLE_FILE} and {len(document['figures'])} figures")
    return document


if __name__ == "__main__":
    cli.run(main)
