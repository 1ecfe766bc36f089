"""VIRDO pretraining probe: does the object SDF grow a slope and a sign change near the surface?

Runs VIRDO's stage 1 (``ssd_jax.virdo``, preset ``cpu`` unless told otherwise)
on the nominal scenes of a dataset with a chosen on-surface weight ``k_sdf``,
optionally ramped geometrically from ``--k-sdf-start`` to ``--k-sdf`` over the
run, and every ``--every`` epochs records, per object, on the scene's own
query points:

    surface_slope    median |grad f| over the on-surface points (1 for a true SDF)
    inside_negative  fraction of the interior points (gt sdf < 0) where f < 0 (1 for a true SDF)

with the block's mean loss terms. At the end each nominal shape is meshed as
the experiments mesh it and scored (Chamfer x 1e3) or reported as a failure.
This is the measurement behind the ``cpu`` preset's on-surface weight:

    python -m experiments.virdo_probe --k-sdf 6e6 --epochs 300
    python -m experiments.virdo_probe --k-sdf 3e3 --epochs 300
    python -m experiments.virdo_probe --k-sdf-start 3e3 --k-sdf 6e6 --epochs 250

Writes ``results/virdo_probe/<tag>/metrics.json`` by default: ``config`` (the
stage the probe runs, ``PretrainConfig``'s fields, ``k_sdf`` the final weight),
``render`` (``RenderConfig``'s fields), ``preset``, ``seed``, ``k_sdf_start``,
``records``, ``meshes`` and ``wall_seconds``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from experiments import cli, common
from ssd_jax import training
from ssd_jax.data import Dataset, Scene, load
from ssd_jax.io import write_text
from ssd_jax.methods import ReconstructionFailure
from ssd_jax.scoring import chamfer_x1e3
from ssd_jax.virdo import configs, model
from ssd_jax.virdo.config import VirdoConfig
from ssd_jax.virdo.data import pack, scene_batch
from ssd_jax.virdo.loss import pretrain_loss, value_and_point_gradient
from ssd_jax.virdo.reconstruct import render_nominal
from ssd_jax.virdo.train import PRETRAIN_PARTS


def surface_stats(sdf_values: np.ndarray, gradients: np.ndarray, scene: Scene) -> dict:
    """The probe's two numbers for one scene: predicted sdf (M,), its gradients (M, 3)."""
    on = scene.on_surface
    inside = scene.sdf < 0
    return {
        "surface_slope": float(np.median(np.linalg.norm(gradients[on], axis=-1))),
        "inside_negative": float(np.mean(sdf_values[inside] < 0)) if inside.any() else float("nan"),
    }


def k_sdf_at(epoch: float, epochs: int, start: float | None, end: float) -> float:
    """On-surface weight at ``epoch``: ``end`` always, or geometric from ``start`` to ``end``."""
    if start is None or epochs <= 0:
        return end
    t = min(max(epoch / epochs, 0.0), 1.0)
    return float(start * (end / start) ** t)


def probe(scenes, config: VirdoConfig, every: int, k_sdf_start: float | None,
          progress: bool = True) -> tuple[list[dict], dict]:
    """Stage 1 on nominal ``scenes`` for ``config.pretrain.epochs`` epochs (seed ``config.seed``);
    returns (records every ``every`` epochs, trained params)."""
    epochs = config.pretrain.epochs
    params = model.fresh_params(config, Dataset(tuple(scenes)).num_objects)
    packed = pack(scenes)
    points_per_step, k_sdf_end = config.pretrain.points_per_step, config.pretrain.k_sdf

    def loss_fn(trainable, batch, rng):
        scene = scene_batch(batch["data"], None, batch["index"], rng, points_per_step)
        loss, stats = pretrain_loss(trainable, {}, scene, config)
        rescale = batch["k_sdf"] / k_sdf_end  # the sdf term is linear in its weight
        extra = (rescale - 1.0) * stats["loss/sdf"]
        return loss + extra, {**stats, "loss/sdf": stats["loss/sdf"] * rescale}

    optimizer = optax.adam(config.pretrain.lr)
    step_fn = training.make_train_step(loss_fn, optimizer)
    state = training.create_state({k: params[k] for k in PRETRAIN_PARTS}, optimizer, config.seed)

    @jax.jit
    def predict(trainable, points, object_index):
        layers = model.object_weights(trainable, trainable["object_codes"][object_index])
        return value_and_point_gradient(lambda x: model.sdf(layers, x), points)

    records, block = [], {}
    steps = epochs * len(scenes)
    for step in tqdm(range(steps), desc="virdo probe", disable=not progress):
        k_sdf = k_sdf_at(step / len(scenes), epochs, k_sdf_start, k_sdf_end)
        batch = {"data": packed, "index": jnp.int32(step % len(scenes)),
                 "k_sdf": jnp.float32(k_sdf)}
        state, stats = step_fn(state, batch)
        for name, value in stats.items():
            if name.startswith("loss/"):
                block.setdefault(name, []).append(float(value))
        epoch = (step + 1) / len(scenes)
        if (step + 1) % (every * len(scenes)) == 0 or step + 1 == steps:
            objects = {}
            for scene in scenes:
                values, gradients = predict(state.params, jnp.asarray(scene.points),
                                            scene.object_id)
                objects[scene.object_id] = surface_stats(np.asarray(values),
                                                         np.asarray(gradients), scene)
            records.append({"epoch": epoch, "k_sdf": k_sdf,
                            **{name: float(np.mean(v)) for name, v in block.items()},
                            "objects": objects})
            block = {}
    return records, {**params, **state.params}


def mesh_scores(scenes, config: VirdoConfig, params) -> dict:
    """Chamfer x 1e3 of each nominal mesh, or the failure's reason, by object id."""
    scores = {}
    for scene in scenes:
        mesh = render_nominal(params, scene.object_id, config.render)
        if isinstance(mesh, ReconstructionFailure):
            scores[scene.object_id] = {"failure": mesh.reason}
        else:
            scores[scene.object_id] = {"cd": chamfer_x1e3(mesh, scene)}
    return scores


def summary_line(record: dict) -> str:
    """One printed line per record: weight, normal term and per-object ranges of both numbers."""
    slopes = [o["surface_slope"] for o in record["objects"].values()]
    inside = [o["inside_negative"] for o in record["objects"].values()]
    return (f"epoch {record['epoch']:g}: k_sdf {record['k_sdf']:.3g}, normal term "
            f"{record.get('loss/normal', float('nan')):.2f}, surface slope (median) "
            f"{min(slopes):.2f}-{max(slopes):.2f}, interior negative "
            f"{min(inside):.2f}-{max(inside):.2f}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="dataset (.npz or VIRDO pickle); default: the cpu preset's")
    parser.add_argument("--preset", default="cpu", choices=sorted(configs.PRESETS))
    parser.add_argument("--k-sdf", type=float, required=True, help="on-surface weight (at the end)")
    parser.add_argument("--k-sdf-start", type=float, help="ramp the weight geometrically from this")
    parser.add_argument("--epochs", type=int, default=300)
    parser.add_argument("--every", type=int, default=50, help="epochs between records")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="output folder (default results/virdo_probe/<tag>)")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.epochs <= 0 or args.every <= 0:
        parser.error("--epochs and --every must be > 0")

    config = configs.preset(args.preset, seed=args.seed,
                            pretrain={"k_sdf": args.k_sdf, "epochs": args.epochs})
    data_path = args.data or common.default_data_path(common.EXPERIMENT_PRESETS["cpu"])
    scenes = [s for s in load(data_path).scenes if s.is_nominal]
    ramp = f"{args.k_sdf_start:g}-" if args.k_sdf_start else ""
    out = Path(args.out or f"results/virdo_probe/k_sdf_{ramp}{args.k_sdf:g}_{args.epochs}ep")

    started = time.perf_counter()
    records, params = probe(scenes, config, args.every, args.k_sdf_start, progress=not args.quiet)
    for record in records:
        print(summary_line(record))
    scores = mesh_scores(scenes, config, params)
    for object_id, score in scores.items():
        print(f"object {object_id}: " + (f"CD x1e3 {score['cd']:.4g}" if "cd" in score
                                        else f"failed: {score['failure']}"))
    document = {
        "experiment": "virdo_probe", "preset": args.preset, "data": str(data_path),
        "config": dataclasses.asdict(config.pretrain), "render": dataclasses.asdict(config.render),
        "epochs": args.epochs,
        "k_sdf_start": args.k_sdf_start, "seed": args.seed, "records": records,
        "meshes": scores, "wall_seconds": time.perf_counter() - started,
    }
    # NaN stays possible (an object without interior points), hence not io.write_json
    write_text(json.dumps(document, indent=2) + "\n", out / "metrics.json")
    print(f"wrote {out / 'metrics.json'}")


if __name__ == "__main__":
    cli.run(main)
