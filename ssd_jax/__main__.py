"""Command line of every registered method: train on a split, render a shape, evaluate a run.

    python -m ssd_jax [--debug] train --method ssd|virdo|nearest --data PATH --split NAME --out RUN
                                      [--preset cpu] [--option k=v ...] [--seed N] [--fresh] [--devices N]
                                      [--coordinator-address HOST:PORT --num-processes N --process-id I
                                       --initialization-timeout S]
    python -m ssd_jax [--debug] render --run RUN --object I --force FX,FY,FZ [--contact FILE] --out mesh.ply
                                       [--overwrite] [--units normalised|metric]
    python -m ssd_jax [--debug] evaluate --run RUN [--points N]
    python -m ssd_jax [--debug] estimate --run RUN --object I --force FX FY FZ --points observed.ply
                                         --out mesh.ply [--overwrite] [--units normalised|metric]
    python -m ssd_jax [--debug] view --run RUN [--data PATH] [--compare RUN ...] [--host 127.0.0.1] [--port P]
                                     [--save-dir DIR] [--units normalised|metric]
    python -m ssd_jax [--debug] view --run RUN --sequence FILE [--host 127.0.0.1] [--port P]
                                     [--units normalised|metric]
    python -m ssd_jax [--debug] track --run RUN --object K --sequence FILE --out meshes/ [--overwrite]
                                      [--units normalised|metric]

A force is three numbers in any float notation, comma- or space-separated
(``--force -1.2e+00,3,4`` or ``--force -1.2e+00 3 4``).

``train`` refuses a split whose test set holds an object without any training
scene, claims ``--out`` (``ssd_jax.run_folder``: only a new or empty folder,
or a run folder of this program, is trained into; a user's files are never
overwritten), trains, then writes the run's record ``RUN/cli.json``: method,
data path, a fingerprint of the data's content, the split and its options,
and what the training set shows of each object (``methods.training_range``).
The experiments write the same record into their ``runs/<method>``, so
``render``, ``evaluate``, ``estimate`` and ``view`` read any run. Without
``--data`` the simulator's ``paper`` dataset is used (generated and cached on
first use).

``render`` refuses an object without training scenes and contact points
outside the data's normalised frame [-1, 1]^3, warns (on stderr) when the
force or the contact leaves the object's training range or the shape
reaches far past the frame, and writes ``--out`` (atomically) only for a
shape whose every vertex is finite: on a refusal an existing file is left as
it was. ``--contact`` is a ``.npy`` (C, 3) array or a text file of C rows
"x y z" in ``--units`` (below); without it the object's nominal contact is
used.

``render``, ``estimate``, ``track`` and ``view`` take and give lengths in
``--units`` (``ssd_jax.units``): ``normalised`` (the default) is the data's
frame [-1, 1]^3; ``metric`` is metres in the object's frame, mapped by the
transform the run's data records of the object (``ssd_jax.data.transform``:
its scenes' scale and its offset, which ``python -m ssd_jax.data import``
records; data without offsets, the simulator's, give metres about the
object's normalisation centre, with a warning). The contact, the observed
points and a sequence's frames are mapped into the normalised frame before
they are checked against it, and the meshes or points written or shown are
mapped back. Forces are newtons in either.

``render`` and ``estimate`` refuse an ``--out`` inside the run folder or
naming one of the command's inputs (the run's data, ``--points``,
``--contact``), and an existing file that is not a PLY this program wrote
unless ``--overwrite`` is given.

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

A refusal or an error of the input (``ssd_jax.console.USER_ERRORS``) is one
line on stderr, ``error: ...``, with exit status 1 (argparse's usage errors:
2), and a warning is one line, ``warning: ...``; ``--debug`` shows the
traceback of an error and Python's own warnings instead.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ssd_jax import distributed, host_memory, methods, run_folder, scoring, track_command, units, viewer
from ssd_jax.console import USER_ERRORS, bounded_int, one_line, one_line_output
from ssd_jax.io import export_mesh, read_json, write_json, written_by_export_mesh
from ssd_jax.data.fingerprint import data_fingerprint
from ssd_jax.data.ply import read_ply_vertices
from ssd_jax.data.transform import IDENTITY, ObjectTransform

CLI_FILE = run_folder.RECORD_FILE
METRICS_FILE = "metrics.json"
SEED_LIMIT = 2**31  # seeds 0 <= N < 2^31: every method's PRNG keys (seed and seed + 1) stay distinct
MAX_EVAL_POINTS = 1_000_000  # points per mesh evaluate may draw (100x the tables' 10,000)
MAX_CONTACT_FILE_BYTES = 16 * 2**20  # a contact file larger than this is refused before it is read
MAX_CONTACT_POINTS = 100_000
MAX_DEVICES = 65_536  # --devices N: at most this many local devices
MAX_OBSERVED_FILE_BYTES = 256 * 2**20  # an observed cloud larger than this is refused before it is read
OBSERVED_WARNED_REACH = 0.1  # normalised units past the frame beyond which observed points are warned about
OBSERVED_REFUSED_REACH = 1.0  # ... and refused: a cloud in other units than the data's normalised frame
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
    """``--force``'s (3,) float32 value from ``FX,FY,FZ`` (what ``_glued_forces`` makes of three values)."""
    try:
        force = np.array([float(v) for v in text.split(",")], np.float32)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--force {text!r}: expected three numbers FX,FY,FZ") from None
    if force.shape != (3,) or not np.all(np.isfinite(force)):
        raise argparse.ArgumentTypeError(f"--force {text!r}: expected three finite (float32) numbers FX,FY,FZ")
    return force


def _is_numbers(text: str) -> bool:
    """Whether ``text`` is one number or comma-separated numbers, in any float notation."""
    try:
        [float(part) for part in text.split(",")]
    except ValueError:
        return False
    return True


def _glued_forces(argv: list[str]) -> list[str]:
    """``argv`` with each ``--force`` and the numbers after it as one ``--force=FX,FY,FZ``: argparse
    takes ``-1.2e+00`` for an option (it knows negative numbers only as ``-1`` and ``-1.5``)."""
    glued, index = [], 0
    while index < len(argv):
        token, index = argv[index], index + 1
        values = []
        while token == "--force" and index < len(argv) and _is_numbers(argv[index]):
            values.append(argv[index])
            index += 1
        glued.append(f"--force={','.join(values)}" if values else token)
    return glued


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


def _load_contact(path: Path, transform: ObjectTransform) -> np.ndarray:
    """(C, 3) float32 contact points of a file in the normalised frame (mapped from the command's units by
    ``transform``), refused unless finite, real and inside [-1, 1]^3."""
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
    contact = transform.to_normalised(contact).astype(np.float32)
    if methods.outside_frame(contact) > 0:
        refuse(f"{path}: contact points reach |coordinate| {float(np.max(np.abs(contact))):.4g}, outside the "
               f"data's normalised frame [-{methods.FRAME_HALF_WIDTH:g}, {methods.FRAME_HALF_WIDTH:g}]^3"
               + _mapped_note(transform))
    return contact


def _mapped_note(transform: ObjectTransform) -> str:
    """What a message about points in the normalised frame adds where they were given in metres."""
    return "" if transform == IDENTITY else " (given in metres, mapped by the data's transform of the object)"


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
        dataset, _ = units.load_data(record["data"])
        return methods.training_range(splits.make(record["split"], dataset, **record["options"]).train)
    except USER_ERRORS as error:
        warn(f"{run_dir / CLI_FILE} records no training range and its recorded data cannot give one "
             f"({one_line(error)}); the query is not checked against the training scenes")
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
    """``train``: claim ``--out``, fit the method on the split's training set, then record the run in
    cli.json (in a multi-process job, ``ssd_jax.distributed``, every process trains and the first
    records)."""
    distributed.initialize(distributed.settings_from_args(args))  # first: it ends a failed join at its timeout
    from ssd_jax import training
    from ssd_jax.data import splits

    method = methods.get(args.method)
    if args.preset not in method.PRESETS:
        refuse(f"--preset {args.preset!r}: method {args.method} has presets {', '.join(method.PRESETS)}")
    dataset, data_path = units.load_data(args.data)
    options = dict(args.option)
    split = splits.make(args.split, dataset, **options)
    untrained = methods.objects_without_training(split.train, split.test)
    if untrained:
        refuse(f"--split {args.split} {' '.join(f'{k}={v}' for k, v in options.items())}: the test scenes of "
               f"object(s) {', '.join(map(str, untrained))} have no scene of their object in the training "
               f"set of {data_path} (no nominal scene?); they would be answered by untrained codes")
    out = Path(args.out)
    run_folder.check_claimable(out)  # before --fresh retires a record, which must be this program's
    _check_record_before_training(out, args.method, args.fresh)
    with run_folder.claimed(out):
        model = _naming_invalid_json(out, lambda: method.fit(split.train, out, preset=args.preset, seed=args.seed,
                                                              fresh=args.fresh, devices=args.devices))
    if not training.is_primary_process():
        return
    record = run_folder.RunRecord(args.method, data_path, data_fingerprint(dataset), args.split, options)
    run_folder.write_record(out, record, split.train)
    print(f"trained {args.method}: {model.epochs} epochs on {len(split.train)} scenes in "
          f"{model.train_seconds:.1f} s ({model.num_params:,} parameters); run: {out}")


def _kept_or_not(path: Path) -> str:
    """What a refusal did to ``path``: nothing, whether or not it exists."""
    return f"{path} left as it was" if path.exists() else f"{path} not written"


def _check_out(out: Path, overwrite: bool, run_dir: Path, inputs: dict[str, Path]) -> None:
    """Refuses an ``--out`` inside the run folder or naming one of the command's ``inputs`` (what ->
    path), whatever ``overwrite`` says, and without it an existing file that is not a PLY this
    program wrote."""
    target = out.resolve()
    if target.is_relative_to(run_dir.resolve()):
        refuse(f"--out {out}: inside the run folder {run_dir}, whose files are the run's; write the mesh "
               "elsewhere")
    for what, path in inputs.items():
        if path.resolve() == target:
            refuse(f"--out {out}: is {what} ({path}); write the mesh elsewhere")
    if out.is_dir():
        refuse(f"--out {out}: is a directory; name a .ply file")
    if out.exists() and not overwrite and not written_by_export_mesh(out):
        refuse(f"--out {out}: exists and is not a PLY that ssd_jax wrote; pass --overwrite to replace it, or "
               "choose another name")


def command_render(args: argparse.Namespace) -> None:
    """``render``: one shape of a trained object as a PLY, or a refusal that writes nothing."""
    run_dir, out = Path(args.run), Path(args.out)
    recorded = run_folder.read_record(run_dir)
    inputs = {"the run's data": Path(recorded["data"])}
    if args.contact is not None:
        inputs["--contact"] = Path(args.contact)
    _check_out(out, args.overwrite, run_dir, inputs)
    transform = units.run_transform(args.units, recorded, args.object)
    contact = None if args.contact is None else _load_contact(Path(args.contact), transform)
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
    path = export_mesh(units.in_units(shape, transform), out)
    if isinstance(shape, methods.SurfacePoints):  # a point-cloud answer (the nearest baseline)
        print(f"{path}: {len(shape.points)} surface points (a point cloud), {args.units}, in {milliseconds:.1f} ms")
        return
    print(f"{path}: {len(shape.vertices)} vertices, {len(shape.faces)} faces, watertight "
          f"{shape.is_watertight}, {args.units}, rendered in {milliseconds:.1f} ms")


def _read_observed(path: Path) -> np.ndarray:
    """The raw (N, 3) array of an observed-points file: a .ply's vertices, a .npy array or text rows."""
    if not path.is_file():
        refuse(f"--points {path}: no such file")
    if path.stat().st_size > MAX_OBSERVED_FILE_BYTES:
        refuse(f"--points {path}: {path.stat().st_size:,} bytes, more than the {MAX_OBSERVED_FILE_BYTES:,} an "
               "observed cloud may have")
    try:
        if path.suffix == ".ply":
            return read_ply_vertices(path)
        return np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, ndmin=2)
    except (ValueError, OSError, EOFError, AttributeError, KeyError, IndexError) as error:
        refuse(f"--points {path}: not a .ply point cloud, a .npy array or a text file of rows 'x y z' ({error})")


def _load_observed(path: Path, transform: ObjectTransform) -> np.ndarray:
    """(N, 3) float32 observed points of a file in the normalised frame (mapped from the command's units by
    ``transform``), refused unless a non-empty, real, finite (N, 3) cloud near the frame."""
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
    observed = transform.to_normalised(observed).astype(np.float32)
    reach = methods.outside_frame(observed)
    frame = f"[-{methods.FRAME_HALF_WIDTH:g}, {methods.FRAME_HALF_WIDTH:g}]^3"
    if reach > OBSERVED_REFUSED_REACH:
        refuse(f"{path}: observed points reach {reach:.4g} past the data's normalised frame {frame} (largest "
               f"|coordinate| {float(np.max(np.abs(observed))):.4g}){_mapped_note(transform)}; give them "
               + ("in the normalised frame, not in metres or millimetres (metres: --units metric)"
                  if transform == IDENTITY else "in metres, in the object's frame"))
    if reach > OBSERVED_WARNED_REACH:
        far = int(np.sum(np.max(np.abs(observed), axis=1) > methods.FRAME_HALF_WIDTH + OBSERVED_WARNED_REACH))
        warn(f"{path}: {far} of {len(observed)} observed points lie more than {OBSERVED_WARNED_REACH:g} outside "
             f"the data's normalised frame {frame} (up to {reach:.3g} past it){_mapped_note(transform)}")
    return observed


def command_estimate(args: argparse.Namespace) -> None:
    """``estimate``: the whole shape from observed points and the measured force, as a PLY, or a refusal."""
    run_dir, out, force = Path(args.run), Path(args.out), args.force
    recorded = run_folder.read_record(run_dir)
    _check_out(out, args.overwrite, run_dir, {"the run's data": Path(recorded["data"]), "--points": Path(args.points)})
    transform = units.run_transform(args.units, recorded, args.object)
    observed = _load_observed(Path(args.points), transform)
    _check_query(_training_range(recorded, run_dir), run_dir, args.object, None, force)
    method = methods.get(recorded["method"])
    strategies = getattr(method, "ESTIMATE_STRATEGIES", {})
    if args.strategy is not None and args.strategy not in strategies:
        refuse(f"--strategy {args.strategy}: {recorded['method']} has "
               + (f"the strategies {', '.join(strategies)}" if strategies else "no named strategies"))
    chosen = {} if args.strategy is None else {"strategy": args.strategy}
    model = _naming_invalid_json(run_dir, lambda: method.load(run_dir))
    start = time.perf_counter()
    shape = methods.finite_or_failure(method.estimate(model, args.object, force, observed, **chosen), args.object,
                                      None)
    seconds = time.perf_counter() - start
    if isinstance(shape, methods.ReconstructionFailure):
        refuse(f"no estimate for object {args.object}: {shape.reason}; {_kept_or_not(out)}")
    path = export_mesh(units.in_units(shape, transform), out)
    if isinstance(shape, methods.SurfacePoints):  # a point-cloud answer (the nearest baseline)
        print(f"{path}: {len(shape.points)} surface points (a point cloud), {args.units}, from {len(observed)} "
              f"observed points, in {seconds:.2f} s")
        return
    print(f"{path}: {len(shape.vertices)} vertices, {len(shape.faces)} faces, watertight {shape.is_watertight}, "
          f"{args.units}, estimated from {len(observed)} observed points in {seconds:.2f} s (first call compiles)")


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
    recorded = run_folder.read_record(run_dir)
    method = methods.get(recorded["method"])
    dataset, data_path = units.load_data(recorded["data"])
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


def main(argv: list[str] | None = None) -> None:
    """Parses ``argv`` and runs its command; an input error ends in one line unless ``--debug``."""
    argv = _glued_forces(sys.argv[1:] if argv is None else list(argv))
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
    train.add_argument("--seed", type=bounded_int(0, SEED_LIMIT - 1), default=0, help="0 <= N < 2^31")
    train.add_argument("--fresh", action="store_true", help="discard a run found in --out")
    train.add_argument("--devices", type=bounded_int(1, MAX_DEVICES), default=None, metavar="N",
                       help="local devices each step is split among (default: all of this process's)")
    distributed.add_options(train)
    train.set_defaults(handler=command_train)

    render = commands.add_parser("render", help="render a mesh of an object under a force")
    render.add_argument("--run", required=True)
    render.add_argument("--object", type=int, required=True)
    render.add_argument("--force", type=_parse_force, required=True, metavar="FX,FY,FZ",
                        help="the force, newtons: three numbers, comma- or space-separated")
    render.add_argument("--contact", help=".npy or text file of (C, 3) contact points")
    render.add_argument("--out", required=True, help="output .ply")
    render.add_argument("--overwrite", action="store_true", help="replace an --out that ssd_jax did not write")
    units.add_option(render)
    render.set_defaults(handler=command_render)

    evaluate = commands.add_parser("evaluate", help="score a run on its split's test scenes")
    evaluate.add_argument("--run", required=True)
    evaluate.add_argument("--points", type=bounded_int(1, MAX_EVAL_POINTS),
                          default=scoring.EVAL_SURFACE_POINTS, help="points sampled per mesh")
    evaluate.set_defaults(handler=command_evaluate)

    estimate = commands.add_parser("estimate", help="the whole shape from observed points and a measured force")
    estimate.add_argument("--run", required=True)
    estimate.add_argument("--object", type=int, required=True)
    estimate.add_argument("--force", type=_parse_force, required=True, metavar="FX FY FZ",
                          help="the measured force, newtons: three numbers, space- or comma-separated")
    estimate.add_argument("--points", required=True, help=".ply, .npy or text file of (N, 3) observed points")
    estimate.add_argument("--out", required=True, help="output .ply")
    estimate.add_argument("--overwrite", action="store_true", help="replace an --out that ssd_jax did not write")
    units.add_option(estimate)
    estimate.add_argument("--strategy", default=None,
                          help="a named estimate strategy of the run's method (SSD: anchored, template; default: "
                               "the method's first)")
    estimate.set_defaults(handler=command_estimate)

    view = commands.add_parser("view", help="serve the interactive viewer of an SSD run (viser, in the browser)")
    viewer.add_options(view)
    view.set_defaults(handler=viewer.command_view)

    track_command.add_parser(commands)

    args = parser.parse_args(argv)
    with one_line_output(args.debug, f"(python -m ssd_jax --debug {args.command} ... shows the traceback)"):
        host_memory.retain_freed_buffers()
        args.handler(args)


if __name__ == "__main__":
    main(sys.argv[1:])
