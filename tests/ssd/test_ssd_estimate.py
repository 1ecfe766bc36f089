"""SSD's state estimate, its two strategies, on a hand-set SSD whose answers are known.

``plane_ssd``'s field OD is exactly the closest-point map onto the plane z = c_0 (c the contact code):

* ``template``: observations on the plane z = h must be explained by c_0 = h, and the mesh lies on it;
  it retrieves nothing, whatever scenes the run keeps.
* ``anchored``: the retrieved training plane moves to the observed one (each point to its closest point
  there), stays put under a heavy move weight, and is the plane the observations lie on; without a
  record of the object it answers as ``template`` does.
"""

from __future__ import annotations

import dataclasses
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from ssd_jax import methods
from ssd_jax.methods import TrainedModel
from ssd_jax.retrieval import SceneRecords
from ssd_jax.ssd.template import cylinder_template
from ssd_jax.ssd import config as ssd_configs
from ssd_jax.ssd import model as ssd_model
from tests.helpers import plane_points

ssd_estimate = importlib.import_module("ssd_jax.ssd.estimate")
BAD_OBSERVATIONS = [  # (force, observed points, what the refusal says): every method's estimate refuses them
    (np.array([np.nan, 0, 0]), plane_points(0.0), "3 finite numbers"),
    (np.zeros(2), plane_points(0.0), "3 finite numbers"),
    (np.zeros(3), np.zeros((0, 3)), "non-empty"),
    (np.zeros(3), np.zeros((5, 2)), "non-empty"),
    (np.zeros(3), np.full((4, 3), np.inf), "4 of 4 have a non-finite"),
]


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
                        extras={"trivial_contacts": {0: patch}, "trained_objects": frozenset({0}),
                                "templates": {0: cylinder_template(config.template_vertices, config.template_radius,
                                                                   config.template_height)}})


def plane_heights(model: TrainedModel, patches: np.ndarray) -> np.ndarray:
    """(K,) the plane heights h = c_0 that ``plane_ssd``'s field gives K contact patches (K, P, 3)."""
    return np.asarray(ssd_estimate.contact_codes(model.params, jnp.asarray(patches, jnp.float32)))[:, 0]


def plane_records(contacts: list[np.ndarray], heights: list[float]) -> SceneRecords:
    """Records of object 0's planes: scene i is the plane z = heights[i] (its kept points a 100 x 100
    grid of [-0.4, 0.4]^2, as many as a run keeps), deformed by contacts[i] (P, 3) under the force (1, 0, 0)."""
    grid = np.stack(np.meshgrid(np.linspace(-0.4, 0.4, 100), np.linspace(-0.4, 0.4, 100)), -1).reshape(-1, 2)
    surface = np.stack([np.column_stack([grid, np.full(len(grid), h)]) for h in heights]).astype(np.float32)
    count = len(contacts)
    return SceneRecords(object_id=np.zeros(count, np.int64), deform_id=np.arange(count, dtype=np.int64),
                        surface=surface, normals=np.tile(np.float32([0, 0, 1]), (count, len(grid), 1)),
                        force=np.tile(np.float32([1, 0, 0]), (count, 1)), contact=np.stack(contacts).astype(np.float32),
                        contact_mask=np.ones((count, len(contacts[0])), bool))


def with_records(model: TrainedModel, records: SceneRecords) -> TrainedModel:
    return dataclasses.replace(model, extras={**model.extras, "scene_memory": records})


def anchored_plane_case() -> tuple[TrainedModel, float, float]:
    """``plane_ssd`` with the record of one plane at the height its own contact gives; (model, the anchor's
    height, the nominal patch's height), the two far apart."""
    model = plane_ssd()
    contact = np.random.default_rng(5).uniform(-0.3, 0.3, (12, 3)).astype(np.float32)
    anchor_height, nominal_height = plane_heights(model, np.stack([contact, model.extras["trivial_contacts"][0]]))
    assert abs(anchor_height - nominal_height) > 0.05 and max(abs(anchor_height), abs(nominal_height)) < 1.5
    return with_records(model, plane_records([contact], [anchor_height])), anchor_height, nominal_height


def test_plane_field_is_the_closest_point_map_of_its_code():
    model = plane_ssd()
    points = np.random.default_rng(2).uniform(-1, 1, (50, 3)).astype(np.float32)
    codes = jnp.array([[0.3, 0.0, 0.0, 0.0], [-0.2, 0.5, 0.1, 0.0]])
    losses = jax.jit(ssd_estimate.fixed_point_losses)(model.params, jnp.int32(0), jnp.zeros(3), points, codes)
    expected = [np.mean((points[:, 2] - h) ** 2) for h in (0.3, -0.2)]
    np.testing.assert_allclose(losses, expected, rtol=1e-5)


def test_template_strategy_recovers_the_code_of_the_observed_plane():
    config = ssd_estimate.EstimateConfig(candidates=1, refine_iterations=300, refine_top=1, learning_rate=0.05,
                                         observed_points=128)
    mesh = ssd_estimate.estimate(plane_ssd(), 0, np.array([1.0, 0.0, 0.0]), plane_points(0.3), "template", config)
    assert isinstance(mesh, trimesh.Trimesh)
    np.testing.assert_allclose(mesh.vertices[:, 2], 0.3, atol=0.01)


def test_candidate_search_keeps_the_best_fitting_patch():
    model = plane_ssd()
    observed = plane_points(0.05)
    one = ssd_estimate.estimate(model, 0, np.zeros(3), observed, "template", ssd_estimate.EstimateConfig(candidates=1))
    many = ssd_estimate.estimate(model, 0, np.zeros(3), observed, "template",
                                 ssd_estimate.EstimateConfig(candidates=32))
    residual = lambda mesh: np.mean((mesh.vertices[:, 2] - 0.05) ** 2)  # noqa: E731
    assert residual(many) <= residual(one)  # the nominal patch is one of the 32 candidates


def test_anchored_estimate_moves_the_anchor_to_the_closest_points_of_the_observed_plane():
    model, _, nominal_height = anchored_plane_case()
    anchor = model.extras["scene_memory"].surface[0]
    answer = ssd_estimate.estimate(model, 0, np.array([1.0, 0.0, 0.0]), plane_points(nominal_height),
                                   config=ssd_estimate.EstimateConfig(candidates=1))  # the nominal patch alone
    assert isinstance(answer, methods.SurfacePoints)
    np.testing.assert_allclose(answer.points[:, 2], nominal_height, atol=1e-5)  # on the observed plane
    np.testing.assert_allclose(answer.points[:, :2], anchor[:, :2], atol=1e-6)  # each point's closest one


def test_anchored_estimate_under_a_heavy_move_weight_keeps_the_anchor():
    model, anchor_height, nominal_height = anchored_plane_case()
    config = ssd_estimate.EstimateConfig(candidates=1, deformation_weight=1e6)
    answer = ssd_estimate.estimate(model, 0, np.array([1.0, 0.0, 0.0]), plane_points(nominal_height),
                                   "anchored", config)
    np.testing.assert_allclose(answer.points, model.extras["scene_memory"].surface[0], atol=1e-5)


def test_anchored_estimate_starts_from_the_scene_the_observations_lie_on():
    model = plane_ssd()
    contacts = [np.random.default_rng(seed).uniform(-0.3, 0.3, (12, 3)).astype(np.float32) for seed in (1, 2, 3)]
    heights = [-0.3, 0.0, 0.3]  # the planes need not be where their contacts' codes put them
    model = with_records(model, plane_records(contacts, heights))
    config = ssd_estimate.EstimateConfig(deformation_weight=1e6)  # no move: the anchor itself answers
    for height in heights:
        answer = ssd_estimate.estimate(model, 0, np.array([1.0, 0.0, 0.0]), plane_points(height), config=config)
        np.testing.assert_allclose(answer.points[:, 2], height, atol=1e-5)


def test_template_strategy_and_an_object_without_records_give_the_template_mesh():
    model, anchor_height, _ = anchored_plane_case()
    records = model.extras["scene_memory"]
    other_object = with_records(model, dataclasses.replace(records, object_id=np.ones_like(records.object_id)))
    config = ssd_estimate.EstimateConfig(candidates=1)
    template = ssd_estimate.estimate(model, 0, np.zeros(3), plane_points(0.1), "template", config)
    for case in (other_object, dataclasses.replace(model, extras={**model.extras, "scene_memory": None})):
        fallback = ssd_estimate.estimate(case, 0, np.zeros(3), plane_points(0.1), "anchored", config)
        assert isinstance(fallback, trimesh.Trimesh) and fallback.is_watertight
        np.testing.assert_allclose(fallback.vertices, template.vertices)
    assert isinstance(template, trimesh.Trimesh) and template.is_watertight
    assert set(methods.get("ssd").ESTIMATE_STRATEGIES) == {"anchored", "template"}


def test_an_unknown_strategy_is_refused():
    with pytest.raises(ValueError, match="unknown SSD estimate strategy 'best_fit'"):
        ssd_estimate.estimate(plane_ssd(), 0, np.zeros(3), plane_points(0.0), "best_fit")


@pytest.mark.parametrize("force, observed, message", BAD_OBSERVATIONS)
def test_a_bad_observation_is_refused(force, observed, message):
    with pytest.raises(ValueError, match=message):
        ssd_estimate.estimate(plane_ssd(), 0, force, observed)


def test_estimate_of_an_untrained_object_is_a_failure():
    result = ssd_estimate.estimate(plane_ssd(), 3, np.zeros(3), plane_points(0.0))
    assert isinstance(result, methods.ReconstructionFailure) and "object 3" in result.reason
