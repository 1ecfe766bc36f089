"""State estimation and new-object adaptation: analytic cases, the experiment on an oracle, bad input.

* SSD with hand-set weights whose field OD is exactly the closest-point map onto the plane z = c_0 (c the
  contact code): observations on the plane z = h must be explained by c_0 = h, and the mesh lies on it.
* SSD's ``adapt`` with the same construction, the plane's height read from the object code: a new object
  whose scenes are the plane z = h gets alpha_0 = h, and nothing else changes.
* The lookup on sphere scenes (a sphere's centre is 0.05 x force): observations of one scene's sphere pick
  that scene.
* VIRDO's recipe lowers its own loss, mean |SDF| at the observations.
* ``experiments.state_estimation`` with an oracle whose estimate is the known sphere grown by OFFSET: every
  level's Chamfer x 1e3 is at least OFFSET^2 x 1e3 and only a sampling term above it.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from experiments import adaptation, common, object_gen, report, state_estimation
from ssd_jax import methods
from ssd_jax.data import DataError, Dataset, partial, save
from ssd_jax.methods import TrainedModel
from ssd_jax.ssd import config as ssd_configs
from ssd_jax.ssd import model as ssd_model
from ssd_jax.ssd.adapt import AdaptConfig, adapt
from ssd_jax.ssd.memory import SceneMemory
from ssd_jax.virdo.adapt import adapt as virdo_adapt
from tests.helpers import make_forces, make_sphere_scene, plane_points, plane_scene
from tests.virdo.test_adapt import plane_virdo
from tests.virdo.test_reconstruct import octahedron_model

ssd_estimate = importlib.import_module("ssd_jax.ssd.estimate")
virdo_estimate = importlib.import_module("ssd_jax.virdo.estimate")
nearest_estimate = importlib.import_module("ssd_jax.nearest.estimate")
OFFSET = 0.1


def plane_ssd(height_from: str = "contact code") -> TrainedModel:
    """A smoke-size SSD whose OD(x) = (0, 0, h - x_z): the closest point of x on the plane z = h, where h
    is the contact code's c_0 (``height_from="contact code"``) or the object code's alpha_0 ("object code").

    z_0 = c_0 (force MLP), Psi's hidden unit 0 = h + 10, theta's beta of OD's second layer, unit 1,
    = h + 2; OD's unit 0 carries x_z + 2 through both layers, unit 1 is h + 2, and the output's z
    is unit 1 - unit 0. Every other weight of Psi and OD is 0 (FiLM scales 1, shifts 0).
    """
    config = ssd_configs.preset("smoke")
    shapes = jax.eval_shape(lambda: ssd_model.init(jax.random.PRNGKey(0), config, 1))
    params = jax.tree_util.tree_map(lambda leaf: np.zeros(leaf.shape, np.float32), shapes)
    rng = np.random.default_rng(0)
    params["force"] = jax.tree_util.tree_map(  # a random force encoder: the patches' codes differ
        lambda leaf: rng.normal(0.0, 0.5, leaf.shape).astype(np.float32), params["force"])
    params["force"]["force_code"] = jax.tree_util.tree_map(np.zeros_like, params["force"]["force_code"])
    params["force"]["force_code"]["kernel"][0, 0] = 1.0
    width = config.od_width
    beta_unit_1 = 3 * width + 1  # theta row 2 * depth + 1 (beta) of the second hidden layer, unit 1
    height_input = config.object_code_size if height_from == "contact code" else 0  # Psi's input [alpha, z]
    params["hyper"][0]["kernel"][height_input, 0], params["hyper"][0]["bias"][0] = 1.0, 10.0
    params["hyper"][1]["kernel"][0, beta_unit_1], params["hyper"][1]["bias"][beta_unit_1] = 1.0, -8.0
    params["od"]["hidden"][0]["kernel"][2, 0], params["od"]["hidden"][0]["bias"][0] = 1.0, 2.0
    params["od"]["hidden"][1]["kernel"][0, 0] = 1.0
    params["od"]["output"]["kernel"][0, 2], params["od"]["output"]["kernel"][1, 2] = -1.0, 1.0
    patch = np.random.default_rng(0).uniform(-0.1, 0.1, (12, 3)).astype(np.float32)
    return TrainedModel("ssd", jax.tree_util.tree_map(jnp.asarray, params), config, 0, 0.0, 0, "",
                        extras={"trivial_contacts": {0: patch}, "trained_objects": frozenset({0})})


def test_plane_field_is_the_closest_point_map_of_its_code():
    model = plane_ssd()
    points = np.random.default_rng(2).uniform(-1, 1, (50, 3)).astype(np.float32)
    codes = jnp.array([[0.3, 0.0, 0.0, 0.0], [-0.2, 0.5, 0.1, 0.0]])
    losses = jax.jit(ssd_estimate.fixed_point_losses)(model.params, jnp.int32(0), jnp.zeros(3), points, codes)
    expected = [np.mean((points[:, 2] - h) ** 2) for h in (0.3, -0.2)]
    np.testing.assert_allclose(losses, expected, rtol=1e-5)


def test_ssd_estimate_recovers_the_code_of_the_observed_plane():
    config = ssd_estimate.EstimateConfig(candidates=1, refine_iterations=300, refine_top=1, learning_rate=0.05,
                                         observed_points=128)
    mesh = ssd_estimate.estimate(plane_ssd(), 0, np.array([1.0, 0.0, 0.0]), plane_points(0.3), config)
    assert isinstance(mesh, trimesh.Trimesh)
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.3, atol=0.01)


def test_ssd_candidate_search_keeps_the_best_fitting_patch():
    model = plane_ssd()
    observed = plane_points(0.05)
    one = ssd_estimate.estimate(model, 0, np.zeros(3), observed, ssd_estimate.EstimateConfig(candidates=1))
    many = ssd_estimate.estimate(model, 0, np.zeros(3), observed, ssd_estimate.EstimateConfig(candidates=32))
    residual = lambda mesh: np.mean((mesh.vertices[:, 2] - 0.05) ** 2)  # noqa: E731
    assert residual(many) <= residual(one)  # the nominal patch is one of the 32 candidates


def plane_heights(model: TrainedModel, patches: np.ndarray) -> np.ndarray:
    """(K,) the plane heights h = c_0 that ``plane_ssd``'s field gives K contact patches (K, P, 3)."""
    return np.asarray(ssd_estimate.contact_codes(model.params, jnp.asarray(patches, jnp.float32)))[:, 0]


def plane_memory(model: TrainedModel, contacts: list[np.ndarray], heights: list[float]) -> SceneMemory:
    """A memory of object 0's planes: scene i is the plane z = heights[i] (its kept points a 100 x 100
    grid of [-0.4, 0.4]^2, as many as a run keeps), deformed by contacts[i] (P, 3) under the force (1, 0, 0)."""
    grid = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, 100), np.linspace(-0.4, 0.4, 100)), -1).reshape(-1, 2)
    surface = np.stack([np.column_stack([grid, np.full(len(grid), h)]) for h in heights]).astype(np.float32)
    count = len(contacts)
    return SceneMemory(object_id=np.zeros(count, np.int64), deform_id=np.arange(count, dtype=np.int64),
                       surface=surface, normals=np.tile(np.float32([0, 0, 1]), (count, len(grid), 1)),
                       contact=np.stack(contacts).astype(np.float32),
                       contact_mask=np.ones((count, len(contacts[0])), bool),
                       force=np.tile(np.float32([1, 0, 0]), (count, 1)))


def with_memory(model: TrainedModel, memory: SceneMemory) -> TrainedModel:
    return dataclasses.replace(model, extras={**model.extras, "scene_memory": memory})


def anchored_plane_case() -> tuple[TrainedModel, float, float]:
    """``plane_ssd`` with a memory of one plane at the height its own contact gives; (model, the anchor's
    height, the nominal patch's height), the two far apart."""
    model = plane_ssd()
    contact = np.random.default_rng(5).uniform(-0.3, 0.3, (12, 3)).astype(np.float32)
    anchor_height, nominal_height = plane_heights(model, np.stack([contact, model.extras["trivial_contacts"][0]]))
    assert abs(anchor_height - nominal_height) > 0.05 and max(abs(anchor_height), abs(nominal_height)) < 1.5
    return with_memory(model, plane_memory(model, [contact], [anchor_height])), anchor_height, nominal_height


def test_anchored_estimate_moves_the_anchor_to_the_closest_points_of_the_observed_plane():
    model, _, nominal_height = anchored_plane_case()
    anchor = model.extras["scene_memory"].surface[0]
    answer = ssd_estimate.estimate(model, 0, np.array([1.0, 0.0, 0.0]), plane_points(nominal_height),
                                   ssd_estimate.EstimateConfig(candidates=1))  # the nominal patch alone
    assert isinstance(answer, methods.SurfacePoints)
    np.testing.assert_allclose(answer.points[:, 2], nominal_height, atol=1e-5)  # on the observed plane
    np.testing.assert_allclose(answer.points[:, :2], anchor[:, :2], atol=1e-6)  # each point's closest one


def test_anchored_estimate_under_a_heavy_move_weight_keeps_the_anchor():
    model, anchor_height, nominal_height = anchored_plane_case()
    config = ssd_estimate.EstimateConfig(candidates=1, deformation_weight=1e6)
    answer = ssd_estimate.estimate(model, 0, np.array([1.0, 0.0, 0.0]), plane_points(nominal_height), config)
    np.testing.assert_allclose(answer.points, model.extras["scene_memory"].surface[0], atol=1e-5)


def test_anchored_estimate_starts_from_the_scene_the_observations_lie_on():
    model = plane_ssd()
    contacts = [np.random.default_rng(seed).uniform(-0.3, 0.3, (12, 3)).astype(np.float32) for seed in (1, 2, 3)]
    heights = [-0.3, 0.0, 0.3]  # the planes need not be where their contacts' codes put them
    model = with_memory(model, plane_memory(model, contacts, heights))
    config = ssd_estimate.EstimateConfig(deformation_weight=1e6)  # no move: the anchor itself answers
    for height in heights:
        answer = ssd_estimate.estimate(model, 0, np.array([1.0, 0.0, 0.0]), plane_points(height), config)
        np.testing.assert_allclose(answer.points[:, 2], height, atol=1e-5)


def test_template_estimate_where_the_memory_has_no_scene_of_the_object():
    model, anchor_height, _ = anchored_plane_case()
    memory = model.extras["scene_memory"]
    other_object = dataclasses.replace(memory, object_id=np.ones_like(memory.object_id))
    for case in (with_memory(model, other_object), model):
        config = ssd_estimate.EstimateConfig(candidates=1, anchored=case is not model)
        answer = ssd_estimate.estimate(case, 0, np.zeros(3), plane_points(0.1), config)
        assert isinstance(answer, trimesh.Trimesh) and answer.is_watertight


def test_adapt_fits_the_code_of_a_new_object_with_the_networks_frozen():
    model = plane_ssd(height_from="object code")
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)])
    assert float(adapted.params["alpha"][1, 0]) == pytest.approx(0.25, abs=0.01)
    frozen = jax.tree_util.tree_map(np.array_equal, {k: model.params[k] for k in ("force", "hyper", "od")},
                                    {k: adapted.params[k] for k in ("force", "hyper", "od")})
    assert all(jax.tree_util.tree_leaves(frozen))
    np.testing.assert_array_equal(adapted.params["alpha"][0], model.params["alpha"][0])
    assert adapted.extras["trained_objects"] == {0, 1} and 1 in adapted.extras["trivial_contacts"]
    mesh = methods.get("ssd").render(adapted, 1, None, np.zeros(3))
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.25, atol=0.01)



def test_adapted_object_joins_the_scene_memory_and_is_estimated_from_its_scenes():
    model = plane_ssd(height_from="object code")
    contact = np.random.default_rng(5).uniform(-0.3, 0.3, (12, 3)).astype(np.float32)
    model = with_memory(model, plane_memory(model, [contact], [0.0]))
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)])
    memory = adapted.extras["scene_memory"]
    assert memory.object_id.tolist() == [0, 1, 1] and memory.deform_id.tolist() == [0, -1, 7]
    np.testing.assert_array_equal(memory.surface[0], model.extras["scene_memory"].surface[0])
    answer = ssd_estimate.estimate(adapted, 1, np.array([1.0, 0.0, 0.0]), plane_points(0.25))
    assert isinstance(answer, methods.SurfacePoints)  # the new object's own scenes anchor it
    np.testing.assert_allclose(answer.points[:, 2], 0.25, atol=0.01)  # the plane its code gives

def test_adapt_fine_tunes_only_the_parts_it_names():
    model = plane_ssd(height_from="object code")
    config = AdaptConfig(code_steps=20, finetune_steps=5, finetune_lr=1e-3, finetune_parts=("alpha", "hyper", "od"))
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)], config)
    unchanged = lambda part: all(jax.tree_util.tree_leaves(  # noqa: E731
        jax.tree_util.tree_map(np.array_equal, model.params[part], adapted.params[part])))
    assert unchanged("force") and not unchanged("hyper") and not unchanged("od")


def test_adapt_fits_code_and_networks_in_one_loop():
    model = plane_ssd(height_from="object code")
    config = AdaptConfig(code_steps=0, finetune_steps=300, finetune_lr=1e-6, finetune_code_lr=1e-2)
    adapted = adapt(model, plane_scene(1, None, 0.25), [plane_scene(1, 7, 0.25)], config)
    assert float(adapted.params["alpha"][1, 0]) == pytest.approx(0.25, abs=0.01)  # the code at its own rate
    moved = jax.tree_util.tree_map(lambda a, b: float(np.max(np.abs(a - b))), model.params["od"], adapted.params["od"])
    # the networks at theirs: an Adam step moves a weight at most (1 - b1) / sqrt(1 - b2) = 3.2 rates
    assert 0 < max(jax.tree_util.tree_leaves(moved)) < 300 * 1e-6 * 3.2
    mesh = methods.get("ssd").render(adapted, 1, None, np.zeros(3))
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.25, atol=0.01)


@pytest.mark.parametrize("fields, message", [
    ({"finetune_code_lr": 0.0}, "finetune_code_lr"),
    ({"finetune_steps": 5, "finetune_code_lr": 1e-2, "finetune_parts": ("hyper", "od")}, "must hold 'alpha'"),
    ({"code_steps": 0}, "nothing fits"),
    ({"code_steps": 0, "finetune_steps": 5, "finetune_parts": ("od",)}, "nothing fits"),
])
def test_adapt_config_refuses_a_fit_without_the_code_or_a_bad_code_rate(fields, message):
    with pytest.raises(ValueError, match=message):
        AdaptConfig(**fields)


@pytest.mark.parametrize("parts", [(), ("alpha", "alpha"), ("alpha", "decoder"), ["alpha"]])
def test_adapt_config_refuses_unknown_or_repeated_parts(parts):
    with pytest.raises(ValueError, match="finetune_parts"):
        AdaptConfig(finetune_parts=parts)


@pytest.mark.parametrize("adapt_fn, trained", [(adapt, plane_ssd), (virdo_adapt, plane_virdo)],
                         ids=["ssd", "virdo"])
@pytest.mark.parametrize("scenes, message", [
    ((plane_scene(0, None, 0.1),), "already has a trained code"),
    ((plane_scene(1, 3, 0.1),), "nominal scene first"),
    ((plane_scene(1, None, 0.1), plane_scene(2, 3, 0.1)), "must be object 1's"),
])
def test_adapt_refuses_scenes_that_are_not_a_new_object(adapt_fn, trained, scenes, message):
    with pytest.raises(DataError, match=message):
        adapt_fn(trained(), scenes[0], scenes[1:])


def sphere_dataset() -> Dataset:
    rng = np.random.default_rng(0)
    scenes = [make_sphere_scene(0, None, np.zeros(3), rng, num_surface=800)]
    scenes += [make_sphere_scene(0, j, force, rng, num_surface=800)
               for j, force in enumerate(make_forces(5, rng))]
    return Dataset(tuple(scenes))


def test_nearest_estimate_picks_the_scene_the_observations_lie_on(tmp_path):
    dataset = sphere_dataset()
    model = methods.get("nearest").fit(dataset, tmp_path / "nearest", preset="smoke")
    for scene in dataset.scenes:
        observed = partial.observe(scene, "occluded")
        answer = nearest_estimate.estimate(model, 0, scene.force, observed)
        centre = 0.05 * scene.force
        assert np.allclose(np.linalg.norm(answer.points - centre, axis=1), 0.4, atol=1e-4)


def test_nearest_estimate_fails_for_an_object_without_scenes(tmp_path):
    model = methods.get("nearest").fit(sphere_dataset(), tmp_path / "nearest", preset="smoke")
    result = nearest_estimate.estimate(model, 7, np.zeros(3), plane_points(0.0))
    assert isinstance(result, methods.ReconstructionFailure) and "object 7" in result.reason


def test_virdo_recipe_lowers_the_mean_absolute_sdf():
    from ssd_jax.virdo import config as virdo_configs
    from ssd_jax.virdo import model as virdo_model

    config = virdo_configs.preset("smoke")
    params = virdo_model.fresh_params(config, 1)
    observed = jnp.asarray(plane_points(0.1, 256))
    start = jnp.full((config.main.contact_code_size,), 0.01)
    loss_at_start = virdo_estimate.mean_abs_sdf(params, jnp.int32(0), jnp.ones(3), observed, start)
    _, loss_after = virdo_estimate.fit_contact_code(params, jnp.int32(0), jnp.ones(3), observed, start, 60, 3e-2)
    assert float(loss_after) < float(loss_at_start)


@pytest.mark.parametrize("force, observed, message", [
    (np.array([np.nan, 0, 0]), plane_points(0.0), "3 finite numbers"),
    (np.zeros(2), plane_points(0.0), "3 finite numbers"),
    (np.zeros(3), np.zeros((0, 3)), "non-empty"),
    (np.zeros(3), np.zeros((5, 2)), "non-empty"),
    (np.zeros(3), np.full((4, 3), np.inf), "4 of 4 have a non-finite"),
])
def test_every_method_refuses_a_bad_observation(tmp_path, force, observed, message):
    with pytest.raises(ValueError, match=message):
        ssd_estimate.estimate(plane_ssd(), 0, force, observed)
    nearest = methods.get("nearest").fit(sphere_dataset(), tmp_path / "nearest", preset="smoke")
    with pytest.raises(ValueError, match=message):
        nearest_estimate.estimate(nearest, 0, force, observed)


def test_ssd_estimate_of_an_untrained_object_is_a_failure():
    result = ssd_estimate.estimate(plane_ssd(), 3, np.zeros(3), plane_points(0.0))
    assert isinstance(result, methods.ReconstructionFailure) and "object 3" in result.reason


class OracleEstimator:
    """A stand-in method: its estimate is the known sphere of (object, force), grown by OFFSET."""

    def __init__(self, name: str):
        self.name, self.presets = name, []

    def fit(self, train, out_dir, preset="cpu", seed=0, fresh=False, progress=True, **options):
        self.presets.append(preset)
        return self.load(out_dir)

    def load(self, run_dir):
        return TrainedModel(self.name, params={}, config=None, num_params=7, train_seconds=1.5, epochs=2,
                            out_dir=str(run_dir))

    def estimate(self, model, object_id, force, observed):
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.4 + 0.1 * object_id + OFFSET)
        return mesh.apply_translation(0.05 * np.asarray(force, np.float64))


def test_state_estimation_experiment_scores_every_level(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    scenes = []
    for obj in range(2):
        scenes.append(make_sphere_scene(obj, None, np.zeros(3), rng, num_surface=1000))
        scenes += [make_sphere_scene(obj, obj * 4 + j, f, rng, num_surface=1000)
                   for j, f in enumerate(make_forces(4, rng))]
    data = save(Dataset(tuple(scenes)), tmp_path / "spheres.npz")
    oracles = {name: OracleEstimator(name) for name in ("ssd", "nearest")}
    monkeypatch.setattr(state_estimation.methods, "get", lambda name: oracles[name])
    monkeypatch.setattr(state_estimation, "SSD_TRAINING_OVERRIDES", {"template_radius": 0.3})
    out = tmp_path / "out"
    argv = ["--preset", "smoke", "--data", str(data), "--out", str(out), "--quiet"]
    document = state_estimation.main(argv + ["--method", "ssd"])
    document = state_estimation.main(argv + ["--method", "nearest"])  # keeps SSD's entry of the same run
    assert set(document["methods"]) == {"ssd", "nearest"}
    # SSD trains with the smoke preset but the experiment's template; the other methods with their preset
    assert oracles["ssd"].presets == [dataclasses.replace(ssd_configs.preset("smoke"), template_radius=0.3)]
    assert oracles["nearest"].presets == ["smoke"]
    assert document["methods"]["ssd"]["training_overrides"] == {"template_radius": 0.3}
    assert "training_overrides" not in document["methods"]["nearest"]
    assert document == json.loads((out / common.METRICS_FILE).read_text())
    for entry in document["methods"].values():
        assert set(entry["visibility"]) == set(partial.VISIBILITY_LEVELS)
        for level, summary in entry["visibility"].items():
            rows = [e for e in entry["per_scene"] if e["visibility"] == level]
            assert len(rows) == summary["num_scenes"] == document["num_test_scenes"] == 2
            assert OFFSET**2 * 1e3 <= summary["cd_mean"] < 1.3 * OFFSET**2 * 1e3
            assert summary["seconds_median"] > 0
    assert len(document["figures"]) == 2 * len(partial.VISIBILITY_LEVELS)  # the smoke preset's 2 scenes
    assert all((out / figure).exists() for figure in document["figures"])
    table = (out / common.TABLE_FILE).read_text()
    assert "occluded visibility" in table and "Nearest scene" in table
    page = report.build_report(tmp_path)
    assert "## State estimation, random split (`out`)" in page
    cd = document["methods"]["nearest"]["visibility"]["occluded"]["cd_mean"]
    assert f"| Nearest scene | {cd:.4f}" in page.split("## State estimation")[1]
    with pytest.raises(common.OutputConflictError, match="--fresh"):
        state_estimation.main(argv + ["--method", "ssd", "--noise", "0.01"])


class HandSetMethod:
    """A method whose fit returns a hand-set planar model (object 0 trained); the rest is its own."""

    def __init__(self, module, trained):
        self.module, self.trained = module, trained

    def fit(self, train, out_dir, preset="cpu", seed=0, fresh=False, progress=True, **options):
        assert {s.object_id for s in train} == {0}  # the base run never sees the target
        return self.trained()

    def reconstruct(self, model, scenes):
        return self.module.reconstruct(model, scenes)


def planes_data(path):
    """Objects 0 and 1 as the planes z = 0.1 and z = 0.25, each nominal and with 4 deformations."""
    scenes = [plane_scene(obj, None, height) for obj, height in ((0, 0.1), (1, 0.25))]
    scenes += [plane_scene(obj, obj * 10 + j, height) for obj, height in ((0, 0.1), (1, 0.25)) for j in range(4)]
    return scenes, save(Dataset(tuple(scenes)), path)


def test_object_gen_adapt_fits_the_target_without_retraining(tmp_path, monkeypatch):
    scenes, data = planes_data(tmp_path / "planes.npz")
    plane = HandSetMethod(methods.get("ssd"), lambda: plane_ssd(height_from="object code"))
    monkeypatch.setattr(adaptation.methods, "get", lambda name: plane)
    # fewer and shorter candidates than the experiment's, of each kind: the code alone, every
    # parameter, the force encoder frozen, the code and the networks at once
    monkeypatch.setattr(adaptation, "CANDIDATES", (
        AdaptConfig(), AdaptConfig(finetune_steps=20, finetune_lr=1e-5),
        AdaptConfig(finetune_steps=20, finetune_lr=1e-4, finetune_parts=adaptation.NO_FORCE_ENCODER),
        AdaptConfig(code_steps=0, finetune_steps=300, finetune_lr=1e-6, finetune_code_lr=1e-2)))
    out = tmp_path / "k2"
    (document,) = object_gen.main(["--k", "2", "--target", "1", "--adapt", "--preset", "smoke", "--data", str(data),
                                   "--out", str(out), "--quiet"])
    assert document == json.loads((tmp_path / "k2_adapt" / common.METRICS_FILE).read_text())
    entry = document["methods"]["ssd"]
    assert entry["num_scenes"] == document["num_test_scenes"] == 2 and entry["num_failures"] == 0
    # the disc it renders on z = 0.25 against the square test surfaces; a plane 0.05 off would add 2.5 alone,
    # the base object's height (0.1) 22.5
    assert entry["cd_mean"] < 0.05**2 * 1e3
    validation = document["adaptation"]["validation"]  # chosen on the last deformed training scene
    tested = {s.label for s in scenes if (s.object_id, s.deform_id) in
              {(e["object_id"], e["deform_id"]) for e in entry["per_scene"]}}
    target_deformed = {s.label for s in scenes if s.object_id == 1 and not s.is_nominal}
    assert validation["held_out"] in target_deformed - tested  # a training scene, never a test one
    assert len(validation["candidates"]) == len(adaptation.CANDIDATES)
    assert all(candidate["seconds"] > 0 for candidate in validation["candidates"])
    best = min(validation["candidates"], key=lambda c: c["validation_cd"])
    assert document["adaptation"]["adapt_config"] == best["config"]
    assert document["adaptation"]["retraining"] is None  # no retrained run of the split in --out
    assert "not run" in (tmp_path / "k2_adapt" / common.TABLE_FILE).read_text()
    row = next(line for line in report.build_report(tmp_path).splitlines() if line.startswith("| SSD | 1 | 2 |"))
    cells = [cell.strip() for cell in row.split("|")]
    chosen = document["adaptation"]["adapt_config"]
    parts = {("alpha", "force", "hyper", "od"): "",
             ("alpha", "hyper", "od"): " (every parameter but the force encoder)"}
    if not chosen["finetune_steps"]:
        fitted = "code only"
    elif chosen["finetune_code_lr"] is not None:
        fitted = (f"code and networks, {chosen['finetune_steps']} joint steps at {chosen['finetune_lr']:g} "
                  f"(code at {chosen['finetune_code_lr']:g})")
    else:
        fitted = (f"code, then {chosen['finetune_steps']} fine-tuning steps at {chosen['finetune_lr']:g}"
                  f"{parts[tuple(chosen['finetune_parts'])]}")
    assert cells[4] == fitted and cells[5].startswith(f"{entry['cd_mean']:.4g}") and "not run" in row


def octahedron_virdo():
    """The hand-set VIRDO of tests/virdo/test_reconstruct.py (an octahedron, whatever the code; shifted
    under any force) with object 0 trained: every scene it reconstructs is a closed mesh."""
    return dataclasses.replace(octahedron_model(), extras={"trained_objects": frozenset({0})})


def test_object_gen_adapt_fits_virdos_code_beside_ssds(tmp_path, monkeypatch):
    _, data = planes_data(tmp_path / "planes.npz")
    octahedron = HandSetMethod(methods.get("virdo"), octahedron_virdo)
    monkeypatch.setattr(adaptation.methods, "get", lambda name: octahedron)
    (document,) = object_gen.main(["--k", "2", "--target", "1", "--adapt", "--method", "virdo", "--preset", "smoke",
                                   "--data", str(data), "--out", str(tmp_path / "k2"), "--quiet"])
    assert document == json.loads((tmp_path / "k2_adapt_virdo" / common.METRICS_FILE).read_text())
    assert list(document["methods"]) == ["virdo"] and not (tmp_path / "k2_adapt").exists()
    entry = document["methods"]["virdo"]
    assert entry["num_scenes"] == document["num_test_scenes"] == 2 and entry["num_failures"] == 0
    facts = document["adaptation"]
    assert facts["adapt_config"] == {"code_steps": 300, "code_lr": 0.01, "seed": 0}  # the code alone
    assert facts["validation"]["candidates"] == [] and facts["retraining"] is None
    assert entry["run_dir"] == str(Path("..") / "adapt_base_target1" / "runs" / "virdo")
    row = next(line for line in report.build_report(tmp_path).splitlines() if line.startswith("| VIRDO | 1 | 2 |"))
    assert "| code only |" in row and "k2_adapt_virdo" in row


def test_object_gen_adapt_refuses_the_lookup():
    with pytest.raises(SystemExit):
        object_gen.main(["--k", "2", "--adapt", "--method", "nearest", "--preset", "smoke"])
