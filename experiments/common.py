"""The harness every experiment shares: options, data, and split → fit → reconstruct → score → write.

An experiment module only says which split(s) it builds and how its table
looks; everything else is here:

* ``add_common_options`` / ``settings_from_args``: the options of DESIGN.md
  ("Experiments"): ``--method <name>|all``, ``--preset paper|cpu|smoke``,
  ``--data PATH``, ``--out DIR``, ``--seed``, ``--fresh``, ``--devices N``
  (local devices each training step is split among; default: all).
* ``ExperimentPreset``: what a preset means to the harness (which simulator
  data is the default, how many forces a split withholds, how many points
  the metric samples). The training budget itself is the method's preset of
  the same name.
* ``make_split``: the split with its name, options and the data's
  fingerprint (``NamedSplit``), which the run's record names.
* One function per job: ``fit_method`` (run directory
  ``<out>/runs/<method>``, reused or resumed unless ``--fresh``, claimed and
  recorded as ``python -m ssd_jax train`` does: ``ssd_jax.run_folder``, so
  that ``render``, ``evaluate``, ``estimate`` and ``view`` read it),
  ``reconstruct_scenes``, ``score_method`` (``ssd_jax.scoring``),
  ``export_meshes``, ``method_entry`` (the metrics.json entry), and
  ``run_split``, which chains them for every method and writes
  ``metrics.json``, ``table.md``, ``figures/`` and ``meshes/``.

Methods come from the registry (``ssd_jax.methods``) and are imported only
when asked for.

The output folder's files (the rule: no file the harness did not write is
deleted or overwritten):

* The harness lists every file it writes in the folder in
  ``harness_files.json`` (relative paths, recorded before the file is
  written). A folder written before that list existed counts as the
  harness's its ``metrics.json``, ``table.md`` and the figures and meshes
  that ``metrics.json`` names.
* Every name read from that list (or from an old ``metrics.json``) must be a
  plain relative path (no ``..``, no absolute path) that resolves inside the
  folder, links followed; one that does not is refused, naming the file that
  lists it, before anything is deleted. Every file written is checked the
  same way.
* It deletes only listed files: a listed mesh or figure that this run does
  not write again (a stale one of an earlier run). Anything else in the
  folder, in ``figures/`` and ``meshes/<method>/`` included, stays as it is.
* Where it would write a file that exists and is not listed (a user's file
  of the same name), it refuses (``OutputConflictError``) before writing it,
  naming the file; ``--fresh`` does not change that.
* ``metrics.json`` of another run (another experiment, split, options,
  preset, seed or data) is replaced only with ``--fresh``, and then with a
  line saying so; without it the run is refused before any training,
  naming the fields that differ.
* The folder is locked while the harness writes it (``run.lock``, as a
  training run's), so two runs on one ``--out`` cannot interleave.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import tempfile
import time
from pathlib import Path, PurePosixPath
from typing import Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from ssd_jax import methods, provenance, run_folder, scoring, sim, training
from ssd_jax.console import bounded_int
from ssd_jax.data.fingerprint import data_fingerprint
from ssd_jax.data import Dataset, Scene, load
from ssd_jax.io import export_mesh, read_json, write_json, write_text
from ssd_jax.methods import TrainedModel

METHODS = methods.names()
METHOD_CHOICES = METHODS + ("all",)
RESULTS_ROOT = Path("results")
PROGRESS_CHUNK = 8  # scenes per reconstruct call: the progress bar's step, not a memory bound
METRICS_FILE = "metrics.json"
TABLE_FILE = "table.md"
FIGURES_DIR = "figures"
MESHES_DIR = "meshes"
MANIFEST_FILE = "harness_files.json"  # the files the harness wrote in an output folder
IDENTITY_KEYS = ("experiment", "split", "options", "preset", "seed", "data")  # what makes two runs the same


class OutputConflictError(ValueError):
    """The output folder holds a file the harness did not write where it would write one, or the
    results of another run; the message names the file."""


@dataclasses.dataclass(frozen=True)
class ExperimentPreset:
    """What a preset name means to the harness; the method's preset of the same name trains."""

    name: str  # also the preset passed to each method's fit
    data_preset: str  # simulator preset of the default data (ssd_jax.sim.default_dataset_path)
    num_withheld: int  # forces withheld per object by the random/lowest/highest splits
    eval_points: int  # points sampled from each reconstructed mesh for the Chamfer distance
    figure_scenes: int  # test scenes drawn from three angles in figures/
    target: int  # default target object of object_gen (the paper's is object 2)
    render_repeats: int  # timed repeats of one reconstruction in efficiency


EXPERIMENT_PRESETS = {
    "paper": ExperimentPreset("paper", "paper", 5, scoring.EVAL_SURFACE_POINTS, 3, 2, 20),
    "cpu": ExperimentPreset("cpu", "paper", 5, scoring.EVAL_SURFACE_POINTS, 3, 2, 20),
    # The simulator's tiny data has 2 objects x 4 deformations: withhold one force, target object 1.
    "smoke": ExperimentPreset("smoke", "tiny", 1, 500, 2, 1, 3),
}


@dataclasses.dataclass(frozen=True)
class Settings:
    """The resolved common options of one experiment run."""

    methods: tuple[str, ...]
    preset: ExperimentPreset
    data_path: Path | None  # None only where the caller asked not to resolve the default
    seed: int
    fresh: bool
    progress: bool
    devices: int | None = None  # local devices training is split among; None: all of them


positive_int = bounded_int(1)  # an argparse type: an integer of at least 1

def add_common_options(parser: argparse.ArgumentParser) -> None:
    """Adds DESIGN.md's common options (and ``--quiet``) to ``parser``."""
    parser.add_argument("--method", choices=METHOD_CHOICES, default="ssd",
                        help="method to train and evaluate; 'all' = " + ", ".join(METHODS))
    parser.add_argument("--preset", choices=tuple(EXPERIMENT_PRESETS), default="cpu",
                        help="training budget: 'paper' (published schedule), 'cpu' (default, "
                             "minutes on a CPU), 'smoke' (seconds, tiny data, for tests)")
    parser.add_argument("--data", type=Path, default=None,
                        help="dataset (.npz or VIRDO .pickle/.pkl); default: the simulator's "
                             "dataset for the preset, generated and cached on first use")
    parser.add_argument("--out", type=Path, default=None, help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="seed of training and random splits")
    parser.add_argument("--fresh", action="store_true",
                        help="retrain from scratch instead of reusing or resuming a checkpoint")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--devices", type=positive_int, default=None, metavar="N",
                        help="local devices each training step is split among (default: all)")


def settings_from_args(args: argparse.Namespace, resolve_data: bool = True) -> Settings:
    """Resolves the parsed common options.

    Without ``--data`` the preset's simulator dataset is the data, generated
    here if not cached yet; ``resolve_data=False`` leaves it None instead.
    """
    preset = EXPERIMENT_PRESETS[args.preset]
    if args.data is not None:
        data_path = Path(args.data)
    else:
        data_path = default_data_path(preset) if resolve_data else None
    return Settings(
        methods=method_names(args.method),
        preset=preset,
        data_path=data_path,
        seed=args.seed,
        fresh=args.fresh,
        progress=not args.quiet,
        devices=args.devices,
    )


def method_names(choice: str) -> tuple[str, ...]:
    """``'all'`` → every method, otherwise the one named."""
    if choice == "all":
        return METHODS
    if choice not in METHODS:
        raise ValueError(f"unknown method {choice!r}; choose one of {', '.join(METHOD_CHOICES)}")
    return (choice,)


def default_data_path(preset: ExperimentPreset) -> Path:
    """The simulator's cached dataset for the preset, generated on first use."""
    return Path(sim.default_dataset_path(preset.data_preset))


def load_dataset(path: Path) -> Dataset:
    """Reads the dataset at ``path``, with an error naming the path if it is missing."""
    if not Path(path).exists():
        raise SystemExit(f"dataset {path} does not exist")
    return load(path)


@dataclasses.dataclass(frozen=True)
class NamedSplit:
    """A split with what a run's record says of it: its name, options and the data's fingerprint."""

    name: str
    options: dict
    data_fingerprint: str  # ssd_jax.data_fingerprint of the whole dataset
    train: Dataset
    test: Dataset


def make_split(name: str, dataset: Dataset, **options) -> NamedSplit:
    """``ssd_jax.data.splits.make(name, dataset, **options)`` with its name: the only way splits are built."""
    from ssd_jax.data import splits

    split = splits.make(name, dataset, **options)
    return NamedSplit(name, options, data_fingerprint(dataset), split.train, split.test)


def scene_name(object_id: int, deform_id: int | None) -> str:
    """File-name stem of a scene: ``obj2_def48`` or ``obj2_nominal``."""
    return f"obj{object_id}_nominal" if deform_id is None else f"obj{object_id}_def{deform_id}"


def now_iso() -> str:
    """The current UTC time, ISO 8601, to the second."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------- the output folder's files


def _relative(out_dir: Path, path: Path) -> str:
    """``path`` relative to ``out_dir``, as the manifest lists it (POSIX separators)."""
    return Path(path).relative_to(out_dir).as_posix()


def _is_plain_relative(name: str) -> bool:
    """Whether ``name`` is a relative POSIX path written the one way ``_relative`` writes it: no
    ``..``, ``.``, empty part, backslash or leading slash."""
    path = PurePosixPath(name)
    return bool(name) and "\\" not in name and path.as_posix() == name and not path.is_absolute() \
        and ".." not in path.parts


def _resolves_inside(out_dir: Path, name: str) -> bool:
    """Whether ``out_dir / name``, links followed, lies inside ``out_dir``."""
    return (out_dir / name).resolve().is_relative_to(out_dir.resolve())


def path_inside(out_dir: Path, name, source: Path) -> Path:
    """``out_dir / name`` for ``name`` (an entry of ``source``, a record the harness keeps of the
    folder) that is a plain relative path resolving inside ``out_dir``, links followed; else
    ``OutputConflictError`` naming ``source`` and the entry."""
    if isinstance(name, str) and _is_plain_relative(name) and _resolves_inside(out_dir, name):
        return out_dir / name
    raise OutputConflictError(f"{source}: lists {name!r}, which is not a file inside {out_dir} (a path with "
                              "'..', an absolute path or a link out of it); the harness deletes and overwrites "
                              "only its own files there: remove the entry or choose another --out")


def harness_document(path: Path) -> dict | None:
    """The metrics document at ``path`` if it is one the harness writes (a JSON object with
    ``experiment`` and ``methods``), else None (missing, unreadable or something else)."""
    try:
        document = read_json(path)
    except (OSError, ValueError):
        return None
    if not isinstance(document, dict) or not isinstance(document.get("methods"), dict) \
            or "experiment" not in document:
        return None
    return document


def owned_files(out_dir: Path) -> set[str]:
    """The files the harness wrote in ``out_dir`` (relative paths): its manifest; for a folder
    written before manifests, metrics.json, table.md and the figures and meshes metrics.json names."""
    manifest = out_dir / MANIFEST_FILE
    if manifest.exists():
        try:
            names = read_json(manifest)["files"]
            listed = set(names) if isinstance(names, list) else None
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise OutputConflictError(f"{manifest}: unreadable ({error!r}); the harness cannot tell "
                                      "its files from others: choose another --out") from None
        if listed is None:
            raise OutputConflictError(f"{manifest}: 'files' is not a list; the harness cannot tell its files "
                                      "from others: choose another --out")
        return {_checked(out_dir, name, manifest) for name in sorted(listed, key=str)}
    previous = harness_document(out_dir / METRICS_FILE)
    if previous is None:
        return set()
    named = {METRICS_FILE, TABLE_FILE, *previous.get("figures", [])}
    for entry in previous["methods"].values():
        named.update(scene["mesh"] for scene in entry.get("per_scene", []) if "mesh" in scene)
    return {_checked(out_dir, name, out_dir / METRICS_FILE) for name in sorted(named, key=str)}


def _checked(out_dir: Path, name, source: Path) -> str:
    """``name`` itself once ``path_inside`` has found it inside ``out_dir``."""
    path_inside(out_dir, name, source)
    return name


def _save_owned(out_dir: Path, files: set[str]) -> None:
    write_json({"about": "the files the experiments harness wrote in this folder; it deletes or "
                         "overwrites no other", "files": sorted(files)}, out_dir / MANIFEST_FILE)


def _foreign_files_message(out_dir: Path, foreign: Sequence[str]) -> str:
    shown = ", ".join(str(out_dir / name) for name in foreign[:3])
    more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
    return (f"{shown}{more}: not written by the harness (not in {out_dir / MANIFEST_FILE}), and the run would "
            "write there; move them or choose another --out")


def claim(out_dir: Path, paths: Iterable[Path]) -> None:
    """Records ``paths`` (inside ``out_dir``) as the harness's before it writes them; refuses
    (``OutputConflictError``), recording nothing, where one exists and is not the harness's."""
    owned = owned_files(out_dir)
    wanted = {_relative(out_dir, path) for path in paths}
    outside = sorted(name for name in wanted if not _resolves_inside(out_dir, name))
    if outside:
        raise OutputConflictError(f"{out_dir / outside[0]}: resolves to {(out_dir / outside[0]).resolve()}, outside "
                                  f"{out_dir} (through a link); the harness writes only inside its folder: "
                                  "choose another --out")
    foreign = sorted(name for name in wanted - owned if (out_dir / name).exists())
    if foreign:
        raise OutputConflictError(_foreign_files_message(out_dir, foreign))
    if not wanted <= owned or not (out_dir / MANIFEST_FILE).exists():
        _save_owned(out_dir, owned | wanted)


def remove_stale(out_dir: Path, folder: Path, keep: Iterable[Path]) -> None:
    """Deletes the harness's own files under ``folder`` that are not in ``keep`` (stale ones of an
    earlier run) and forgets them; a file the harness did not write is never touched."""
    owned = owned_files(out_dir)
    prefix = _relative(out_dir, folder) + "/"
    kept = {_relative(out_dir, path) for path in keep}
    stale = {name for name in owned if name.startswith(prefix) and name not in kept}
    for name in stale:
        path_inside(out_dir, name, out_dir / MANIFEST_FILE).unlink(missing_ok=True)
    if stale:
        _save_owned(out_dir, owned - stale)


def identity_differences(previous: dict, identity: dict) -> list[str]:
    """Where an earlier metrics document's run differs from ``identity``, as ``"split: "known" ->
    "highest""`` (the data compared as resolved files)."""
    differences = []
    for key in IDENTITY_KEYS:
        before, now = previous.get(key), identity.get(key)
        same = (sim.resolve_data_path(before or "") == sim.resolve_data_path(now)) if key == "data" \
            else before == now
        if not same:
            differences.append(f"{key}: {json.dumps(before)} -> {json.dumps(now)}")
    return differences


def check_output_folder(out_dir: Path, identity: dict, method_names: Sequence[str],
                        scenes: Sequence[Scene], fresh: bool) -> None:
    """Refuses, before any training, an output folder where the run would overwrite a file the
    harness did not write (metrics.json, table.md, a mesh of a test scene) or, without ``fresh``,
    the results of another run; with ``fresh`` it says which results it replaces."""
    planned = [METRICS_FILE, TABLE_FILE] + [
        f"{MESHES_DIR}/{name}/{scene_name(*scene.key)}.ply" for name in method_names for scene in scenes]
    owned = owned_files(out_dir)
    foreign = [name for name in planned if name not in owned and (out_dir / name).exists()]
    if foreign:
        raise OutputConflictError(_foreign_files_message(out_dir, foreign))
    previous = harness_document(out_dir / METRICS_FILE)
    differences = [] if previous is None else identity_differences(previous, identity)
    if differences and not fresh:
        raise OutputConflictError(
            f"{out_dir / METRICS_FILE} holds the results of another run ({'; '.join(differences)}); "
            "pass --fresh to replace them, or choose another --out")
    if differences:
        print(f"replacing {out_dir / METRICS_FILE} and {TABLE_FILE}: the results of another run "
              f"({'; '.join(differences)})", flush=True)


def device_options(settings: Settings) -> dict:
    """The keyword arguments of a method's ``fit`` that ``--devices`` asks for: ``{"devices": N}``,
    or none without the option (the method's default: all local devices)."""
    return {} if settings.devices is None else {"devices": settings.devices}


def fit_method(module, split: NamedSplit, settings: Settings, run_dir: Path,
               preset=None) -> tuple[TrainedModel, float]:
    """(trained model, wall seconds): ``fit`` on the split's train scenes into ``run_dir`` (on
    ``settings.devices`` devices where given, else the method's default: all), with the preset of
    ``settings`` or ``preset`` (a name or the method's own config object) where given; the folder
    is claimed and recorded as ``python -m ssd_jax train`` does (``ssd_jax.run_folder``)."""
    started = time.perf_counter()
    with run_folder.claimed(run_dir):
        model = module.fit(split.train, run_dir, preset=settings.preset.name if preset is None else preset,
                           seed=settings.seed, fresh=settings.fresh, progress=settings.progress,
                           **device_options(settings))
    seconds = time.perf_counter() - started
    record = run_folder.RunRecord(model.method, str(Path(settings.data_path).resolve()), split.data_fingerprint,
                                  split.name, split.options)
    run_folder.write_record(run_dir, record, split.train)
    return model, seconds


def reconstruct_scenes(module, model: TrainedModel, scenes: Sequence[Scene],
                       progress: bool) -> tuple[list, float]:
    """(one result per scene, wall seconds): ``module.reconstruct`` in chunks a progress bar follows."""
    started = time.perf_counter()
    outputs: list = []
    with tqdm(total=len(scenes), desc=f"reconstruct {model.method}", unit="scene",
              disable=not progress) as bar:
        for start in range(0, len(scenes), PROGRESS_CHUNK):
            chunk = list(scenes[start:start + PROGRESS_CHUNK])
            result = list(module.reconstruct(model, chunk))
            if len(result) != len(chunk):
                raise RuntimeError(f"{model.method}.reconstruct returned {len(result)} results "
                                   f"for {len(chunk)} scenes")
            outputs.extend(result)
            bar.update(len(chunk))
    return outputs, time.perf_counter() - started


def score_method(name: str, scenes: Sequence[Scene], outputs: Sequence, settings: Settings
                 ) -> tuple[list[dict], list[dict], dict, float]:
    """(per_scene, failures, reconstructions by scene key, wall seconds) of one method's outputs."""
    started = time.perf_counter()
    scored = {}
    bar = tqdm(total=len(scenes), desc=f"score {name}", unit="scene", disable=not settings.progress)

    def keep(scene, reconstruction, entry):
        if "reason" not in entry:
            scored[scene.key] = reconstruction
        bar.update(1)

    with bar:
        per_scene, failures = scoring.score_all(outputs, scenes, settings.preset.eval_points,
                                                scoring.EVAL_SEED, on_scored=keep)
    return per_scene, failures, scored, time.perf_counter() - started


def export_meshes(name: str, per_scene: list[dict], reconstructions: dict, out_dir: Path) -> list[dict]:
    """Writes each scored reconstruction as ``meshes/<method>/<scene>.ply``; returns ``per_scene``
    with each entry's ``mesh`` path (relative to ``out_dir``) and ``watertight`` flag.

    The paths are claimed first (a file there that the harness did not write is refused); the
    harness's own meshes of scenes not written now (an earlier run's) are removed, nothing else.
    """
    mesh_dir = out_dir / MESHES_DIR / name
    keys = [(entry["object_id"], entry["deform_id"]) for entry in per_scene]
    targets = [mesh_dir / f"{scene_name(*key)}.ply" for key in keys]
    claim(out_dir, targets)
    mesh_dir.mkdir(parents=True, exist_ok=True)
    exported = []
    for entry, key, target in zip(per_scene, keys, targets):
        reconstruction = reconstructions[key]
        path = export_mesh(_exportable(reconstruction), target)
        watertight = bool(getattr(reconstruction, "is_watertight", False))
        exported.append({**entry, "watertight": watertight, "mesh": str(path.relative_to(out_dir))})
    remove_stale(out_dir, mesh_dir, targets)
    return exported


def write_figures(out_dir: Path, scenes: Sequence[Scene], meshes: dict, metrics: dict,
                  count: int) -> list[Path]:
    """The run's figures in ``out_dir/figures`` (``experiments.figures.write_run_figures``).

    Drawn into a temporary folder first, then each moved into place once its
    path is claimed, so that a file there the harness did not write is
    refused, never overwritten; the harness's own figures not drawn now (an
    earlier run's) are removed, nothing else.
    """
    from experiments import figures

    figure_dir = out_dir / FIGURES_DIR
    drawing = Path(tempfile.mkdtemp(prefix=".figures-", dir=out_dir))
    try:
        drawn = figures.write_run_figures(drawing, scenes, meshes, metrics, count)
        final = [figure_dir / path.relative_to(drawing) for path in drawn]
        claim(out_dir, final)
        for source, target in zip(drawn, final):
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(source, target)
    finally:
        shutil.rmtree(drawing, ignore_errors=True)  # the temporary folder made here
    remove_stale(out_dir, figure_dir, final)
    return final


def _exportable(reconstruction):
    """A trimesh object for a reconstruction: the mesh itself, or a point cloud of SurfacePoints."""
    if isinstance(reconstruction, methods.SurfacePoints):
        import trimesh

        return trimesh.PointCloud(reconstruction.points)
    return reconstruction


def method_entry(model: TrainedModel, per_scene: list[dict], failures: list[dict],
                 num_test_scenes: int, settings: Settings, run_dir: Path, out_dir: Path,
                 wall_seconds: dict, groups: Iterable[str] = ()) -> dict:
    """A method's entry of metrics.json: the summary of its scenes, their list, its facts."""
    entry = {
        **scoring.summary(per_scene, failures),
        "per_scene": per_scene,
        "failures": failures,
        "num_test_scenes": num_test_scenes,
        "params": int(model.num_params),
        "train_seconds": float(model.train_seconds),
        "epochs": int(model.epochs),
        "preset": settings.preset.name,
        "run_dir": str(run_dir.relative_to(out_dir)),  # relative to the metrics.json folder
        "wall_seconds": wall_seconds,
    }
    for group in groups:
        entry[group] = scoring.group_summary(per_scene, failures, scoring.SCENE_GROUPS[group])
    return entry


def entry_provenance(experiment_module: str, method: str) -> dict:
    """The ``provenance`` of a method's entry made now by ``experiment_module`` (e.g.
    "experiments.force_gen"): the commit and the fingerprint of the experiment's and the method's code
    (``ssd_jax.provenance``), which ``experiments.report --check`` compares with the checkout's."""
    return provenance.provenance(provenance.method_roots(experiment_module, method))


@dataclasses.dataclass
class MethodRun:
    """One method's outcome on one split: its metrics entry and its reconstructions by scene key."""

    metrics: dict
    meshes: dict  # (object_id, deform_id) -> mesh (or SurfacePoints), successful scenes only


def run_method(name: str, split, settings: Settings, out_dir: Path,
               groups: Iterable[str] = ()) -> MethodRun:
    """fit → reconstruct → score → export → entry, for one method."""
    module = methods.get(name)
    run_dir = out_dir / "runs" / name
    model, fit_wall = fit_method(module, split, settings, run_dir)
    test_scenes = list(split.test.scenes)
    outputs, reconstruct_wall = reconstruct_scenes(module, model, test_scenes, settings.progress)
    per_scene, failures, reconstructions, score_wall = score_method(name, test_scenes, outputs,
                                                                    settings)
    per_scene = export_meshes(name, per_scene, reconstructions, out_dir)
    wall = {"fit": fit_wall, "reconstruct": reconstruct_wall, "evaluate": score_wall}
    entry = method_entry(model, per_scene, failures, len(test_scenes), settings, run_dir,
                         out_dir, wall, groups)
    return MethodRun(entry, reconstructions)


def kept_methods(out_dir: Path, identity: dict, rerun: Sequence[str]) -> dict:
    """Entries of methods not rerun now, from an earlier metrics.json of the same run.

    ``--method virdo`` after ``--method ssd`` in one folder keeps SSD's entry,
    provided experiment, split, options, preset, seed and data are the same.
    """
    previous = harness_document(out_dir / METRICS_FILE)
    if previous is None or identity_differences(previous, identity):
        return {}
    return {name: entry for name, entry in previous["methods"].items() if name not in rerun}


def load_meshes(out_dir: Path, entry: dict) -> dict:
    """The reconstructions a kept entry exported, by scene key: meshes, and point clouds (the
    nearest baseline's) as ``SurfacePoints`` (their normals are not exported: zeros)."""
    import trimesh

    loaded = {}
    for e in entry["per_scene"]:
        shape = trimesh.load(path_inside(out_dir, e["mesh"], out_dir / METRICS_FILE), process=False)
        if isinstance(shape, trimesh.PointCloud):
            points = np.asarray(shape.vertices, np.float32)
            shape = methods.SurfacePoints(points, np.zeros_like(points))
        loaded[(e["object_id"], e["deform_id"])] = shape
    return loaded


def run_split(experiment: str, split_name: str, split, settings: Settings, out_dir: Path,
              options: dict, render_table: Callable[[dict], str],
              groups: Iterable[str] = ()) -> dict:
    """Runs every method of ``settings`` on ``split`` and writes the run's files to ``out_dir``.

    The folder is locked meanwhile, and its files follow the module
    docstring's rule (no file the harness did not write is deleted or
    overwritten; another run's results only with ``--fresh``).

    Args:
      experiment: module name, e.g. "force_gen".
      split_name: the name given to ``splits.make``.
      split: its ``Split(train, test)``.
      out_dir: receives metrics.json, table.md, figures/, meshes/, runs/<method>/.
      options: the split's options, recorded (e.g. {"num_withheld": 5}).
      render_table: metrics document -> markdown of the paper's table.
      groups: scene groups reported apart (Table I: "nominal", "deformed").

    Returns:
      The metrics document written to ``out_dir/metrics.json``.
    """
    out_dir = Path(out_dir)
    with training.run_dir_lock(out_dir):
        return _run_split_locked(experiment, split_name, split, settings, out_dir, options, render_table,
                                 groups)


def _run_split_locked(experiment: str, split_name: str, split, settings: Settings, out_dir: Path,
                      options: dict, render_table: Callable[[dict], str], groups: Iterable[str]) -> dict:
    """``run_split``'s body, run while the folder's lock is held."""
    started_at, started = now_iso(), time.perf_counter()
    identity = {"experiment": experiment, "split": split_name, "options": options,
                "preset": settings.preset.name, "seed": settings.seed,
                "data": sim.portable_data_path(settings.data_path)}
    check_output_folder(out_dir, identity, settings.methods, split.test.scenes, settings.fresh)
    kept = kept_methods(out_dir, identity, settings.methods)
    runs = {name: run_method(name, split, settings, out_dir, groups) for name in settings.methods}
    for name, run in runs.items():
        run.metrics["provenance"] = entry_provenance(f"experiments.{experiment}", name)
    metrics = {name: kept[name] if name in kept else runs[name].metrics
               for name in METHODS if name in kept or name in runs}
    meshes = {name: runs[name].meshes if name in runs else load_meshes(out_dir, metrics[name])
              for name in metrics}
    scenes = list(split.test.scenes)
    figure_paths = write_figures(out_dir, scenes, meshes, metrics, settings.preset.figure_scenes)
    document = {
        **identity,
        "units": scoring.UNITS,
        "methods": metrics,
        "eval": {"num_points": settings.preset.eval_points, "seed": scoring.EVAL_SEED,
                 "std": scoring.STD_NOTE, "fscore_taus": list(scoring.FSCORE_TAUS)},
        "num_train_scenes": len(split.train.scenes),
        "num_test_scenes": len(scenes),
        "figures": [str(path.relative_to(out_dir)) for path in figure_paths],
        "started": started_at,
        "finished": now_iso(),
        "wall_seconds": time.perf_counter() - started,
    }
    table = render_table(document)
    claim(out_dir, [out_dir / METRICS_FILE, out_dir / TABLE_FILE])
    write_json(document, out_dir / METRICS_FILE)
    write_text(table, out_dir / TABLE_FILE)
    return document


def print_summary(document: dict, out_dir: Path) -> None:
    """One line per method: mean ± std, failures, wall time; then where the files are."""
    for name, entry in document["methods"].items():
        mean, std = entry["cd_mean"], entry["cd_std"]
        cd = "no successful scene" if mean is None else f"CD x1e3 {mean:.4g} ± {std:.4g}"
        print(f"{document['experiment']} {document['split']} {name}: {cd}, "
              f"{entry['num_failures']} failure(s) of {entry['num_test_scenes']} scenes, "
              f"{sum(entry['wall_seconds'].values()):.1f} s")
    print(f"wrote {out_dir}/metrics.json, table.md, figures/, meshes/")


def default_out(experiment: str, name: str) -> Path:
    """``results/<experiment>/<name>``."""
    return RESULTS_ROOT / experiment / name

