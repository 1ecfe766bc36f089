"""State estimation: each method's whole shape from a partial point cloud and the measured force.

    python -m experiments.state_estimation [--split random] [--visibility all] [--noise 0]
        [--method ssd|virdo|nearest|all] [--preset cpu] [--data PATH] [--out DIR] [--seed 0]

Each method is trained on the split's training scenes (or its run in
``DIR/runs/<method>`` reused, as every experiment does); SSD with the template
of ``SSD_TRAINING_OVERRIDES`` (recorded in its entry). For every test
scene and visibility level (``ssd_jax.data.partial``: full, camera,
occluded) the scene's surface is observed from its camera (seeded by
``--seed``, with ``--noise`` Gaussian noise), and the method's ``estimate``
gets only the object id, the measured force and those points: never the
contact. A method that names estimate strategies (``ESTIMATE_STRATEGIES``:
name -> what it does, e.g. SSD's ``anchored``, which starts from a retrieved
training scene, and ``template``, which retrieves nothing) is run once per
strategy, each a row of its own, so that the table separates what retrieval
does (the ``nearest`` row) from what a method adds to it. The estimate is
scored like a reconstruction, against the scene's *whole* ground-truth
surface (CD x 1e3, F-score, normal consistency), and timed from the call to
the finished mesh.

Writes to ``DIR`` (default ``results/state_estimation/<split>``):
metrics.json (the harness's schema: one entry per method, with one entry per
strategy under ``strategies``, ``UNNAMED`` for a method without named ones:
``per_scene`` rows carrying their ``visibility``, a summary per level under
``visibility`` with the median and mean seconds per estimate), table.md (a
row per method and strategy) and figures/ (observed points, estimate and
ground truth of a few scenes per level, every row of the document drawn: a
method kept from an earlier invocation estimates the drawn scenes again from
its run). The folder follows the harness's rules
(``experiments.common``): locked while written, no file it did not write
replaced, another run's results replaced only with ``--fresh``, and the
entries of methods not rerun kept (``--method virdo`` after ``--method ssd``).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from experiments import cli, common, force_gen, paper_numbers  # noqa: E402
from experiments.figures import METHOD_ORDER  # noqa: E402
from ssd_jax import methods, scoring, sim, training  # noqa: E402
from ssd_jax.data import Scene, partial  # noqa: E402
from ssd_jax.io import markdown_table, write_json, write_text  # noqa: E402
from ssd_jax.methods import ReconstructionFailure, SurfacePoints  # noqa: E402
from ssd_jax.ssd import config as ssd_configs  # noqa: E402

EXPERIMENT = "state_estimation"
SPLITS = paper_numbers.TABLE_II_SPLITS
FIGURE_POINTS = 4000  # points of each cloud drawn in a figure
# SSD trains here with the cylinder template of radius 0.5 and no L_tv, not the ``cpu`` preset's envelopes, its
# other settings the preset's: docs/results/state_estimation.md, section 7, says why the radius; the envelopes
# have not been evaluated for state estimation yet.
SSD_TRAINING_OVERRIDES = {"template": "cylinder", "template_radius": 0.5, "template_vec_weight": 0.0}
UNNAMED = "estimate"  # the one strategy of a method that names none


def training_preset(name: str, settings: common.Settings):
    """What ``name`` trains with here: its preset's name, or for SSD its preset with
    ``SSD_TRAINING_OVERRIDES`` (an SSDConfig)."""
    if name != "ssd":
        return settings.preset.name
    return ssd_configs.preset(settings.preset.name, seed=settings.seed, **SSD_TRAINING_OVERRIDES)


def observations(scenes: Sequence[Scene], level: str, seed: int, noise: float) -> list[np.ndarray]:
    """Each scene's observed points at ``level`` (``ssd_jax.data.partial.observe``)."""
    return [partial.observe(scene, level, seed=seed, noise_std=noise) for scene in scenes]


def strategies(module) -> dict[str, str]:
    """The method's estimate strategies, name -> what it does: its ``ESTIMATE_STRATEGIES``, or
    ``UNNAMED`` alone."""
    return dict(getattr(module, "ESTIMATE_STRATEGIES", {UNNAMED: "the method's estimate"}))


def estimator(module, strategy: str):
    """``module.estimate`` with the strategy named, for a method that names strategies."""
    if not hasattr(module, "ESTIMATE_STRATEGIES"):
        return module.estimate
    return functools.partial(module.estimate, strategy=strategy)


def timed_estimates(estimate, model, scenes: Sequence[Scene], observed: Sequence[np.ndarray],
                    progress: bool, label: str) -> tuple[list, list[float]]:
    """(one ``estimate`` per scene, seconds per estimate, the mesh or point answer included); the first call
    compiles, so it runs once untimed before the clock starts."""
    if scenes:
        estimate(model, scenes[0].object_id, scenes[0].force, observed[0])
    results, seconds = [], []
    for scene, points in tqdm(list(zip(scenes, observed)), desc=label, unit="scene", disable=not progress):
        start = time.perf_counter()
        results.append(estimate(model, scene.object_id, scene.force, points))
        seconds.append(time.perf_counter() - start)
    return results, seconds


def level_entry(per_scene: list[dict], failures: list[dict], seconds: list[float]) -> dict:
    """One visibility level's summary: the scoring summary plus the seconds per estimate."""
    return {**scoring.summary(per_scene, failures),
            "seconds_median": statistics.median(seconds) if seconds else None,
            "seconds_mean": statistics.fmean(seconds) if seconds else None}


def strategy_entry(estimate, model, scenes: Sequence[Scene], levels: Sequence[str], observed: dict,
                   settings: common.Settings, label: str) -> tuple[dict, dict]:
    """(one strategy's entry: its summary, per level and per scene; {level: its estimates})."""
    per_scene, failures, by_level, estimates = [], [], {}, {}
    for level in levels:
        results, seconds = timed_estimates(estimate, model, scenes, observed[level], settings.progress,
                                           f"estimate {label} ({level})")
        scored, failed = scoring.score_all(results, scenes, settings.preset.eval_points, scoring.EVAL_SEED)
        timing = {scene.key: s for scene, s in zip(scenes, seconds)}
        for entry in scored + failed:
            entry.update(visibility=level, seconds=timing[(entry["object_id"], entry["deform_id"])])
        per_scene += scored
        failures += failed
        by_level[level] = level_entry(scored, failed, seconds)
        estimates[level] = results
    return {**scoring.summary(per_scene, failures), "visibility": by_level, "per_scene": per_scene,
            "failures": failures}, estimates


def run_method(name: str, split, levels: Sequence[str], observed: dict, settings: common.Settings,
               out_dir: Path) -> tuple[dict, dict]:
    """(metrics entry, {strategy: {level: estimates}}) of one method over every strategy and level."""
    module = methods.get(name)
    run_dir = out_dir / "runs" / name
    model, _ = common.fit_method(module, split, settings, run_dir, preset=training_preset(name, settings))
    scenes = list(split.test.scenes)
    rows, estimates = {}, {}
    for strategy, description in strategies(module).items():
        rows[strategy], estimates[strategy] = strategy_entry(estimator(module, strategy), model, scenes, levels,
                                                             observed, settings, f"{name} {strategy}")
        rows[strategy]["description"] = description
    entry = {
        "strategies": rows,
        "num_test_scenes": len(scenes),
        "params": int(model.num_params),
        "train_seconds": float(model.train_seconds),
        "epochs": int(model.epochs),
        "preset": settings.preset.name,
        **({"training_overrides": SSD_TRAINING_OVERRIDES} if name == "ssd" else {}),
        "run_dir": str(run_dir.relative_to(out_dir)),
    }
    return entry, estimates


def kept_estimates(name: str, entry: dict, out_dir: Path, scenes: Sequence[Scene], observed: dict) -> dict:
    """{strategy: {level: estimates of ``scenes``}} of a method kept from an earlier invocation, from its run."""
    module = methods.get(name)
    model = module.load(out_dir / entry["run_dir"])
    return {strategy: {level: [estimator(module, strategy)(model, s.object_id, s.force, points)
                               for s, points in zip(scenes, clouds)] for level, clouds in observed.items()}
            for strategy in entry["strategies"]}


def row_label(name: str, strategy: str) -> str:
    """A table's or figure's name of one method's strategy: "SSD, anchored"; the method's alone where
    it names no strategy."""
    method = paper_numbers.METHOD_NAMES.get(name, name)
    return method if strategy == UNNAMED else f"{method}, {strategy}"


def table_rows(document: dict) -> list[tuple[str, str, dict]]:
    """(method, strategy, entry) of every row of the document, methods in figure order."""
    names = [n for n in METHOD_ORDER if n in document["methods"]]
    names += [n for n in document["methods"] if n not in names]
    return [(name, strategy, entry) for name in names
            for strategy, entry in document["methods"][name]["strategies"].items()]


def _cloud(result) -> np.ndarray | None:
    """Points of an estimate to draw: a mesh's vertices, a point set's points; None for a failure."""
    if isinstance(result, ReconstructionFailure):
        return None
    points = result.points if isinstance(result, SurfacePoints) else result.vertices
    return np.asarray(points)


def _subsample(points: np.ndarray, count: int = FIGURE_POINTS) -> np.ndarray:
    return points if len(points) <= count else points[np.linspace(0, len(points) - 1, count).astype(int)]


def write_figure(path: Path, scene: Scene, level: str, observed: np.ndarray, estimates: dict,
                 document: dict) -> Path:
    """One scene at one level: a row per method and strategy, its estimate (blue) over the ground truth
    (grey) with the observed points (black), in the x-z and y-z views; ``estimates``: {(method,
    strategy): estimate}."""
    rows = [(name, strategy, entry) for name, strategy, entry in table_rows(document)
            if (name, strategy) in estimates]
    figure, axes = plt.subplots(len(rows), 2, figsize=(9, 1.9 * len(rows)), squeeze=False)
    truth, seen = _subsample(scene.surface), _subsample(observed)
    for row, (name, strategy, entry) in enumerate(rows):
        cloud = _cloud(estimates[name, strategy])
        scored = next((e for e in entry["per_scene"]
                       if e["visibility"] == level and (e["object_id"], e["deform_id"]) == scene.key), None)
        title = row_label(name, strategy) + (f": CD x 1e3 {scored['cd']:.3f}" if scored else ": failed")
        for column, (horizontal, vertical, label) in enumerate(((2, 0, "x-z"), (2, 1, "y-z"))):
            ax = axes[row, column]
            ax.scatter(truth[:, horizontal], truth[:, vertical], s=0.3, c="0.75", linewidths=0)
            if cloud is not None:
                shown = _subsample(cloud)
                ax.scatter(shown[:, horizontal], shown[:, vertical], s=0.3, c="tab:blue", linewidths=0)
            ax.scatter(seen[:, horizontal], seen[:, vertical], s=0.3, c="black", linewidths=0)
            ax.set_title(f"{title} ({label})", fontsize=8)
            ax.set_aspect("equal", adjustable="datalim")
            ax.tick_params(labelsize=6)
    figure.suptitle(f"{common.scene_name(*scene.key)}, {level} visibility: observed (black), estimate (blue), "
                    "ground truth (grey)", fontsize=9)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def render_table(document: dict) -> str:
    """table.md: CD x 1e3 (mean +- std) and the median seconds per estimate, per method, strategy and level,
    then what each strategy does."""
    levels = document["visibility_levels"]
    rows, notes = [], []
    for name, strategy, entry in table_rows(document):
        cells = [row_label(name, strategy)]
        for level in levels:
            summary = entry["visibility"][level]
            if summary["cd_mean"] is None:
                cells.append("all failed")
                continue
            failed = f", {summary['num_failures']} failed" if summary["num_failures"] else ""
            cells.append(f"{summary['cd_mean']:.4f} ± {summary['cd_std']:.4f} "
                         f"({summary['seconds_median']:.2f} s{failed})")
        rows.append(cells)
        notes.append(f"- {row_label(name, strategy)}: {entry['description']}")
    header = ["method", *[f"{level} visibility" for level in levels]]
    return (f"# State estimation on the {document['split']} split: the whole shape from a partial cloud\n\n"
            f"CD x 1e3 against the whole ground-truth surface (mean ± std over {document['num_test_scenes']} "
            "test scenes), and the median seconds per estimate (the mesh or point answer included). "
            "Contacts unknown; "
            f"observation seed {document['seed']}, noise std {document['noise_std']}.\n\n"
            + markdown_table(header, rows) + "\n\n" + "\n".join(notes) + "\n")


def main(argv: list[str] | None = None) -> dict:
    """Runs the estimation for every method and level asked; returns the metrics document."""
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{EXPERIMENT}", description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=SPLITS, default="random", help="the force_gen split whose test "
                        "scenes are observed (its training scenes train each method)")
    parser.add_argument("--visibility", choices=(*partial.VISIBILITY_LEVELS, "all"), default="all")
    parser.add_argument("--noise", type=float, default=0.0, help="Gaussian noise std of the observed points")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    if not args.noise >= 0:
        parser.error(f"--noise must be >= 0, got {args.noise}")
    settings = common.settings_from_args(args)
    levels = partial.VISIBILITY_LEVELS if args.visibility == "all" else (args.visibility,)
    split_options = force_gen.split_options(args.split, settings)
    split = common.make_split(args.split, common.load_dataset(settings.data_path), **split_options)
    out_dir = Path(args.out or common.default_out(EXPERIMENT, args.split))
    identity = {"experiment": EXPERIMENT, "split": args.split,
                "options": {**split_options, "visibility": list(levels), "noise_std": args.noise},
                "preset": settings.preset.name, "seed": settings.seed,
                "data": sim.portable_data_path(settings.data_path)}
    with training.run_dir_lock(out_dir):
        document = run_locked(split, levels, args.noise, identity, settings, out_dir)
    print(render_table(document))
    print(f"wrote {out_dir / common.METRICS_FILE}, {common.TABLE_FILE}, figures/")
    return document


def run_locked(split, levels: Sequence[str], noise: float, identity: dict, settings: common.Settings,
               out_dir: Path) -> dict:
    """``main``'s work while the output folder is locked: the harness's folder rules (``experiments.common``:
    no file it did not write is replaced; another run's results only with ``--fresh``), the estimates, the
    figures and the files; methods not rerun keep their entries of the same run."""
    scenes = list(split.test.scenes)
    common.check_output_folder(out_dir, identity, (), scenes, settings.fresh)
    kept = common.kept_methods(out_dir, identity, settings.methods)
    observed = {level: observations(scenes, level, settings.seed, noise) for level in levels}
    metrics, estimates = dict(kept), {}
    for name in settings.methods:
        metrics[name], estimates[name] = run_method(name, split, levels, observed, settings, out_dir)
        metrics[name]["provenance"] = common.entry_provenance("experiments.state_estimation", name)
    drawn = min(settings.preset.figure_scenes, len(scenes))
    for name in kept:  # the kept methods' estimates of the drawn scenes, so that every figure shows them all
        estimates[name] = kept_estimates(name, metrics[name], out_dir, scenes[:drawn], observed)
    document = {
        **identity, "visibility_levels": list(levels), "noise_std": noise, "units": scoring.UNITS,
        "methods": {name: metrics[name] for name in common.METHODS if name in metrics},
        "num_train_scenes": len(split.train.scenes), "num_test_scenes": len(scenes),
        "eval": {"num_points": settings.preset.eval_points, "seed": scoring.EVAL_SEED,
                 "fscore_taus": list(scoring.FSCORE_TAUS)},
    }
    figures = []
    for level in levels:
        for index in range(drawn):
            path = out_dir / "figures" / f"{level}_{common.scene_name(*scenes[index].key)}.png"
            common.claim(out_dir, [path])
            write_figure(path, scenes[index], level, observed[level][index],
                         {(name, strategy): by_level[level][index] for name, by_strategy in estimates.items()
                          for strategy, by_level in by_strategy.items()}, document)
            figures.append(path)
    common.remove_stale(out_dir, out_dir / "figures", figures)  # figures of an earlier run of the folder
    document["figures"] = [str(path.relative_to(out_dir)) for path in figures]
    common.claim(out_dir, [out_dir / common.METRICS_FILE, out_dir / common.TABLE_FILE])
    write_json(document, out_dir / common.METRICS_FILE)
    write_text(render_table(document), out_dir / common.TABLE_FILE)
    return document


if __name__ == "__main__":
    cli.run(main)
