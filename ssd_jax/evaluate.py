"""The tables' metric on reconstructed meshes: Chamfer x 1e3 against the GT surface, per scene and mean +- std.

    chamfer_x1e3(mesh, scene)    1e3 * chamfer_distance(P, scene.surface), P =
                                 EVAL_SURFACE_POINTS points sampled uniformly (by
                                 area) on the mesh with a fixed seed
    summarize(values)            (mean, population std)
    evaluate_run(model, reconstruct, scenes)
                                 metrics of one trained method on scenes, as
                                 DESIGN.md's metrics.json entry of a method
    nominal_shape_x1e3(dataset)  per deformed scene, the metric of answering with
                                 the object's nominal shape: how hard the data is

Shared by every method (SSD, VIRDO) and the experiments harness. Coordinates
are the data's normalised frame; the distance is the project's
(``ssd_jax.chamfer``): the mean of the two one-way mean squared distances,
here by its exact k-d tree search (``chamfer_distance_kdtree``).
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

import numpy as np
import trimesh

from ssd_jax.chamfer import chamfer_distance_kdtree
from ssd_jax.data import Dataset, Scene
from ssd_jax.methods import ReconstructionFailure, TrainedModel

EVAL_SURFACE_POINTS = 10_000  # points sampled on each reconstructed mesh
EVAL_SEED = 0  # seed of that sampling
UNITS = "chamfer x 1e3"


def sample_mesh_surface(mesh: trimesh.Trimesh, num_points: int, seed: int) -> np.ndarray:
    """(num_points, 3) float32 points uniform by area on the mesh; ValueError for a mesh without area."""
    if len(mesh.faces) == 0 or not np.isfinite(mesh.area) or mesh.area <= 0:
        raise ValueError(f"mesh has no surface to sample (faces {len(mesh.faces)}, area {mesh.area})")
    points, _ = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
    return np.asarray(points, np.float32)


def chamfer_x1e3(
    mesh: trimesh.Trimesh, scene: Scene, num_points: int = EVAL_SURFACE_POINTS, seed: int = EVAL_SEED
) -> float:
    """Chamfer distance x 1e3 between ``num_points`` points sampled on ``mesh`` and ``scene.surface``."""
    sampled = sample_mesh_surface(mesh, num_points, seed)
    return 1e3 * chamfer_distance_kdtree(sampled, scene.surface)


def summarize(values: Iterable[float]) -> tuple[float, float]:
    """(mean, population standard deviation) of the values; (nan, nan) when there are none."""
    values = np.asarray(list(values), np.float64)
    if values.size == 0:
        return float("nan"), float("nan")
    return float(values.mean()), float(values.std())


def _group(per_scene: list[dict]) -> dict:
    mean, std = summarize(entry["cd"] for entry in per_scene)
    return {"cd_mean": mean, "cd_std": std, "count": len(per_scene)}


def evaluate_run(
    model: TrainedModel,
    reconstruct: Callable[[TrainedModel, Sequence[Scene]], list],
    scenes: Sequence[Scene],
    num_points: int = EVAL_SURFACE_POINTS,
    seed: int = EVAL_SEED,
) -> dict:
    """Reconstructs every scene with ``reconstruct`` and scores it.

    Returns a dict with ``cd_mean``, ``cd_std``, ``per_scene`` ({object_id,
    deform_id, cd}), ``nominal`` and ``deformed`` (cd_mean, cd_std, count),
    ``failures`` ({object_id, deform_id, reason}: scenes without a mesh, or whose
    mesh could not be sampled, never silently dropped), ``params``,
    ``train_seconds``, ``epochs``, ``units`` and the sampling
    (``eval_points``, ``eval_seed``).
    """
    results = reconstruct(model, scenes)
    per_scene, failures = [], []
    for scene, result in zip(scenes, results):
        if isinstance(result, ReconstructionFailure):
            failures.append({"object_id": scene.object_id, "deform_id": scene.deform_id,
                             "reason": result.reason})
            continue
        try:
            cd = chamfer_x1e3(result, scene, num_points, seed)
        except ValueError as error:
            failures.append({"object_id": scene.object_id, "deform_id": scene.deform_id,
                             "reason": str(error)})
            continue
        per_scene.append({"object_id": scene.object_id, "deform_id": scene.deform_id, "cd": cd})
    mean, std = summarize(entry["cd"] for entry in per_scene)
    return {
        "units": UNITS,
        "cd_mean": mean,
        "cd_std": std,
        "per_scene": per_scene,
        "nominal": _group([e for e in per_scene if e["deform_id"] is None]),
        "deformed": _group([e for e in per_scene if e["deform_id"] is not None]),
        "failures": failures,
        "params": model.num_params,
        "train_seconds": model.train_seconds,
        "epochs": model.epochs,
        "eval_points": num_points,
        "eval_seed": seed,
    }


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
