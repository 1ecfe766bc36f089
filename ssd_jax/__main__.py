"""Command line of every registered method: train on a split, render a shape, evaluate a run.

    python -m ssd_jax train --method ssd|virdo --data PATH --split NAME --out RUN
                            [--preset cpu] [--option k=v ...] [--seed N] [--fresh]
    python -m ssd_jax render --run RUN --object I --force FX,FY,FZ [--contact FILE] --out mesh.ply
    python -m ssd_jax evaluate --run RUN [--points N]

``train`` records the method, data path, split and its options in
``RUN/cli.json``; ``render`` and ``evaluate`` read the method from there.
``evaluate`` scores the split's test scenes (``ssd_jax.scoring``: Chamfer x
1e3, F-score, normal consistency; nominal and deformed apart) and writes
``RUN/metrics.json``. Without ``--data`` the simulator's ``paper`` dataset is
used (generated and cached on first use). ``--contact`` is a ``.npy`` (C, 3)
array or a text file of C rows "x y z" in the normalised frame; without it
the object's nominal contact is used.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ssd_jax import methods, scoring
from ssd_jax.io import export_mesh, write_json
from ssd_jax.viewer import command_view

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


def _recorded(run_dir: Path) -> dict:
    """The run's ``cli.json``: method, data, split, options."""
    cli_path = run_dir / CLI_FILE
    if not cli_path.exists():
        raise SystemExit(f"{cli_path}: missing; was {run_dir} trained with 'python -m ssd_jax train'?")
    return json.loads(cli_path.read_text())


def command_train(args: argparse.Namespace) -> None:
    from ssd_jax.data import splits

    method = methods.get(args.method)
    if args.preset not in method.PRESETS:
        raise SystemExit(f"--preset {args.preset!r}: method {args.method} has presets "
                         f"{', '.join(method.PRESETS)}")
    dataset, data_path = _dataset(args.data)
    options = dict(args.option)
    split = splits.make(args.split, dataset, **options)
    out = Path(args.out)
    write_json({"method": args.method, "data": data_path, "split": args.split, "options": options},
               out / CLI_FILE)
    model = method.fit(split.train, out, preset=args.preset, seed=args.seed, fresh=args.fresh)
    print(f"trained {args.method}: {model.epochs} epochs on {len(split.train)} scenes in "
          f"{model.train_seconds:.1f} s ({model.num_params:,} parameters); run: {out}")


def command_render(args: argparse.Namespace) -> None:
    run_dir = Path(args.run)
    method = methods.get(_recorded(run_dir)["method"])
    model = method.load(run_dir)
    contact = None if args.contact is None else _load_contact(Path(args.contact))
    method.render(model, args.object, contact, args.force)  # compile
    start = time.perf_counter()
    mesh = method.render(model, args.object, contact, args.force)
    milliseconds = 1e3 * (time.perf_counter() - start)
    if isinstance(mesh, methods.ReconstructionFailure):
        raise SystemExit(f"no mesh for object {args.object}: {mesh.reason}")
    if isinstance(mesh, methods.SurfacePoints):  # a point-cloud answer (the nearest baseline)
        import trimesh

        path = export_mesh(trimesh.PointCloud(mesh.points), args.out)
        print(f"{path}: {len(mesh.points)} surface points (a point cloud), in {milliseconds:.1f} ms")
        return
    path = export_mesh(mesh, args.out)
    print(f"{path}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight "
          f"{mesh.is_watertight}, rendered in {milliseconds:.1f} ms")


def command_evaluate(args: argparse.Namespace) -> None:
    from ssd_jax.data import splits

    run_dir = Path(args.run)
    recorded = _recorded(run_dir)
    method = methods.get(recorded["method"])
    dataset, _ = _dataset(recorded["data"])
    split = splits.make(recorded["split"], dataset, **recorded["options"])
    model = method.load(run_dir)
    scenes = list(split.test.scenes)
    per_scene, failures = scoring.score_all(method.reconstruct(model, scenes), scenes, args.points)
    metrics = {
        "method": recorded["method"], "split": recorded["split"], "data": recorded["data"],
        "units": scoring.UNITS, "eval_points": args.points, "eval_seed": scoring.EVAL_SEED,
        **scoring.summary(per_scene, failures), "per_scene": per_scene, "failures": failures,
        **{group: scoring.group_summary(per_scene, failures, keep)
           for group, keep in scoring.SCENE_GROUPS.items()},
        "params": model.num_params, "train_seconds": model.train_seconds, "epochs": model.epochs,
    }
    write_json(metrics, run_dir / "metrics.json")
    for group in scoring.SCENE_GROUPS:
        entry = metrics[group]
        if entry["cd_mean"] is not None:
            print(f"{group:9s} {entry['cd_mean']:.4f} +- {entry['cd_std']:.4f} "
                  f"({entry['num_scenes']} scenes)")
    cd = "no scene scored" if metrics["cd_mean"] is None else (
        f"{metrics['cd_mean']:.4f} +- {metrics['cd_std']:.4f}")
    print(f"all       {cd} ({metrics['units']}, {args.points} points per mesh); failures: "
          f"{len(failures)}; written {run_dir / 'metrics.json'}")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m ssd_jax", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train a method on a split of a dataset")
    train.add_argument("--method", default="ssd", choices=methods.names())
    train.add_argument("--data", help="dataset .npz or VIRDO pickle (default: simulated 'paper')")
    train.add_argument("--split", default="known", help="split name (ssd_jax.data.splits)")
    train.add_argument("--option", action="append", type=_parse_option, default=[],
                       metavar="KEY=VALUE", help="split option, e.g. target=2 or k=3")
    train.add_argument("--out", required=True, help="run directory")
    train.add_argument("--preset", default="cpu", help="training budget: paper, cpu or smoke")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--fresh", action="store_true", help="discard a run found in --out")
    train.set_defaults(handler=command_train)

    render = commands.add_parser("render", help="render a mesh of an object under a force")
    render.add_argument("--run", required=True)
    render.add_argument("--object", type=int, required=True)
    render.add_argument("--force", type=_parse_force, required=True, metavar="FX,FY,FZ")
    render.add_argument("--contact", help=".npy or text file of (C, 3) contact points")
    render.add_argument("--out", required=True, help="output .ply")
    render.set_defaults(handler=command_render)

    evaluate = commands.add_parser("evaluate", help="score a run on its split's test scenes")
    evaluate.add_argument("--run", required=True)
    evaluate.add_argument("--points", type=_positive, default=scoring.EVAL_SURFACE_POINTS,
                          help="points sampled per mesh")
    evaluate.set_defaults(handler=command_evaluate)

    view = commands.add_parser("view", help="serve the interactive viewer of an SSD run (viser, in the browser)")
    view.add_argument("--run", required=True, help="SSD run directory")
    view.add_argument("--data", help="dataset .npz or VIRDO pickle (default: the run's, else simulated 'paper')")
    view.add_argument("--compare", action="append", default=[], metavar="RUN",
                      help="a run of another method (virdo, nearest) shown beside SSD's mesh; repeatable")
    view.add_argument("--host", default="0.0.0.0", help="interface to listen on")
    view.add_argument("--port", type=int, default=8080, help="port of the page (0: any free port)")
    view.set_defaults(handler=command_view)

    args = parser.parse_args(argv)
    args.handler(args)


if __name__ == "__main__":
    main(sys.argv[1:])
