"""The tables' metrics on reconstructions, and the one schema every report uses.

Per scene, ``score(reconstruction, scene)`` draws EVAL_SURFACE_POINTS points
(seed EVAL_SEED) uniformly by area on the mesh (or, from a ``SurfacePoints``
reconstruction, uniformly among its points) with their normals, and gives

    cd        Chamfer x 1e3 against ``scene.surface`` (``ssd_jax.chamfer``: the
              mean of the two one-way mean squared distances), the paper's metric
    cd_l1     ConvONet's Chamfer-L1 x 1e3 from the same nearest distances: the mean
              of the two one-way mean unsquared distances
    scale     the scene's metres per normalised unit (``Scene.scale``), for ``mm``
    fscore    {tau: F} for tau in FSCORE_TAUS (normalised units): precision = the
              share of samples within tau of the surface cloud, recall = the share
              of surface points within tau of the samples, F = 2PR / (P + R)
    normal_consistency
              the mean of |n_sample . n_gt| over nearest pairs, both ways, against
              the scene's on-surface query points (which carry the GT normals);
              unoriented, so a mesh with flipped faces scores the same

Summaries (``summary``): for a method on a set of scenes, ``cd_mean``,
``cd_std`` (population std over the successful scenes), ``fscore`` (per tau:
mean, std), ``normal_consistency`` (mean, std), ``num_scenes`` and
``num_failures``; None for a mean or std with no successful scene. Failures
(no mesh, a mesh without area, non-finite vertices, any non-finite metric)
are listed with their reason, never dropped, so a summary holds finite
numbers only and is strict JSON.

    nominal_shape_x1e3(dataset)  per deformed scene, the CD of answering with the
                                 object's nominal shape: how hard the data is

Chamfer conventions (``CONVENTIONS``), all from one scene's nearest distances
d_ab (each sample to the surface cloud, normalised units) and d_ba (back):

    paper      1e3 (mean d_ab^2 + mean d_ba^2) / 2 = cd: the SSD paper's (Eq. CDdef)
    pytorch3d  1e3 (mean d_ab^2 + mean d_ba^2) = 2 cd: PyTorch3D's chamfer_distance,
               which VIRDO's code evaluates with
    l1         1e3 (mean d_ab + mean d_ba) / 2 = cd_l1: ConvONet's Chamfer-L1
    mm         (mean D_ab^2 + mean D_ba^2) / 2 in mm^2, D = 1e3 scale d the distance in
               millimetres of the object's true size: cd x 1e3 x scale^2

``scene_chamfer`` gives one per-scene entry in a convention;
``summary_in_convention`` a summary (a method's or a group's). Entries scored
before ``cd_l1`` and ``scale`` were recorded have no ``l1`` or ``mm`` value: the
summary says so (``unavailable``) rather than guessing one; ``pytorch3d`` is
always exact (twice the paper's).
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ssd_jax.chamfer import chamfer_distance_kdtree, chamfer_from_distances, nearest_distances_kdtree
from ssd_jax.data import Dataset, Scene
from ssd_jax.methods import ReconstructionFailure, SurfacePoints

EVAL_SURFACE_POINTS = 10_000  # points drawn from each reconstruction
EVAL_SEED = 0  # seed of that draw
FSCORE_TAUS = (0.01, 0.02)  # F-score thresholds, normalised units
UNITS = "chamfer x 1e3"
STD_NOTE = "population (ddof=0) over successful test scenes"
CONVENTIONS = {  # name -> what its numbers are (the module docstring has the formulas)
    "paper": "Chamfer x 1e3, the SSD paper's: the half-sum of the two mean squared nearest distances, "
             "normalised units",
    "pytorch3d": "Chamfer x 1e3, PyTorch3D's (VIRDO's code): the sum of the two mean squared nearest "
                 "distances, normalised units; twice the paper's",
    "l1": "Chamfer-L1 x 1e3, ConvONet's: the half-sum of the two mean unsquared nearest distances, "
          "normalised units",
    "mm": "Chamfer in mm^2: the paper's half-sum of the two mean squared nearest distances, measured in "
          "millimetres of the object's true size (cd x 1e3 x scale^2)",
}
DEFAULT_CONVENTION = "paper"
CONVENTION_FIELDS = {"paper": "cd", "pytorch3d": "cd", "l1": "cd_l1", "mm": "scale"}  # what each one reads
SCENE_GROUPS = {
    "nominal": lambda entry: entry["deform_id"] is None,
    "deformed": lambda entry: entry["deform_id"] is not None,
}


def tau_key(tau: float) -> str:
    """The JSON key of an F-score threshold: '0.01'."""
    return f"{tau:g}"


def sample_reconstruction(reconstruction, num_points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(num_points, 3) points and (num_points, 3) unit normals drawn from a mesh or SurfacePoints.

    A mesh is sampled uniformly by area (``trimesh.sample.sample_surface``),
    each point with its face's normal; ValueError for a mesh without area or
    with non-finite vertices.
    """
    if isinstance(reconstruction, SurfacePoints):
        points = np.asarray(reconstruction.points, np.float32)
        normals = np.asarray(reconstruction.normals, np.float32)
        if len(points) == 0 or not np.all(np.isfinite(points)):
            raise ValueError("surface points are empty or not finite")
        rows = np.random.default_rng(seed).choice(len(points), num_points, replace=len(points) < num_points)
        return points[rows], normals[rows]
    mesh = reconstruction
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("mesh has non-finite vertices")
    if len(mesh.faces) == 0 or not np.isfinite(mesh.area) or mesh.area <= 0:
        raise ValueError(f"mesh has no surface to sample (faces {len(mesh.faces)}, area {mesh.area})")
    points, faces = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
    return np.asarray(points, np.float32), np.asarray(mesh.face_normals[faces], np.float32)


def fscore(forward: np.ndarray, backward: np.ndarray, tau: float) -> float:
    """F-score at ``tau`` from the nearest distances samples -> GT and GT -> samples."""
    precision = float(np.mean(forward < tau))
    recall = float(np.mean(backward < tau))
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def chamfer_l1_from_distances(forward: np.ndarray, backward: np.ndarray) -> float:
    """ConvONet's Chamfer-L1 (unscaled) from the unsquared nearest distances (n,) and (m,): the
    half-sum of their means."""
    return 0.5 * (float(np.mean(forward)) + float(np.mean(backward)))


def normal_consistency(points: np.ndarray, normals: np.ndarray,
                       gt_points: np.ndarray, gt_normals: np.ndarray) -> float:
    """Mean |n . n_gt| over nearest pairs, both ways (each way's mean, then their mean)."""
    _, to_gt = cKDTree(np.asarray(gt_points, np.float64)).query(np.asarray(points, np.float64))
    _, to_samples = cKDTree(np.asarray(points, np.float64)).query(np.asarray(gt_points, np.float64))
    unit = lambda n: n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)  # noqa: E731
    normals, gt_normals = unit(np.asarray(normals, np.float64)), unit(np.asarray(gt_normals, np.float64))
    forward = np.abs(np.sum(normals * gt_normals[to_gt], axis=1))
    backward = np.abs(np.sum(gt_normals * normals[to_samples], axis=1))
    return 0.5 * (float(forward.mean()) + float(backward.mean()))


def score(reconstruction, scene: Scene, num_points: int = EVAL_SURFACE_POINTS,
          seed: int = EVAL_SEED) -> dict | ReconstructionFailure:
    """The three metrics of one reconstruction (see the module docstring), or why it has none."""
    if isinstance(reconstruction, ReconstructionFailure):
        return reconstruction
    try:
        points, normals = sample_reconstruction(reconstruction, num_points, seed)
    except ValueError as error:
        return ReconstructionFailure(scene.object_id, scene.deform_id, str(error))
    forward, backward = nearest_distances_kdtree(points, scene.surface)
    on = scene.on_surface
    metrics = {
        "cd": 1e3 * chamfer_from_distances(forward, backward),
        "cd_l1": 1e3 * chamfer_l1_from_distances(forward, backward),
        "scale": scene.scale,
        "fscore": {tau_key(tau): fscore(forward, backward, tau) for tau in FSCORE_TAUS},
        "normal_consistency": normal_consistency(points, normals, scene.points[on], scene.normals[on]),
    }
    values = {"Chamfer distance": metrics["cd"], "Chamfer-L1": metrics["cd_l1"],
              "normal consistency": metrics["normal_consistency"],
              **{f"F-score at {tau}": value for tau, value in metrics["fscore"].items()}}
    for name, value in values.items():
        if not np.isfinite(value):
            return ReconstructionFailure(scene.object_id, scene.deform_id, f"non-finite {name} ({value})")
    return metrics


def chamfer_x1e3(reconstruction, scene: Scene, num_points: int = EVAL_SURFACE_POINTS,
                 seed: int = EVAL_SEED) -> float:
    """Chamfer x 1e3 of one reconstruction; ValueError if it cannot be sampled."""
    points, _ = sample_reconstruction(reconstruction, num_points, seed)
    return 1e3 * chamfer_distance_kdtree(points, scene.surface)


def mean_std(values: Iterable[float]) -> tuple[float | None, float | None]:
    """(mean, population std); (None, None) when there are no values."""
    values = np.asarray(list(values), np.float64)
    if values.size == 0:
        return None, None
    return float(values.mean()), float(values.std())


def summary(per_scene: Sequence[dict], failures: Sequence[dict]) -> dict:
    """The schema's summary of scored scenes (``per_scene``) and failures."""
    cd_mean, cd_std = mean_std(e["cd"] for e in per_scene)
    fscores = {}
    for tau in FSCORE_TAUS:
        mean, std = mean_std(e["fscore"][tau_key(tau)] for e in per_scene)
        fscores[tau_key(tau)] = {"mean": mean, "std": std}
    nc_mean, nc_std = mean_std(e["normal_consistency"] for e in per_scene)
    return {
        "cd_mean": cd_mean, "cd_std": cd_std, "fscore": fscores,
        "normal_consistency": {"mean": nc_mean, "std": nc_std},
        "num_scenes": len(per_scene) + len(failures), "num_failures": len(failures),
    }


def check_convention(convention: str) -> None:
    """ValueError naming the choices unless ``convention`` is one of ``CONVENTIONS``."""
    if convention not in CONVENTIONS:
        raise ValueError(f"unknown Chamfer convention {convention!r}; choose from {', '.join(CONVENTIONS)}")


def scene_chamfer(entry: dict, convention: str) -> float | None:
    """A per-scene entry's Chamfer in ``convention`` (the module docstring), None where the entry
    lacks the field it needs (scored before ``cd_l1`` and ``scale`` were recorded)."""
    check_convention(convention)
    if CONVENTION_FIELDS[convention] not in entry:
        return None
    if convention == "pytorch3d":
        return 2.0 * entry["cd"]
    if convention == "mm":
        return entry["cd"] * 1e3 * entry["scale"] ** 2
    return entry[CONVENTION_FIELDS[convention]]


def summary_in_convention(summary: dict, per_scene: Sequence[dict] | None, convention: str) -> dict:
    """``summary`` (a method's, a group's) with its ``cd_mean`` and ``cd_std`` in ``convention``.

    ``paper``: as it is; ``pytorch3d``: both doubled, exactly; ``l1``, ``mm``:
    recomputed from ``per_scene``, the summary's successful scenes. Where they
    are not recorded (``per_scene`` None, or an entry without the field),
    ``cd_mean`` and ``cd_std`` are None and ``unavailable`` says why.
    """
    check_convention(convention)
    if convention == "paper":
        return dict(summary)
    if convention == "pytorch3d":
        doubled = lambda value: None if value is None else 2.0 * value  # noqa: E731
        return {**summary, "cd_mean": doubled(summary["cd_mean"]), "cd_std": doubled(summary["cd_std"])}
    field = CONVENTION_FIELDS[convention]
    values = None if per_scene is None else [scene_chamfer(entry, convention) for entry in per_scene]
    if values is None or any(value is None for value in values):
        return {**summary, "cd_mean": None, "cd_std": None, "unavailable": f"no per-scene {field}"}
    cd_mean, cd_std = mean_std(values)
    return {**summary, "cd_mean": cd_mean, "cd_std": cd_std}


def group_summary(per_scene: Sequence[dict], failures: Sequence[dict],
                  keep: Callable[[dict], bool]) -> dict:
    """``summary`` over the scenes and failures that ``keep`` selects."""
    return summary([e for e in per_scene if keep(e)], [e for e in failures if keep(e)])


def score_all(results: Sequence, scenes: Sequence[Scene], num_points: int = EVAL_SURFACE_POINTS,
              seed: int = EVAL_SEED, on_scored: Callable | None = None) -> tuple[list[dict], list[dict]]:
    """(per_scene, failures) of one method's results on ``scenes``.

    ``per_scene`` entries: object_id, deform_id and the metrics; ``failures``:
    object_id, deform_id, reason. ``on_scored(scene, reconstruction, entry)``
    is called for every scene, after it is scored, with its per_scene entry or,
    for a failure, its failures entry (the harness keeps meshes and moves a
    progress bar there).
    """
    if len(results) != len(scenes):
        raise ValueError(f"{len(results)} results for {len(scenes)} scenes")
    per_scene, failures = [], []
    for scene, result in zip(scenes, results):
        key = {"object_id": scene.object_id, "deform_id": scene.deform_id}
        metrics = score(result, scene, num_points, seed)
        if isinstance(metrics, ReconstructionFailure):
            entry = {**key, "reason": metrics.reason}
            failures.append(entry)
        else:
            entry = {**key, **metrics}
            per_scene.append(entry)
        if on_scored is not None:
            on_scored(scene, result, entry)
    return per_scene, failures


def nominal_shape_x1e3(
    dataset: Dataset, num_points: int = EVAL_SURFACE_POINTS, seed: int = EVAL_SEED
) -> dict[tuple[int, int], float]:
    """Chamfer x 1e3 between each object's nominal surface and each of its deformed surfaces.

    The score a method would get by ignoring the force and answering with the
    nominal shape, on the metric's terms: ``num_points`` points drawn (with
    ``seed``) from the nominal ``surface`` cloud against the deformed scene's
    whole ``surface``. Keyed by (object_id, deform_id); objects without a
    nominal scene are skipped.
    """
    rng = np.random.default_rng(seed)
    scores = {}
    for object_id in dataset.object_ids:
        if not any(s.object_id == object_id and s.is_nominal for s in dataset):
            continue
        nominal = dataset.nominal(object_id).surface
        drawn = nominal[rng.choice(len(nominal), min(num_points, len(nominal)), replace=False)]
        for scene in dataset.deformed(object_id):
            scores[(object_id, scene.deform_id)] = 1e3 * chamfer_distance_kdtree(drawn, scene.surface)
    return scores
