"""VIRDO's loss terms against values computed by hand on a tiny case.

The networks are set by hand (``tests.virdo.handmade``): the object SDF is
exactly f(x) = n.x - c, the displacement exactly d(x) = A x + t, the contact
code a fixed vector and the force code [contact code, force] @ K + b. So the
predicted SDF, its gradient (n, or (I + A)^T n through the deformation), the
warped points and the codes are known in closed form, and every term is
computed below with numpy in float64 from DESIGN.md's description of VIRDO's
losses: on-surface |sdf|; off-surface L1 of the clipped SDF; 1 - cosine of
the gradient with the GT normal on the surface, each a mean over all the
step's real points; mean squares of the generated weights and of the codes;
Chamfer (sum of both one-way means) of warped on-surface points to the
nominal on-surface points; and ||d|| over the scene. Padded rows hold
garbage that must not count. Each case also runs with a bound on the rows
that hold the surface points (``SceneBatch.surface_rows``), which must give
the same terms.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from ssd_jax.virdo.data import SceneBatch
from ssd_jax.virdo.loss import main_loss, pretrain_loss
from tests.virdo.handmade import CONFIG, affine_layers, handmade_params, plane_sdf_layers

WEIGHTS = {"k_sdf": 2.0, "k_inter": 3.0, "sdf_clip": 0.3, "k_normal": 5.0, "k_hypo": 7.0,
           "k_emb": 11.0}
K_CD = 13.0
LOSS_CONFIG = dataclasses.replace(
    CONFIG, pretrain=dataclasses.replace(CONFIG.pretrain, **WEIGHTS),
    main=dataclasses.replace(CONFIG.main, k_cd=K_CD),
)
NORMAL = np.array([1.2, -0.4, 0.9])  # not unit: the cosine must normalise the gradient
OFFSET = 0.1
MATRIX = np.array([[0.10, -0.20, 0.05], [0.30, 0.00, -0.10], [0.00, 0.15, 0.20]])
SHIFT = np.array([0.05, -0.10, 0.02])
OBJECT_CODES = np.array([[0.1, -0.2, 0.3, 0.0, 0.05, -0.4], [0.2, 0.2, -0.1, 0.3, -0.3, 0.1]])
CONTACT_CODE = np.array([0.5, 0.0, 1.5, 0.25])
FORCE = np.array([0.7, -1.1, 0.4])
FORCE_KERNEL = np.random.default_rng(5).normal(size=(7, 12)) * 0.3
FORCE_BIAS = np.linspace(-0.5, 0.5, 12)
REAL, PADDED = 12, 3
ON = 5  # the first ON real points are on the surface (gt sdf exactly 0)
GT_OFF = np.array([0.5, -0.7, 0.1, -0.2, 0.45, 0.05, -0.35])  # beyond and within the clip 0.3
SCENE_POINTS = 20.0  # the scene has 20 query points, the step drew 12 of them


def params():
    return handmade_params(OBJECT_CODES, plane_sdf_layers(NORMAL, OFFSET),
                           affine_layers(MATRIX, SHIFT), CONTACT_CODE, FORCE_KERNEL, FORCE_BIAS)


def scene_batch(surface_rows: int | None = None) -> tuple[SceneBatch, dict]:
    """The batch (object 1) and its real arrays in float64; ``surface_rows`` as in ``SceneBatch``
    (the first ON rows are the on-surface ones, so any bound from ON on is true)."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.9, 0.9, (REAL, 3))
    sdf = np.concatenate([np.zeros(ON), GT_OFF])
    normals = rng.normal(size=(REAL, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    nominal = rng.uniform(-0.8, 0.8, (8, 3))
    nominal_mask = np.array([True] * 6 + [False] * 2)
    contact = rng.uniform(-0.5, 0.5, (4, 3))
    garbage = np.full((PADDED, 3), 50.0)
    batch = SceneBatch(
        points=jnp.asarray(np.concatenate([points, garbage]), jnp.float32),
        sdf=jnp.asarray(np.concatenate([sdf, np.zeros(PADDED)]), jnp.float32),
        normals=jnp.asarray(np.concatenate([normals, garbage]), jnp.float32),
        mask=jnp.asarray(np.arange(REAL + PADDED) < REAL),
        scene_points=jnp.float32(SCENE_POINTS),
        contact=jnp.asarray(contact, jnp.float32),
        contact_mask=jnp.asarray([True, True, True, False]),
        force=jnp.asarray(FORCE, jnp.float32),
        object_index=jnp.int32(1),
        nominal_points=jnp.asarray(nominal, jnp.float32),
        nominal_mask=jnp.asarray(nominal_mask),
        surface_rows=surface_rows,
    )
    return batch, {"points": points, "sdf": sdf, "normals": normals,
                   "nominal": nominal[nominal_mask]}


def sdf_terms_by_hand(pred: np.ndarray, gradient: np.ndarray, real: dict) -> dict:
    """The three SDF terms for predictions ``pred`` (REAL,) with one gradient (3,) everywhere."""
    on = real["sdf"] == 0.0
    clip = WEIGHTS["sdf_clip"]
    inter = np.abs(np.clip(real["sdf"], -clip, clip) - np.clip(pred, -clip, clip))[~on]
    cosine = real["normals"][on] @ gradient / np.linalg.norm(gradient)
    return {
        "loss/sdf": WEIGHTS["k_sdf"] * np.abs(pred[on]).sum() / REAL,
        "loss/inter": WEIGHTS["k_inter"] * inter.sum() / REAL,
        "loss/normal": WEIGHTS["k_normal"] * (1.0 - cosine).sum() / REAL,
    }


def mean_square(layers: list[dict]) -> float:
    values = np.concatenate([np.ravel(t) for layer in layers for t in layer.values()])
    return float(np.mean(values**2))


def check(stats: dict, loss, expected: dict) -> None:
    for name, value in expected.items():
        assert float(stats[name]) == pytest.approx(value, rel=2e-5, abs=1e-7), name
    assert set(stats) == set(expected) | {"loss/total"}
    assert float(loss) == pytest.approx(sum(expected.values()), rel=2e-5)
    assert float(stats["loss/total"]) == float(loss)


SURFACE_ROWS = [None, ON, ON + 2]  # every row may be on the surface; exactly the ON rows; more


@pytest.mark.parametrize("surface_rows", SURFACE_ROWS)
def test_pretraining_terms_by_hand(surface_rows):
    batch, real = scene_batch(surface_rows)
    pred = real["points"] @ NORMAL - OFFSET
    assert np.all(np.abs(pred[:ON]) > 1e-3)  # off the ReLU kink: the gradient is NORMAL there
    assert np.any(np.abs(pred[ON:]) > 0.3) and np.any(np.abs(pred[ON:]) < 0.3)  # both clip sides
    expected = sdf_terms_by_hand(pred, NORMAL, real)
    expected["loss/hypo"] = WEIGHTS["k_hypo"] * mean_square(plane_sdf_layers(NORMAL, OFFSET))
    expected["loss/emb"] = WEIGHTS["k_emb"] * np.mean(OBJECT_CODES[1] ** 2)
    p = params()
    loss, stats = pretrain_loss({k: p[k] for k in ("object_codes", "object_net")}, {}, batch,
                                LOSS_CONFIG)
    check(stats, loss, expected)


@pytest.mark.parametrize("surface_rows", SURFACE_ROWS)
def test_main_stage_terms_by_hand(surface_rows):
    batch, real = scene_batch(surface_rows)
    displacement = real["points"] @ MATRIX.T + SHIFT
    warped = real["points"] + displacement
    pred = warped @ NORMAL - OFFSET
    gradient = (np.eye(3) + MATRIX).T @ NORMAL  # d/dx of n.(x + A x + t) - c
    assert np.all(np.abs(real["points"]) > 1e-3) and np.all(np.abs(pred[:ON]) > 1e-3)
    expected = sdf_terms_by_hand(pred, gradient, real)

    surface = warped[:ON]
    distances = ((surface[:, None, :] - real["nominal"][None, :, :]) ** 2).sum(-1)
    expected["loss/cd"] = K_CD * (distances.min(1).mean() + distances.min(0).mean())
    expected["loss/disp"] = np.sqrt(SCENE_POINTS / REAL * (displacement**2).sum())
    expected["loss/hypo"] = WEIGHTS["k_hypo"] * (
        mean_square(affine_layers(MATRIX, SHIFT)) + mean_square(plane_sdf_layers(NORMAL, OFFSET))
    )
    force_code = np.concatenate([CONTACT_CODE, FORCE]) @ FORCE_KERNEL + FORCE_BIAS
    expected["loss/emb"] = WEIGHTS["k_emb"] * (
        np.mean(force_code**2) + np.mean(OBJECT_CODES[1] ** 2) + np.mean(CONTACT_CODE**2)
    )
    p = params()
    trainable = {k: p[k] for k in ("force_net", "deform_net")}
    frozen = {k: p[k] for k in ("object_codes", "object_net")}
    loss, stats = main_loss(trainable, frozen, batch, LOSS_CONFIG)
    check(stats, loss, expected)
