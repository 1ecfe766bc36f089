"""The tiny simulated dataset: counts, ids, split, exact sdf, bounds, determinism, cache, CLI."""

import numpy as np
import pytest
import trimesh

from ssd_jax.data import load
from ssd_jax.sim import default_dataset_path, generate, simulate
from ssd_jax.sim.__main__ import main
from ssd_jax.sim.dataset import PRESETS, cache_file_name
from ssd_jax.sim.sampling import face_normals

TINY = PRESETS["tiny"]


@pytest.fixture(scope="module")
def tiny():
    return simulate("tiny", seed=0, progress=False)


def test_counts_and_virdo_ids(tiny):
    dataset, _ = tiny
    k = TINY.num_deformations
    assert dataset.object_ids == (0, 1) and dataset.object_names == TINY.utensil_names
    for object_id in dataset.object_ids:
        assert dataset.nominal(object_id).force.tolist() == [0.0, 0.0, 0.0]
        ids = [s.deform_id for s in dataset.deformed(object_id)]
        assert ids == list(range(k * object_id, k * object_id + k))
    assert len(dataset) == 2 * (1 + k)


def test_direction_split_and_distinct_magnitudes(tiny):
    dataset, _ = tiny
    for object_id in dataset.object_ids:
        forces = np.array([s.force for s in dataset.deformed(object_id)])
        assert np.sum(forces[:, 1] > 0) == np.sum(forces[:, 1] < 0) == TINY.num_deformations // 2
        magnitudes = np.linalg.norm(forces, axis=1)
        assert len(np.unique(magnitudes)) == len(magnitudes)
        assert np.all((magnitudes >= TINY.force_range[0]) & (magnitudes <= TINY.force_range[1]))


def test_on_surface_points_are_exact(tiny):
    dataset, _ = tiny
    for scene in dataset:
        on = scene.on_surface
        assert on.sum() == TINY.num_on_surface
        assert len(scene.points) == TINY.num_on_surface + TINY.num_near + TINY.num_uniform
        assert np.array_equal(scene.closest[on], scene.points[on])
        np.testing.assert_allclose(np.linalg.norm(scene.normals, axis=1), 1.0, atol=1e-5)


def test_distance_to_closest_point_is_the_sdf(tiny):
    dataset, _ = tiny
    for scene in dataset:
        gap = np.linalg.norm(scene.points - scene.closest, axis=1)
        np.testing.assert_allclose(gap, np.abs(scene.sdf), atol=2e-6)
        off = ~scene.on_surface & (gap > 1e-3)  # float32 rounding dominates closer in
        gradient = (scene.points[off] - scene.closest[off]) * np.sign(scene.sdf[off])[:, None]
        np.testing.assert_allclose(scene.normals[off], gradient / gap[off, None], atol=1e-3)


def test_sdf_and_closest_agree_with_an_independent_library(tiny):
    """trimesh (its own closest-point search and containment test) on the same deformed mesh."""
    dataset, simulations = tiny
    simulation = simulations[1]
    for state in (0, 2):
        scene = dataset.scenes[dataset.scenes.index(dataset.nominal(1)) + state]
        mesh = trimesh.Trimesh(simulation.states[state], simulation.surface.faces, process=False)
        query = scene.points[~scene.on_surface][::7].astype(np.float64)
        closest, distance, _ = trimesh.proximity.closest_point(mesh, query)
        sdf = scene.sdf[~scene.on_surface][::7]
        np.testing.assert_allclose(np.abs(sdf), distance, atol=1e-5)
        np.testing.assert_allclose(scene.closest[~scene.on_surface][::7], closest, atol=1e-4)
        inside = mesh.contains(query)
        assert np.array_equal(inside, sdf < 0)


def test_everything_inside_the_unit_cube(tiny):
    dataset, _ = tiny
    for scene in dataset:
        for field in ("points", "closest", "surface", "contact"):
            values = getattr(scene, field)
            assert np.all(np.abs(values) <= 1.0), (scene.label, field)
        assert np.abs(scene.surface).max() > 0.8  # the margin is a margin, not a shrink


def test_one_scale_per_object_in_metres(tiny):
    dataset, simulations = tiny
    for simulation in simulations:
        scenes = [s for s in dataset if s.object_id == simulation.object_id]
        assert len({s.scale for s in scenes}) == 1
        length = np.ptp(dataset.nominal(simulation.object_id).surface[:, 2]) * scenes[0].scale
        assert length == pytest.approx(simulation.utensil.length, rel=0.02)


def test_contact_points_lie_on_the_pushed_face(tiny):
    """Contact points are on the deformed surface, clustered, and the force pushes into the face."""
    dataset, simulations = tiny
    for simulation in simulations:
        normals = face_normals(simulation.states[1], simulation.surface.faces)
        for index, case in enumerate(simulation.load_cases):
            scene = dataset.scene(simulation.object_id, case.deform_id)
            assert len(scene.contact) >= TINY.min_contact
            mesh = trimesh.Trimesh(
                simulation.states[1 + index], simulation.surface.faces, process=False
            )
            _, distance, _ = trimesh.proximity.closest_point(mesh, scene.contact.astype(np.float64))
            assert distance.max() < 1e-5
            radius = TINY.patch_radius / simulation.scale
            assert np.ptp(scene.contact, axis=0).max() < 4.0 * radius
            patch_normal = normals[simulation.patch_faces[index]].mean(axis=0)
            assert np.dot(patch_normal, case.force) < 0


def test_deformations_are_visible_and_bounded(tiny):
    _, simulations = tiny
    for simulation in simulations:
        fraction = simulation.max_displacement / simulation.utensil.length
        assert fraction.max() == pytest.approx(TINY.target_deflection, rel=1e-9)
        assert fraction.min() > 0.005
        assert 1e8 < simulation.youngs_modulus < 1e10  # a plastic, not a rubber or a steel


def test_generation_is_deterministic(tiny):
    again = generate("tiny", seed=0, progress=False)
    other_seed = generate("tiny", seed=1, progress=False)
    for a, b, c in zip(tiny[0], again, other_seed):
        for field in ("points", "sdf", "normals", "closest", "surface", "contact", "force"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), (a.label, field)
        assert not np.array_equal(a.points, c.points)


def test_default_dataset_path_caches(tmp_path, monkeypatch):
    monkeypatch.setenv("SSD_JAX_CACHE", str(tmp_path))
    path = default_dataset_path("tiny", seed=0)
    assert path == tmp_path / cache_file_name("tiny", 0) and path.exists()
    written = path.stat().st_mtime_ns
    assert default_dataset_path("tiny", seed=0) == path and path.stat().st_mtime_ns == written
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left over
    assert len(load(path)) == 2 * (1 + TINY.num_deformations)
    with pytest.raises(ValueError, match="unknown simulator preset"):
        default_dataset_path("huge")


def test_command_line_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "tiny.npz"
    assert main(["--preset", "tiny", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "peak memory" in printed and "wall time" in printed
    assert len(load(out)) == 2 * (1 + TINY.num_deformations)
    with pytest.raises(SystemExit):
        main(["--preset", "tiny", "--out", str(tmp_path / "tiny.npz"), "--format", "virdo"])
