"""Command line of SSD: train on a split, render a shape under a force, evaluate a run.

    python -m ssd_jax train --data PATH --split NAME --out RUN [--preset cpu] [--option k=v ...]
    python -m ssd_jax render --run RUN --object I --force FX,FY,FZ [--contact FILE] --out mesh.ply
    python -m ssd_jax evaluate --run RUN [--points N]

``train`` records the data path and split in ``RUN/cli.json`` so that
``evaluate`` scores the split's test scenes (Chamfer x 1e3, nominal and
deformed apart) and writes ``RUN/metrics.json``. Without ``--data`` the
simulator's ``paper`` dataset is used (generated and cached on first use).
``--contact`` is a ``.npy`` (C, 3) array or a text file of C rows "x y z" in
the normalised frame; without it the object's nominal contact patch is used.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ssd_jax.evaluate import EVAL_SURFACE_POINTS
from ssd_jax.ssd.config import PRESETS

CLI_FILE = "cli.json"


def _parse_option(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"split option {text!r} is not of the form key=value")
    key, value = text.split("=", 1)
    try:
        return key, int(value)
    except ValueError:
        return key, value


def _parse_force(text: str) -> np.ndarray:
    try:
        force = np.array([float(v) for v in text.split(",")], np.float32)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--force {text!r}: expected three numbers FX,FY,FZ") from None
    if force.shape != (3,) or not np.all(np.isfinite(force)):
        raise argparse.ArgumentTypeError(f"--force {text!r}: expected three finite numbers FX,FY,FZ")
    return force


def _load_contact(path: Path) -> np.ndarray:
    contact = np.load(path) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    contact = np.asarray(contact, np.float32)
    if contact.ndim != 2 or contact.shape[1] != 3 or len(contact) == 0:
        raise SystemExit(f"{path}: contact points must be a non-empty (C, 3) array, got {contact.shape}")
    if not np.all(np.isfinite(contact)):
        raise SystemExit(f"{path}: contact points hold NaN/inf values")
    return contact


def _dataset(data: str | None):
    from ssd_jax.data import load

    if data is None:
        from ssd_jax.sim import default_dataset_path

        data = str(default_dataset_path("paper"))
    return load(data), str(Path(data).resolve())


def command_train(args: argparse.Namespace) -> None:
    from ssd_jax import ssd
    from ssd_jax.data import splits

    dataset, data_path = _dataset(args.data)
    options = dict(args.option)
    split = splits.make(args.split, dataset, **options)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / CLI_FILE).write_text(json.dumps(
        {"data": data_path, "split": args.split, "options": options}, indent=2) + "\n")
    model = ssd.fit(split.train, out, preset=args.preset, seed=args.seed, fresh=args.fresh)
    print(f"trained {model.epochs} epochs on {len(split.train)} scenes in {model.train_seconds:.1f} s "
          f"({model.num_params:,} parameters); run: {out}")


def command_render(args: argparse.Namespace) -> None:
    from ssd_jax import render
    from ssd_jax.ssd import render_shapes
    from ssd_jax.ssd.train import load_run

    run = load_run(args.run)
    if not 0 <= args.object < run.num_objects:
        raise SystemExit(f"--object {args.object}: the run has codes for objects 0..{run.num_objects - 1}")
    if args.contact is not None:
        contact = _load_contact(Path(args.contact))
    elif args.object in run.trivial_contacts:
        contact = run.trivial_contacts[args.object]
    else:
        raise SystemExit(f"object {args.object} has no nominal contact patch in the run; pass --contact")
    render_shapes(run.params, run.config, [args.object], [contact], [args.force])  # compile
    start = time.perf_counter()
    vertices = render_shapes(run.params, run.config, [args.object], [contact], [args.force])[0]
    milliseconds = 1e3 * (time.perf_counter() - start)
    template = render.cylinder_template(
        run.config.template_vertices, run.config.template_radius, run.config.template_height
    )
    mesh = render.to_mesh(vertices, template)
    path = render.export_ply(mesh, args.out)
    print(f"{path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight "
          f"{mesh.is_watertight}, rendered in {milliseconds:.1f} ms")


def command_evaluate(args: argparse.Namespace) -> None:
    from ssd_jax import evaluate, ssd
    from ssd_jax.data import splits
    from ssd_jax.ssd.train import load_run

    run_dir = Path(args.run)
    cli_path = run_dir / CLI_FILE
    if not cli_path.exists():
        raise SystemExit(f"{cli_path}: missing; was {run_dir} trained with 'python -m ssd_jax train'?")
    recorded = json.loads(cli_path.read_text())
    dataset, _ = _dataset(recorded["data"])
    split = splits.make(recorded["split"], dataset, **recorded["options"])
    model = ssd._trained_model(load_run(run_dir))
    metrics = evaluate.evaluate_run(model, ssd.reconstruct, split.test.scenes, num_points=args.points)
    metrics = {"method": "ssd", "split": recorded["split"], "data": recorded["data"], **metrics}
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    for group in ("nominal", "deformed"):
        entry = metrics[group]
        if entry["count"]:
            print(f"{group:9s} {entry['cd_mean']:.4f} +- {entry['cd_std']:.4f} ({entry['count']} scenes)")
    print(f"all       {metrics['cd_mean']:.4f} +- {metrics['cd_std']:.4f} ({metrics['units']}, "
          f"{args.points} points per mesh); failures: {len(metrics['failures'])}; "
          f"written {run_dir / 'metrics.json'}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m ssd_jax", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train SSD on a split of a dataset")
    train.add_argument("--data", help="dataset .npz or VIRDO pickle (default: simulated 'paper')")
    train.add_argument("--split", default="known", help="split name (ssd_jax.data.splits)")
    train.add_argument("--option", action="append", type=_parse_option, default=[],
                       metavar="KEY=VALUE", help="split option, e.g. target=2 or k=3")
    train.add_argument("--out", required=True, help="run directory")
    train.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--fresh", action="store_true", help="discard a run found in --out")
    train.set_defaults(handler=command_train)

    render = commands.add_parser("render", help="render a watertight mesh of an object under a force")
    render.add_argument("--run", required=True)
    render.add_argument("--object", type=int, required=True)
    render.add_argument("--force", type=_parse_force, required=True, metavar="FX,FY,FZ")
    render.add_argument("--contact", help=".npy or text file of (C, 3) contact points")
    render.add_argument("--out", required=True, help="output .ply")
    render.set_defaults(handler=command_render)

    evaluate = commands.add_parser("evaluate", help="Chamfer x 1e3 of a run on its split's test scenes")
    evaluate.add_argument("--run", required=True)
    evaluate.add_argument("--points", type=int, default=EVAL_SURFACE_POINTS, help="points sampled per mesh")
    evaluate.set_defaults(handler=command_evaluate)

    args = parser.parse_args(argv)
    args.handler(args)


if __name__ == "__main__":
    main(sys.argv[1:])
