"""Command line of every registered method: train on a split, render a shape, evaluate a run.

    python -m ssd_jax [--debug] train --method ssd|virdo|nearest --data PATH --split NAME --out RUN
                                      [--preset cpu] [--option k=v ...] [--seed N] [--fresh] [--devices N]
                                      [--coordinator-address HOST:PORT --num-processes N --process-id I]
    python -m ssd_jax [--debug] render --run RUN --object I --force FX,FY,FZ [--contact FILE] --out mesh.ply
    python -m ssd_jax [--debug] evaluate --run RUN [--points N]
    python -m ssd_jax [--debug] estimate --run RUN --object I --force FX FY FZ --points observed.ply --out mesh.ply

``train`` refuses a split whose test set holds an object without any training
scene, trains, then records in ``RUN/cli.json`` the method, the data path, a
fingerprint of the data's content (``data_fingerprint``), the split and its
options, and what the training set shows of each object
(``methods.training_range``: scene counts, force and contact ranges).
``render`` and ``evaluate`` read the method from there. Without ``--data``
the simulator's ``paper`` dataset is used (generated and cached on first use).

``render`` refuses an object without training scenes and contact points
outside the data's normalised frame [-1, 1]^3, warns (on stderr) when the
force or the contact leaves the object's training range or the shape
reaches far past the frame, and writes ``--out`` (atomically) only for a
shape whose every vertex is finite: on a refusal an existing file is left as
it was. ``--contact`` is a ``.npy`` (C, 3) array or a text file of C rows
"x y z" in the normalised frame; without it the object's nominal contact is
used.

``evaluate`` scores the split's test scenes (``ssd_jax.scoring``: Chamfer x
1e3, F-score, normal consistency; nominal and deformed apart) and writes
``RUN/metrics.json`` atomically as strict JSON. It refuses, leaving an
existing ``metrics.json`` as it was, when the data at the recorded path no
longer has the recorded fingerprint, and when every test scene fails and a
``metrics.json`` is there to lose (without one, the failures are written).

``estimate`` is state estimation: the whole shape of the object under the
measured force from observed surface points (a ``.ply`` point cloud or mesh,
whose vertices are taken, a ``.npy`` (N, 3) array or a text file of rows), the
contact unknown (each method's ``estimate``). An empty, non-finite or
misshapen cloud and an object without training scenes are refused; a force
outside the training range is warned about, with the range.

A refusal or an error of the input (``DataError``, invalid JSON, a missing
file) is one line on stderr, ``error: ...``, with exit status 1 (argparse's
usage errors: 2); ``--debug`` shows the traceback of an error instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from ssd_jax import distributed, methods, scoring
from ssd_jax.io import export_mesh, read_json, write_json
from ssd_jax.viewer import command_view

CLI_FILE = "cli.json"
METRICS_FILE = "metrics.json"
RECORD_FIELDS = {"method": str, "data": str, "split": str, "options": dict}  # cli.json's required fields
# DataError, invalid JSON and a refused run directory are ValueErrors, a missing file an OSError, a
# training stopped by a non-finite loss a FloatingPointError.
USER_ERRORS = (ValueError, OSError, FloatingPointError)
SEED_LIMIT = 2**31  # seeds 0 <= N < 2^31: every method's PRNG keys (seed and seed + 1) stay distinct
MAX_EVAL_POINTS = 1_000_000  # points per mesh evaluate may draw (100x the tables' 10,000)
MAX_CONTACT_FILE_BYTES = 16 * 2**20  # a contact file larger than this is refused before it is read
MAX_CONTACT_POINTS = 100_000
MAX_DEVICES = 65_536  # --devices N: at most this many local devices
MAX_OBSERVED_FILE_BYTES = 256 * 2**20  # an observed cloud larger than this is refused before it is read
SHAPE_REACH_WARNING = 0.1  # a rendered shape reaching this far past the frame [-1, 1]^3 is warned about


def refuse(message: str) -> None:
    """Ends the command with ``error: message`` on stderr and exit status 1."""
    raise SystemExit(f"error: {message}")


def warn(message: str) -> None:
    """A warning on stderr; the command goes on."""
    print(f"warning: {message}", file=sys.stderr)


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
        raise argparse.ArgumentTypeError(f"--force {text!r}: expected three finite (float32) numbers FX,FY,FZ")
    return force


def _bounded_int(low: int, high: int):
    """An argparse type: an integer from ``low`` to ``high``, both included."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be an integer from {low:,} to {high:,}, got {text}")
        return value

    return parse


def _read_contact_array(path: Path) -> np.ndarray:
    """The raw array of a contact file (.npy, or text rows); refuses a file it cannot read as one."""
    if not path.is_file():
        refuse(f"--contact {path}: no such file")
    if path.stat().st_size > MAX_CONTACT_FILE_BYTES:
        refuse(f"--contact {path}: {path.stat().st_size:,} bytes, more than the {MAX_CONTACT_FILE_BYTES:,} a "
               "contact file may have")
    try:
        return np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (ValueError, OSError, EOFError) as error:
        refuse(f"--contact {path}: not a .npy array or a text file of rows 'x y z' ({error})")


def _load_contact(path: Path) -> np.ndarray:
    """(C, 3) float32 contact points of a file, refused unless finite, real and inside [-1, 1]^3."""
    raw = _read_contact_array(path)
    if raw.dtype.kind not in "fiu":
        refuse(f"{path}: contact points must be real numbers, got dtype {raw.dtype}")
    if raw.ndim != 2 or raw.shape[1] != 3 or len(raw) == 0:
        refuse(f"{path}: contact points must be a non-empty (C, 3) array, got {raw.shape}")
    if len(raw) > MAX_CONTACT_POINTS:
        refuse(f"{path}: {len(raw):,} contact points, more than {MAX_CONTACT_POINTS:,}")
    with np.errstate(over="ignore"):
        contact = raw.astype(np.float32)
    if not np.all(np.isfinite(contact)):
        refuse(f"{path}: contact points hold NaN/inf values (or values beyond float32)")
    if methods.outside_frame(contact) > 0:
        refuse(f"{path}: contact points reach |coordinate| {float(np.max(np.abs(contact))):.4g}, outside the "
               f"data's normalised frame [-{methods.FRAME_HALF_WIDTH:g}, {methods.FRAME_HALF_WIDTH:g}]^3")
    return contact


def data_fingerprint(dataset) -> str:
    """16 hex digits of the SHA-256 of every scene's fields (ids, arrays with their shapes, scale), in
    order: the data's content, whatever file format or zip timestamps hold it."""
    digest = hashlib.sha256()
    for scene in dataset:
        for field in dataclasses.fields(scene):
            value = getattr(scene, field.name)
            if isinstance(value, np.ndarray):
                digest.update(f"{field.name}{value.shape}{value.dtype}".encode())
                digest.update(np.ascontiguousarray(value).tobytes())
            else:
                digest.update(f"{field.name}={value!r}".encode())
    return digest.hexdigest()[:16]


def _dataset(data: str | None):
    """(dataset, resolved path) of ``--data`` (None: the simulator's cached ``paper`` dataset)."""
    from ssd_jax.data import load

    if data is None:
        from ssd_jax.sim import default_dataset_path

        data = str(default_dataset_path("paper"))
    return load(data), str(Path(data).resolve())


def _recorded(run_dir: Path) -> dict:
    """The run's ``cli.json`` (method, data, fingerprint, split, options, training range), checked."""
    cli_path = run_dir / CLI_FILE
    if not run_dir.is_dir():
        refuse(f"--run {run_dir}: no such directory")
    if not cli_path.exists():
        refuse(f"{cli_path}: missing; was {run_dir} trained with 'python -m ssd_jax train'?")
    record = read_json(cli_path)
    if not isinstance(record, dict):
        refuse(f"{cli_path}: expected a JSON object, got {type(record).__name__}")
    for field, kind in RECORD_FIELDS.items():
        if not isinstance(record.get(field), kind):
            refuse(f"{cli_path}: field {field!r} is missing or not a JSON {kind.__name__}")
    if record["method"] not in methods.REGISTRY:
        refuse(f"{cli_path}: field 'method' is {record['method']!r}, not one of {', '.join(methods.names())}")
    return record


def _well_formed_range(ranges) -> bool:
    """Whether a recorded training range has ``methods.training_range``'s layout."""
    try:
        for key, entry in ranges.items():
            int(key)
            if int(entry["nominal_scenes"]) + int(entry["deformed_scenes"]) < 1:
                return False
            if entry["deformed_scenes"]:
                np.asarray(entry["force_norm"], np.float64).reshape(2)
                for name in ("force_low", "force_high", "contact_low", "contact_high"):
                    np.asarray(entry[name], np.float64).reshape(3)
    except (AttributeError, KeyError, TypeError, ValueError):
        return False
    return True


def _training_range(record: dict, run_dir: Path) -> dict | None:
    """The run's ``methods.training_range``: recorded in cli.json, or (a run trained before it was
    recorded) computed from the recorded data and split; None, with a warning, when neither can."""
    from ssd_jax.data import splits

    if "training_range" in record:
        ranges = record["training_range"]
        if not isinstance(ranges, dict) or not _well_formed_range(ranges):
            refuse(f"{run_dir / CLI_FILE}: field 'training_range' does not have the layout that train records")
        return ranges
    try:
        dataset, _ = _dataset(record["data"])
        return methods.training_range(splits.make(record["split"], dataset, **record["options"]).train)
    except USER_ERRORS as error:
        warn(f"{run_dir / CLI_FILE} records no training range and its recorded data cannot give one "
             f"({_one_line(error)}); the query is not checked against the training scenes")
        return None


def _check_query(ranges: dict | None, run_dir: Path, object_id: int, contact: np.ndarray | None,
                 force: np.ndarray) -> None:
    """Refuses an object without training scenes; warns where the query leaves the training range."""
    if ranges is None:
        return
    if str(object_id) not in ranges:
        refuse(f"--object {object_id}: object {object_id} has no trained code; {run_dir} was trained on "
               f"object(s) {', '.join(sorted(ranges, key=int))}")
    for message in methods.extrapolation_warnings(ranges, object_id, contact, force):
        warn(f"{message}; the shape is an extrapolation")


def _invalid_json(run_dir: Path) -> str | None:
    """The first JSON file of a run that does not parse, named with where it breaks; None if all do."""
    for path in sorted(run_dir.rglob("*.json")):
        try:
            read_json(path)
        except ValueError as error:
            return str(error)
    return None


def _naming_invalid_json(run_dir: Path, call):
    """``call()`` (a method reading the run in ``run_dir``), with a JSON record of the run that does
    not parse named."""
    try:
        return call()
    except json.JSONDecodeError as error:
        raise ValueError(_invalid_json(run_dir) or f"{run_dir}: a JSON record of the run is not valid "
                         f"JSON ({error})") from error


def _check_record_before_training(out: Path, method: str, fresh: bool) -> None:
    """Refuses to train into another method's run; with ``fresh``, retires the old record before the
    old run is replaced, so that a killed retraining never sits beside a record of another split."""
    path = out / CLI_FILE
    if not path.exists():
        return
    recorded = read_json(path)
    if isinstance(recorded, dict) and recorded.get("method") not in (None, method):
        refuse(f"--out {out}: holds a {recorded['method']} run ({path}); choose another directory for {method}")
    if fresh:
        path.unlink(missing_ok=True)  # every process of a multi-process job retires it; one of them first


def command_train(args: argparse.Namespace) -> None:
    """``train``: fit the method on the split's training set, then record the run in cli.json (in a
    multi-process job, ``ssd_jax.distributed``, every process trains and the first records)."""
    from ssd_jax import training
    from ssd_jax.data import splits

    distributed.initialize(distributed.settings_from_args(args))
    method = methods.get(args.method)
    if args.preset not in method.PRESETS:
        refuse(f"--preset {args.preset!r}: method {args.method} has presets {', '.join(method.PRESETS)}")
    dataset, data_path = _dataset(args.data)
    options = dict(args.option)
    split = splits.make(args.split, dataset, **options)
    untrained = methods.objects_without_training(split.train, split.test)
    if untrained:
        refuse(f"--split {args.split} {' '.join(f'{k}={v}' for k, v in options.items())}: the test scenes of "
               f"object(s) {', '.join(map(str, untrained))} have no scene of their object in the training "
               f"set of {data_path} (no nominal scene?); they would be answered by untrained codes")
    out = Path(args.out)
    _check_record_before_training(out, args.method, args.fresh)
    model = _naming_invalid_json(out, lambda: method.fit(split.train, out, preset=args.preset, seed=args.seed,
                                                          fresh=args.fresh, devices=args.devices))
    if not training.is_primary_process():
        return
    write_json({"method": args.method, "data": data_path, "data_fingerprint": data_fingerprint(dataset),
                "split": args.split, "options": options, "training_range": methods.training_range(split.train)},
               out / CLI_FILE)
    print(f"trained {args.method}: {model.epochs} epochs on {len(split.train)} scenes in "
          f"{model.train_seconds:.1f} s ({model.num_params:,} parameters); run: {out}")


def _kept_or_not(path: Path) -> str:
    """What a refusal did to ``path``: nothing, whether or not it exists."""
    return f"{path} left as it was" if path.exists() else f"{path} not written"


def command_render(args: argparse.Namespace) -> None:
    """``render``: one shape of a trained object as a PLY, or a refusal that writes nothing."""
    run_dir, out = Path(args.run), Path(args.out)
    recorded = _recorded(run_dir)
    contact = None if args.contact is None else _load_contact(Path(args.contact))
    _check_query(_training_range(recorded, run_dir), run_dir, args.object, contact, args.force)
    method = methods.get(recorded["method"])
    model = _naming_invalid_json(run_dir, lambda: method.load(run_dir))
    method.render(model, args.object, contact, args.force)  # compile
    start = time.perf_counter()
    shape = method.render(model, args.object, contact, args.force)
    milliseconds = 1e3 * (time.perf_counter() - start)
    shape = methods.finite_or_failure(shape, args.object, None)
    if isinstance(shape, methods.ReconstructionFailure):
        refuse(f"no mesh for object {args.object}: {shape.reason}; {_kept_or_not(out)}")
    points = shape.points if isinstance(shape, methods.SurfacePoints) else shape.vertices
    reach = methods.outside_frame(points)
    if reach > SHAPE_REACH_WARNING:
        warn(f"the shape reaches |coordinate| {methods.FRAME_HALF_WIDTH + reach:.4g}, far outside the data's "
             f"frame [-{methods.FRAME_HALF_WIDTH:g}, {methods.FRAME_HALF_WIDTH:g}]^3")
    if isinstance(shape, methods.SurfacePoints):  # a point-cloud answer (the nearest baseline)
        import trimesh

        path = export_mesh(trimesh.PointCloud(shape.points), out)
        print(f"{path}: {len(shape.points)} surface points (a point cloud), in {milliseconds:.1f} ms")
        return
    path = export_mesh(shape, out)
    print(f"{path}: {len(shape.vertices)} vertices, {len(shape.faces)} faces, watertight "
          f"{shape.is_watertight}, rendered in {milliseconds:.1f} ms")


def _read_observed(path: Path) -> np.ndarray:
    """The raw (N, 3) array of an observed-points file: a .ply's vertices, a .npy array or text rows."""
    if not path.is_file():
        refuse(f"--points {path}: no such file")
    if path.stat().st_size > MAX_OBSERVED_FILE_BYTES:
        refuse(f"--points {path}: {path.stat().st_size:,} bytes, more than the {MAX_OBSERVED_FILE_BYTES:,} an "
               "observed cloud may have")
    try:
        if path.suffix == ".ply":
            import trimesh

            return np.asarray(trimesh.load(path, process=False).vertices)
        return np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (ValueError, OSError, EOFError, AttributeError, KeyError, IndexError) as error:
        refuse(f"--points {path}: not a .ply point cloud, a .npy array or a text file of rows 'x y z' ({error})")


def _load_observed(path: Path) -> np.ndarray:
    """(N, 3) float32 observed points of a file, refused unless a non-empty, real, finite (N, 3) cloud."""
    raw = _read_observed(path)
    if raw.dtype.kind not in "fiu":
        refuse(f"{path}: observed points must be real numbers, got dtype {raw.dtype}")
    if raw.ndim != 2 or raw.shape[1] != 3 or len(raw) == 0:
        refuse(f"{path}: observed points must be a non-empty (N, 3) cloud, got shape {raw.shape}")
    with np.errstate(over="ignore"):
        observed = raw.astype(np.float32)
    bad = int(np.sum(~np.all(np.isfinite(observed), axis=1)))
    if bad:
        refuse(f"{path}: {bad} of {len(observed)} observed points have a NaN/inf coordinate")
    return observed


def command_estimate(args: argparse.Namespace) -> None:
    """``estimate``: the whole shape from observed points and the measured force, as a PLY, or a refusal."""
    run_dir, out = Path(args.run), Path(args.out)
    recorded = _recorded(run_dir)
    force = np.asarray(args.force, np.float32)
    if not np.all(np.isfinite(force)):
        refuse(f"--force {' '.join(map(str, args.force))}: the force must be three finite (float32) numbers")
    observed = _load_observed(Path(args.points))
    _check_query(_training_range(recorded, run_dir), run_dir, args.object, None, force)
    method = methods.get(recorded["method"])
    model = _naming_invalid_json(run_dir, lambda: method.load(run_dir))
    start = time.perf_counter()
    shape = methods.finite_or_failure(method.estimate(model, args.object, force, observed), args.object, None)
    seconds = time.perf_counter() - start
    if isinstance(shape, methods.ReconstructionFailure):
        refuse(f"no estimate for object {args.object}: {shape.reason}; {_kept_or_not(out)}")
    if isinstance(shape, methods.SurfacePoints):  # a point-cloud answer (the nearest baseline)
        import trimesh

        path = export_mesh(trimesh.PointCloud(shape.points), out)
        print(f"{path}: {len(shape.points)} surface points (a point cloud) from {len(observed)} observed points, "
              f"in {seconds:.2f} s")
        return
    path = export_mesh(shape, out)
    print(f"{path}: {len(shape.vertices)} vertices, {len(shape.faces)} faces, watertight {shape.is_watertight}, "
          f"estimated from {len(observed)} observed points in {seconds:.2f} s (first call compiles)")


def _check_fingerprint(recorded: dict, fingerprint: str, data_path: str, run_dir: Path) -> None:
    """Refuses data whose content is not what the run was trained on (a legacy run: a warning)."""
    cli_path = run_dir / CLI_FILE
    if "data_fingerprint" not in recorded:
        warn(f"{cli_path} records no data fingerprint (a run trained before they were recorded): {data_path} "
             "is scored as it is now, unverified")
    elif recorded["data_fingerprint"] != fingerprint:
        refuse(f"{data_path}: the data file changed since {run_dir} was trained (content fingerprint "
               f"{fingerprint}, {cli_path} records {recorded['data_fingerprint']}); restore the file or "
               f"retrain; {_kept_or_not(run_dir / METRICS_FILE)}")


def _all_failed(failures: list[dict], metrics_path: Path) -> str:
    """The refusal of an evaluation in which every scene failed, with the first reasons."""
    reasons = "; ".join(f"object {f['object_id']}, {'nominal' if f['deform_id'] is None else f['deform_id']}: "
                        f"{f['reason']}" for f in failures[:2])
    more = f"; and {len(failures) - 2} more" if len(failures) > 2 else ""
    return (f"every one of the {len(failures)} test scenes failed ({reasons}{more}); "
            f"{_kept_or_not(metrics_path)}")


def command_evaluate(args: argparse.Namespace) -> None:
    """``evaluate``: score the run on its split's test scenes into metrics.json, or refuse."""
    from ssd_jax.data import splits

    run_dir = Path(args.run)
    metrics_path = run_dir / METRICS_FILE
    recorded = _recorded(run_dir)
    method = methods.get(recorded["method"])
    dataset, data_path = _dataset(recorded["data"])
    fingerprint = data_fingerprint(dataset)
    _check_fingerprint(recorded, fingerprint, data_path, run_dir)
    split = splits.make(recorded["split"], dataset, **recorded["options"])
    scenes = list(split.test.scenes)
    if not scenes:
        refuse(f"split {recorded['split']} of {data_path} has no test scenes; {_kept_or_not(metrics_path)}")
    model = _naming_invalid_json(run_dir, lambda: method.load(run_dir))
    per_scene, failures = scoring.score_all(method.reconstruct(model, scenes), scenes, args.points)
    if not per_scene and metrics_path.exists():
        refuse(_all_failed(failures, metrics_path))
    metrics = {
        "method": recorded["method"], "split": recorded["split"], "data": recorded["data"],
        "data_fingerprint": fingerprint,
        "units": scoring.UNITS, "eval_points": args.points, "eval_seed": scoring.EVAL_SEED,
        **scoring.summary(per_scene, failures), "per_scene": per_scene, "failures": failures,
        **{group: scoring.group_summary(per_scene, failures, keep)
           for group, keep in scoring.SCENE_GROUPS.items()},
        "params": model.num_params, "train_seconds": model.train_seconds, "epochs": model.epochs,
    }
    write_json(metrics, metrics_path)
    for group in scoring.SCENE_GROUPS:
        entry = metrics[group]
        if entry["cd_mean"] is not None:
            print(f"{group:9s} {entry['cd_mean']:.4f} +- {entry['cd_std']:.4f} "
                  f"({entry['num_scenes']} scenes)")
    cd = "no scene scored" if metrics["cd_mean"] is None else (
        f"{metrics['cd_mean']:.4f} +- {metrics['cd_std']:.4f}")
    print(f"all       {cd} ({metrics['units']}, {args.points} points per mesh); failures: "
          f"{len(failures)}; written {metrics_path}")


def _one_line(error: BaseException) -> str:
    """An error's message on one line (its type's name when it has none)."""
    text = " ".join(str(error).split())
    return text or type(error).__name__


def main(argv: list[str] | None = None) -> None:
    """Parses ``argv`` and runs its command; an input error ends in one line unless ``--debug``."""
    parser = argparse.ArgumentParser(prog="python -m ssd_jax", description=__doc__.split("\n")[0])
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    commands = parser.add_subparsers(dest="command", required=True)

    train = commands.add_parser("train", help="train a method on a split of a dataset")
    train.add_argument("--method", default="ssd", choices=methods.names())
    train.add_argument("--data", help="dataset .npz or VIRDO pickle (default: simulated 'paper')")
    train.add_argument("--split", default="known", help="split name (ssd_jax.data.splits)")
    train.add_argument("--option", action="append", type=_parse_option, default=[],
                       metavar="KEY=VALUE", help="split option, e.g. target=2 or k=3")
    train.add_argument("--out", required=True, help="run directory")
    train.add_argument("--preset", default="cpu", help="training budget: paper, cpu or smoke")
    train.add_argument("--seed", type=_bounded_int(0, SEED_LIMIT - 1), default=0, help="0 <= N < 2^31")
    train.add_argument("--fresh", action="store_true", help="discard a run found in --out")
    train.add_argument("--devices", type=_bounded_int(1, MAX_DEVICES), default=None, metavar="N",
                       help="local devices each step is split among (default: all of this process's)")
    distributed.add_options(train)
    train.set_defaults(handler=command_train)

    render = commands.add_parser("render", help="render a mesh of an object under a force")
    render.add_argument("--run", required=True)
    render.add_argument("--object", type=int, required=True)
    render.add_argument("--force", type=_parse_force, required=True, metavar="FX,FY,FZ",
                        help="the force; with a leading minus write --force=-1,0,0")
    render.add_argument("--contact", help=".npy or text file of (C, 3) contact points")
    render.add_argument("--out", required=True, help="output .ply")
    render.set_defaults(handler=command_render)

    evaluate = commands.add_parser("evaluate", help="score a run on its split's test scenes")
    evaluate.add_argument("--run", required=True)
    evaluate.add_argument("--points", type=_bounded_int(1, MAX_EVAL_POINTS),
                          default=scoring.EVAL_SURFACE_POINTS, help="points sampled per mesh")
    evaluate.set_defaults(handler=command_evaluate)

    estimate = commands.add_parser("estimate", help="the whole shape from observed points and a measured force")
    estimate.add_argument("--run", required=True)
    estimate.add_argument("--object", type=int, required=True)
    estimate.add_argument("--force", type=float, nargs=3, required=True, metavar=("FX", "FY", "FZ"),
                          help="the measured force; a negative value in plain decimals (-2.5, not -2.5e0)")
    estimate.add_argument("--points", required=True, help=".ply, .npy or text file of (N, 3) observed points")
    estimate.add_argument("--out", required=True, help="output .ply")
    estimate.set_defaults(handler=command_estimate)

    view = commands.add_parser("view", help="serve the interactive viewer of an SSD run (viser, in the browser)")
    view.add_argument("--run", required=True, help="SSD run directory")
    view.add_argument("--data", help="dataset .npz or VIRDO pickle (default: the run's, else simulated 'paper')")
    view.add_argument("--compare", action="append", default=[], metavar="RUN",
                      help="a run of another method (virdo, nearest) shown beside SSD's mesh; repeatable")
    view.add_argument("--host", default="0.0.0.0", help="interface to listen on")
    view.add_argument("--port", type=int, default=8080, help="port of the page (0: any free port)")
    view.set_defaults(handler=command_view)

    args = parser.parse_args(argv)
    try:
        args.handler(args)
    except USER_ERRORS as error:
        if args.debug:
            raise
        raise SystemExit(f"error: {_one_line(error)} (python -m ssd_jax --debug {args.command} ... shows "
                         "the traceback)") from None


if __name__ == "__main__":
    main(sys.argv[1:])
