"""Tests of the tables' metrics (``ssd_jax.scoring``) against analytic references.

Chamfer, F-score and normal consistency of meshes against scenes whose
surfaces are known exactly: concentric spheres (the gap is radial), a sphere
against itself (every point has a partner at sampling distance), flipped
faces (the normal measure is unoriented) and a tilted plane (|cos theta|).
"""

import numpy as np
import pytest
import trimesh

from ssd_jax import scoring
from ssd_jax.data import Dataset, Scene
from ssd_jax.methods import ReconstructionFailure, SurfacePoints
from tests.helpers import make_sphere_scene, sphere_points


def sphere_scene(radius: float, count: int = 4000, seed: int = 0) -> Scene:
    """A nominal scene whose surface cloud and on-surface points lie on a sphere at the origin."""
    rng = np.random.default_rng(seed)
    on = radius * sphere_points(rng, count)
    return Scene(0, None, points=on, sdf=np.zeros(count), normals=on / radius, closest=on,
                 surface=radius * sphere_points(rng, count), contact=np.zeros((0, 3)),
                 force=np.zeros(3), scale=1.0)


def plane_scene(count: int = 20_000, seed: int = 0) -> Scene:
    """The square [-0.5, 0.5]^2 of the plane z = 0, normal +z, as points and surface cloud."""
    rng = np.random.default_rng(seed)
    on = np.column_stack([rng.uniform(-0.5, 0.5, (count, 2)), np.zeros(count)])
    normals = np.tile([0.0, 0.0, 1.0], (count, 1))
    return Scene(0, None, points=on, sdf=np.zeros(count), normals=normals, closest=on,
                 surface=on, contact=np.zeros((0, 3)), force=np.zeros(3), scale=1.0)


def test_chamfer_of_concentric_spheres_is_the_squared_gap():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    gap = 0.1
    count = 4000
    cd = scoring.chamfer_x1e3(mesh, sphere_scene(1.0 + gap), num_points=count)
    # Each one-way distance is gap^2 (radial) plus the tangential squared distance
    # to the nearest of `count` uniform points on the other sphere, whose mean is
    # area / (pi * count) for a Poisson point set.
    slack = (4 * np.pi * (1.0 + gap) ** 2 + 4 * np.pi * 1.0**2) / (2 * np.pi * count)
    assert cd == pytest.approx(1e3 * (gap**2 + slack), rel=0.03)
    same = scoring.chamfer_x1e3(mesh, sphere_scene(1.0), num_points=count)
    # Same radius: only the nearest-neighbour slack of two unit spheres is left.
    assert same == pytest.approx(1e3 * 4 * np.pi / (np.pi * count), rel=0.05)
    assert scoring.score(mesh, sphere_scene(1.0), num_points=count)["cd"] == same


def poisson_hit_share(count: int, radius: float, reach_sq: float) -> float:
    """Share of points with a partner closer than sqrt(reach_sq) in the plane among ``count``
    uniform points on a sphere of ``radius``: 1 - exp(-density * pi * reach_sq)."""
    density = count / (4 * np.pi * radius**2)
    return 1.0 - np.exp(-density * np.pi * reach_sq)


def test_a_sphere_against_its_own_dense_samples_scores_f_one_and_consistency_one():
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    count = 40_000
    metrics = scoring.score(mesh, sphere_scene(1.0, count=count), num_points=count)
    # Sampling slack: both clouds are Poisson-like, so a point finds a partner
    # within tau with probability 1 - exp(-density pi tau^2), the same both ways.
    for tau in (0.01, 0.02):
        assert metrics["fscore"][f"{tau:g}"] == pytest.approx(poisson_hit_share(count, 1.0, tau**2), abs=0.01)
    # Icosphere facets deviate from the sphere's normal by about an edge over the
    # radius (~0.016 rad at subdivision 6): 1 - cos ~ 1e-4.
    assert metrics["normal_consistency"] == pytest.approx(1.0, abs=1e-3)
    dense = scoring.score(mesh, sphere_scene(1.0, count=200_000), num_points=200_000)
    assert dense["fscore"]["0.02"] > 0.999  # exp(-200k * 0.02^2 / 4) ~ 2e-9 miss


@pytest.mark.parametrize("gap, expected", [(0.005, 1.0), (0.04, 0.0)])
def test_fscore_of_concentric_spheres_is_one_inside_tau_and_zero_beyond(gap, expected):
    mesh = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    count = 200_000
    metrics = scoring.score(mesh, sphere_scene(1.0 + gap, count=count), num_points=count)
    # tau = 0.02. A gap of 0.005 leaves a tangential reach of sqrt(tau^2 - gap^2):
    # with 200k points a miss has probability exp(-18), F ~ 1. A gap of 0.04 puts
    # every pair at least 0.04 > tau apart: F = 0 exactly.
    assert metrics["fscore"]["0.02"] == pytest.approx(expected, abs=1e-3)


def test_normal_consistency_is_unoriented():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    flipped = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1], process=False)
    assert np.allclose(flipped.face_normals, -mesh.face_normals)
    scene = sphere_scene(1.0, count=20_000)
    kept = scoring.score(mesh, scene, num_points=20_000)["normal_consistency"]
    assert kept == pytest.approx(1.0, abs=2e-3)
    # Flipped faces sample slightly other points (the vertex order changes the
    # barycentric draw), so the value is the same up to sampling, not bitwise.
    assert scoring.score(flipped, scene, num_points=20_000)["normal_consistency"] == pytest.approx(1.0, abs=2e-3)
    # Flipped ground-truth normals: the very same pairs, so exactly the same value.
    inward = scene.replace(normals=-scene.normals)
    assert scoring.score(mesh, inward, num_points=20_000)["normal_consistency"] == kept


@pytest.mark.parametrize("degrees", [10.0, 30.0, 60.0])
def test_normal_consistency_of_a_tilted_plane_is_the_cosine(degrees):
    theta = np.deg2rad(degrees)
    square = trimesh.creation.box((1.0, 1.0, 1e-9))  # both faces are z = +-5e-10 planes
    top = square.faces[square.face_normals[:, 2] > 0.5]
    plane = trimesh.Trimesh(square.vertices, top, process=False)
    rotation = trimesh.transformations.rotation_matrix(theta, [1.0, 0.0, 0.0])
    plane.apply_transform(rotation)
    metrics = scoring.score(plane, plane_scene(), num_points=20_000)
    # Every nearest pair joins a point of the tilted plane with one of the flat
    # plane: their normals differ by theta wherever they are.
    assert metrics["normal_consistency"] == pytest.approx(np.cos(theta), abs=1e-6)


def test_surface_points_are_scored_like_a_mesh_by_their_points():
    scene = sphere_scene(1.0, count=8000)
    cloud = SurfacePoints(scene.surface, scene.surface / 1.0)
    metrics = scoring.score(cloud, scene, num_points=8000)
    # Exact normals, but a nearest pair of distinct points on the unit sphere is an
    # angle d apart: cos d ~ 1 - d^2 / 2, and a Poisson cloud's mean d^2 is
    # 1 / (density pi) = 4 / count.
    assert metrics["normal_consistency"] == pytest.approx(1.0 - 2.0 / 8000, abs=1e-4)
    assert metrics["fscore"]["0.02"] > 0.99
    assert scoring.score(cloud, scene, num_points=8000) == metrics  # the draw is fixed by the seed


def test_mean_std_is_mean_and_population_std():
    assert scoring.mean_std([1.0, 3.0]) == (2.0, 1.0)
    assert scoring.mean_std([]) == (None, None)


def test_score_all_reports_groups_and_failures_in_one_schema():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    nominal = sphere_scene(1.0)
    deformed = make_sphere_scene(0, 3, np.array([1.0, 0.0, 0.0]), np.random.default_rng(1))
    lost = make_sphere_scene(0, 4, np.array([0.0, 1.0, 0.0]), np.random.default_rng(2))
    nan_mesh = trimesh.Trimesh(np.full((3, 3), np.nan), [[0, 1, 2]], process=False)
    bad = make_sphere_scene(0, 5, np.array([0.0, 0.0, 1.0]), np.random.default_rng(3))
    per_scene, failures = scoring.score_all(
        [mesh, mesh, ReconstructionFailure(0, 4, "no surface"), nan_mesh],
        [nominal, deformed, lost, bad], num_points=2000)
    assert failures[0] == {"object_id": 0, "deform_id": 4, "reason": "no surface"}
    assert failures[1]["deform_id"] == 5 and "non-finite" in failures[1]["reason"]
    assert [e["deform_id"] for e in per_scene] == [None, 3]
    summary = scoring.summary(per_scene, failures)
    assert summary["num_scenes"] == 4 and summary["num_failures"] == 2
    assert summary["cd_mean"] == pytest.approx(np.mean([e["cd"] for e in per_scene]))
    assert set(summary["fscore"]) == {"0.01", "0.02"}
    deformed_group = scoring.group_summary(per_scene, failures, scoring.SCENE_GROUPS["deformed"])
    assert deformed_group["num_scenes"] == 3 and deformed_group["num_failures"] == 2
    empty = scoring.summary([], [])
    assert empty["cd_mean"] is None and empty["normal_consistency"]["mean"] is None


def test_nominal_shape_score_of_a_grown_sphere_is_the_squared_gap():
    count, gap = 4000, 0.1
    nominal = sphere_scene(1.0, count)
    grown = make_sphere_scene(0, 0, np.array([0.0, 1e-9, 0.0]), np.random.default_rng(3))
    grown = grown.replace(surface=(1.0 + gap) * sphere_points(np.random.default_rng(4), count))
    scores = scoring.nominal_shape_x1e3(Dataset((nominal, grown), ("sphere",)), num_points=count)
    assert list(scores) == [(0, 0)]
    slack = (4 * np.pi * (1.0 + gap) ** 2 + 4 * np.pi) / (2 * np.pi * count)  # as above
    assert scores[(0, 0)] == pytest.approx(1e3 * (gap**2 + slack), rel=0.03)


def brute_force_distances(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unsquared nearest distances a -> b (n,) and b -> a (m,) from numpy's all-pairs (n, m) grid."""
    grid = np.sqrt(np.sum((a[:, None, :].astype(np.float64) - b[None, :, :]) ** 2, axis=-1))
    return grid.min(axis=1), grid.min(axis=0)


def scattered_case(seed: int, scale: float) -> tuple[SurfacePoints, Scene]:
    """A 300-point cloud against a 200-point scene surface of another shape, metres = normalised x scale."""
    rng = np.random.default_rng(seed)
    cloud = rng.normal(size=(300, 3)) * [0.3, 0.2, 0.1]
    scene = sphere_scene(0.5, count=200, seed=seed).replace(scale=scale)
    return SurfacePoints(cloud, cloud / np.linalg.norm(cloud, axis=1, keepdims=True)), scene


@pytest.mark.parametrize("seed, scale", [(0, 0.137), (1, 2.5)])
def test_every_convention_matches_an_all_pairs_brute_force(seed, scale):
    cloud, scene = scattered_case(seed, scale)
    # SurfacePoints scored with num_points = its size draw every point once (a permutation), so the
    # reference needs no sampling: all-pairs distances of the cloud itself.
    entry = scoring.score(cloud, scene, num_points=len(cloud.points))
    forward, backward = brute_force_distances(np.asarray(cloud.points, np.float32), scene.surface)
    squared = 0.5 * (np.mean(forward**2) + np.mean(backward**2))
    millimetres_forward, millimetres_backward = 1e3 * scale * forward, 1e3 * scale * backward
    expected = {
        "paper": 1e3 * squared,
        "pytorch3d": 1e3 * (np.mean(forward**2) + np.mean(backward**2)),
        "l1": 1e3 * 0.5 * (np.mean(forward) + np.mean(backward)),
        "mm": 0.5 * (np.mean(millimetres_forward**2) + np.mean(millimetres_backward**2)),
    }
    assert entry["scale"] == scale
    for convention, value in expected.items():
        assert scoring.scene_chamfer(entry, convention) == pytest.approx(value, rel=1e-9), convention
    assert scoring.scene_chamfer(entry, "pytorch3d") == 2 * scoring.scene_chamfer(entry, "paper")


def test_summary_in_convention_doubles_exactly_recomputes_l1_and_mm_and_refuses_to_guess():
    entries = [scoring.score(*scattered_case(seed, scale), num_points=300) for seed, scale in ((0, 0.1), (1, 0.3))]
    entries = [{"object_id": 0, "deform_id": seed, **entry} for seed, entry in enumerate(entries)]
    summary = scoring.summary(entries, [])
    doubled = scoring.summary_in_convention(summary, None, "pytorch3d")  # needs no per-scene record
    assert (doubled["cd_mean"], doubled["cd_std"]) == (2 * summary["cd_mean"], 2 * summary["cd_std"])
    assert scoring.summary_in_convention(summary, entries, "paper") == summary
    for convention in ("l1", "mm"):
        values = [scoring.scene_chamfer(entry, convention) for entry in entries]
        converted = scoring.summary_in_convention(summary, entries, convention)
        assert (converted["cd_mean"], converted["cd_std"]) == pytest.approx((np.mean(values), np.std(values)))
        assert converted["fscore"] == summary["fscore"] and "unavailable" not in converted
    # A run scored before cd_l1 and scale were recorded: the convention is unavailable, never invented.
    old = [{key: value for key, value in entry.items() if key not in ("cd_l1", "scale")} for entry in entries]
    for convention, field in (("l1", "cd_l1"), ("mm", "scale")):
        assert scoring.scene_chamfer(old[0], convention) is None
        for per_scene in (old, None):
            converted = scoring.summary_in_convention(summary, per_scene, convention)
            assert converted["cd_mean"] is None and converted["cd_std"] is None
            assert converted["unavailable"] == f"no per-scene {field}"
    with pytest.raises(ValueError, match="unknown Chamfer convention 'l2'; choose from paper, pytorch3d, l1, mm"):
        scoring.scene_chamfer(entries[0], "l2")
