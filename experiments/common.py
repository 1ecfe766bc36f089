"""The harness every experiment shares: options, data, and split → fit → reconstruct → score → write.

An experiment module only says which split(s) it builds and how its table
looks; everything else is here:

* ``add_common_options`` / ``settings_from_args``: the options of DESIGN.md
  ("Experiments"): ``--method <name>|all``, ``--preset paper|cpu|smoke``,
  ``--data PATH``, ``--out DIR``, ``--seed``, ``--fresh``.
* ``ExperimentPreset``: what a preset means to the harness (which simulator
  data is the default, how many forces a split withholds, how many points
  the metric samples). The training budget itself is the method's preset of
  the same name.
* One function per job: ``fit_method`` (run directory
  ``<out>/runs/<method>``, reused or resumed unless ``--fresh``),
  ``reconstruct_scenes``, ``score_method`` (``ssd_jax.scoring``),
  ``export_meshes``, ``method_entry`` (the metrics.json entry), and
  ``run_split``, which chains them for every method and writes
  ``metrics.json``, ``table.md``, ``figures/`` and ``meshes/``.

Methods come from the registry (``ssd_jax.methods``) and are imported only
when asked for.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import shutil
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from ssd_jax import methods, scoring, sim
from ssd_jax.data import Dataset, Scene, load
from ssd_jax.io import export_mesh, write_json, write_text
from ssd_jax.methods import TrainedModel

METHODS = methods.names()
METHOD_CHOICES = METHODS + ("all",)
RESULTS_ROOT = Path("results")
PROGRESS_CHUNK = 8  # scenes per reconstruct call: the progress bar's step, not a memory bound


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


def make_split(name: str, dataset: Dataset, **options):
    """``ssd_jax.data.splits.make(name, dataset, **options)``: the only way splits are built."""
    from ssd_jax.data import splits

    return splits.make(name, dataset, **options)


def scene_name(object_id: int, deform_id: int | None) -> str:
    """File-name stem of a scene: ``obj2_def48`` or ``obj2_nominal``."""
    return f"obj{object_id}_nominal" if deform_id is None else f"obj{object_id}_def{deform_id}"


def now_iso() -> str:
    """The current UTC time, ISO 8601, to the second."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def fit_method(module, split, settings: Settings, run_dir: Path) -> tuple[TrainedModel, float]:
    """(trained model, wall seconds): ``fit`` on the split's train scenes into ``run_dir``."""
    started = time.perf_counter()
    model = module.fit(split.train, run_dir, preset=settings.preset.name, seed=settings.seed,
                       fresh=settings.fresh, progress=settings.progress)
    return model, time.perf_counter() - started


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
    with each entry's ``mesh`` path (relative to ``out_dir``) and ``watertight`` flag."""
    mesh_dir = out_dir / "meshes" / name
    shutil.rmtree(mesh_dir, ignore_errors=True)  # no stale meshes of an earlier run
    mesh_dir.mkdir(parents=True)
    exported = []
    for entry in per_scene:
        key = (entry["object_id"], entry["deform_id"])
        reconstruction = reconstructions[key]
        path = export_mesh(_exportable(reconstruction), mesh_dir / f"{scene_name(*key)}.ply")
        watertight = bool(getattr(reconstruction, "is_watertight", False))
        exported.append({**entry, "watertight": watertight, "mesh": str(path.relative_to(out_dir))})
    return exported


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
    path = out_dir / "metrics.json"
    if not path.is_file():
        return {}
    previous = json.loads(path.read_text())
    same_data = sim.resolve_data_path(previous.get("data", "")) == sim.resolve_data_path(identity["data"])
    if not same_data or any(previous.get(key) != value for key, value in identity.items() if key != "data"):
        return {}
    return {name: entry for name, entry in previous["methods"].items() if name not in rerun}


def load_meshes(out_dir: Path, entry: dict) -> dict:
    """The reconstructions a kept entry exported, by scene key: meshes, and point clouds (the
    nearest baseline's) as ``SurfacePoints`` (their normals are not exported: zeros)."""
    import trimesh

    loaded = {}
    for e in entry["per_scene"]:
        shape = trimesh.load(out_dir / e["mesh"], process=False)
        if isinstance(shape, trimesh.PointCloud):
            points = np.asarray(shape.vertices, np.float32)
            shape = methods.SurfacePoints(points, np.zeros_like(points))
        loaded[(e["object_id"], e["deform_id"])] = shape
    return loaded


def run_split(experiment: str, split_name: str, split, settings: Settings, out_dir: Path,
              options: dict, render_table: Callable[[dict], str],
              groups: Iterable[str] = ()) -> dict:
    """Runs every method of ``settings`` on ``split`` and writes the run's files to ``out_dir``.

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
    from experiments import figures

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started_at, started = now_iso(), time.perf_counter()
    identity = {"experiment": experiment, "split": split_name, "options": options,
                "preset": settings.preset.name, "seed": settings.seed,
                "data": sim.portable_data_path(settings.data_path)}
    kept = kept_methods(out_dir, identity, settings.methods)
    runs = {name: run_method(name, split, settings, out_dir, groups) for name in settings.methods}
    metrics = {name: kept[name] if name in kept else runs[name].metrics
               for name in METHODS if name in kept or name in runs}
    meshes = {name: runs[name].meshes if name in runs else load_meshes(out_dir, metrics[name])
              for name in metrics}
    scenes = list(split.test.scenes)
    shutil.rmtree(out_dir / "figures", ignore_errors=True)  # no stale figures of an earlier run
    figure_paths = figures.write_run_figures(out_dir / "figures", scenes, meshes, metrics,
                                             settings.preset.figure_scenes)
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
    write_json(document, out_dir / "metrics.json")
    write_text(render_table(document), out_dir / "table.md")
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

