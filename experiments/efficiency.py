"""Table IV: parameters, training time and rendering time of each method.

Parameters and training time are read from the training runs that the other
experiments left under ``--results`` (every ``metrics.json`` found there):
for each method, the newest run of the chosen preset, preferring
``shape_recon`` (trained on every scene, like the paper's timing), then
``force_gen`` and ``object_gen``. A method with no run is trained now on the
``known`` split into ``<out>/runs/<method>``.

Rendering time is measured now, on this machine: the run's model is loaded
again (``fit`` reuses the finished checkpoint), one deformed test scene is
reconstructed once to compile, then ``--repeats`` more times; each timing
ends after ``jax.block_until_ready`` on the result (a mesh of host arrays),
and the median is reported, seconds per reconstruction.

    python -m experiments.efficiency [--method ssd|virdo|nearest|all] [--preset paper|cpu|smoke]
                                     [--results DIR] [--repeats N] [--out DIR] ...

Writes ``results/efficiency/`` by default: ``metrics.json`` and ``table.md``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax

from experiments import cli, common, tables
from ssd_jax import methods, sim
from ssd_jax.io import read_json, write_json, write_text
from ssd_jax.methods import ReconstructionFailure

EXPERIMENT = "efficiency"
SOURCE_PREFERENCE = ("shape_recon", "force_gen", "object_gen")


def find_runs(results_root: Path) -> list[dict]:
    """Every method run recorded under ``results_root``: one entry per (metrics.json, method)."""
    runs = []
    for path in sorted(Path(results_root).rglob("metrics.json")):
        document = read_json(path)
        if document.get("experiment") not in SOURCE_PREFERENCE:
            continue
        for method, entry in document["methods"].items():
            runs.append({
                "metrics": str(path), "experiment": document["experiment"],
                "split": document["split"], "options": document["options"],
                "data": document["data"], "seed": document["seed"], "preset": entry["preset"],
                "method": method, "run_dir": str(path.parent / entry["run_dir"]),
                "params": entry["params"], "train_seconds": entry["train_seconds"],
                "epochs": entry["epochs"], "num_train_scenes": document["num_train_scenes"],
                "finished": document["finished"],
            })
    return runs


def choose_run(runs: list[dict], method: str, preset: str) -> dict | None:
    """The run Table IV reads for ``method``: preferred experiment first, newest within it."""
    candidates = [r for r in runs if r["method"] == method and r["preset"] == preset
                  and Path(r["run_dir"]).exists()]
    if not candidates:
        return None
    return min(candidates, key=lambda r: (SOURCE_PREFERENCE.index(r["experiment"]),
                                          _negated_time(r["finished"])))


def _negated_time(iso: str) -> float:
    """Sort key that puts the newest ISO timestamp first."""
    from datetime import datetime

    return -datetime.fromisoformat(iso).timestamp()


def time_reconstruction(module, model, scene, repeats: int) -> tuple[list[float], str | None]:
    """Seconds of ``repeats`` single-scene reconstructions, after one warm-up (compile) call,
    and the failure's reason when the method gives no mesh for the scene (None otherwise):
    the time of a failed reconstruction is not a rendering time."""
    (warm_up,) = jax.block_until_ready(module.reconstruct(model, [scene]))
    failure = warm_up.reason if isinstance(warm_up, ReconstructionFailure) else None
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(module.reconstruct(model, [scene]))
        seconds.append(time.perf_counter() - started)
    return seconds, failure


def measure_method(method: str, run: dict | None, settings: common.Settings, out_dir: Path,
                   repeats: int) -> dict:
    """Table IV entry of one method: parameters and training time of its run, rendering now."""
    module = methods.get(method)
    if run is None:
        data_path = settings.data_path or common.default_data_path(settings.preset)
        split_name, options, seed = "known", {}, settings.seed
        run_dir, preset, source = out_dir / "runs" / method, settings.preset.name, None
    else:
        data_path, split_name, options = sim.resolve_data_path(run["data"]), run["split"], run["options"]
        seed, run_dir, preset, source = run["seed"], Path(run["run_dir"]), run["preset"], run
    split = common.make_split(split_name, common.load_dataset(data_path), **options)
    if source is None:  # trained here: through the harness, so that the run carries its record
        model, _ = common.fit_method(module, split, settings, run_dir, preset=preset)
    else:
        model = module.fit(split.train, run_dir, preset=preset, seed=seed, fresh=False,
                           progress=settings.progress, **common.device_options(settings))
    if source is not None and model.epochs != source["epochs"]:
        raise SystemExit(f"{method}: the checkpoint in {run_dir} has {model.epochs} epochs but "
                         f"{source['metrics']} recorded {source['epochs']}; rerun that experiment")
    deformed = [s for s in split.test.scenes if not s.is_nominal] or list(split.test.scenes)
    scene = deformed[0]
    seconds, failure = time_reconstruction(module, model, scene, repeats)
    return {
        "params": int(model.num_params),
        "train_seconds": float(model.train_seconds),
        "train_hours": float(model.train_seconds) / 3600.0,
        "epochs": int(model.epochs),
        "render_seconds": statistics.median(seconds),
        "render_seconds_all": seconds,
        "render_repeats": repeats,
        "render_failure": failure,
        "render_scene": {"object_id": scene.object_id, "deform_id": scene.deform_id},
        "preset": preset,
        "run_dir": str(run_dir),
        "source_metrics": None if source is None else source["metrics"],
        "source_split": split_name,
        "data": sim.portable_data_path(data_path),
        "num_train_scenes": len(split.train.scenes),
    }


def render_table(document: dict) -> str:
    """table.md: Table IV with the paper's numbers beside ours, then where each number came from."""
    lines = ["# Table IV: model parameters, training and rendering times\n",
             tables.table_iv(document["methods"]),
             f"Rendering: median of {document['repeats']} single-scene reconstructions on "
             f"`{document['device']}` (the paper: a laptop NVIDIA A2000 GPU). Training: wall time "
             "of the run read, summed over resumed sessions.\n"]
    for method, entry in document["methods"].items():
        source = entry["source_metrics"] or "trained by this run on split `known`"
        lines.append(f"- {method}: {entry['epochs']} epochs on {entry['num_train_scenes']} scenes, "
                     f"preset `{entry['preset']}`, from {source}; render times (s) "
                     + ", ".join(f"{s:.4g}" for s in entry["render_seconds_all"])
                     + (f"; no mesh: {entry['render_failure']}" if entry.get("render_failure") else ""))
    lines.append("\nEvery run found:\n")
    lines.append("| metrics | method | preset | params | epochs | training s |")
    lines.append("|---|---|---|---|---|---|")
    lines += [f"| {r['metrics']} | {r['method']} | {r['preset']} | {r['params']:,} | "
              f"{r['epochs']} | {r['train_seconds']:.1f} |" for r in document["runs"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    """Builds Table IV; returns the metrics document written."""
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{EXPERIMENT}",
                                     description="Table IV: parameters, training, rendering")
    parser.add_argument("--results", type=Path, default=common.RESULTS_ROOT,
                        help="where the other experiments' runs are searched (default results/)")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    settings = common.settings_from_args(args, resolve_data=False)
    repeats = settings.preset.render_repeats
    out_dir = Path(args.out or Path(args.results) / EXPERIMENT)
    started_at, started = common.now_iso(), time.perf_counter()
    runs = find_runs(args.results)
    methods = {}
    for method in settings.methods:
        run = None if args.fresh else choose_run(runs, method, settings.preset.name)
        if run is None:
            print(f"{method}: no '{settings.preset.name}' run under {args.results}; training "
                  f"one on split 'known'")
        methods[method] = {**measure_method(method, run, settings, out_dir, repeats),
                           "provenance": common.entry_provenance("experiments.efficiency", method)}
    document = {
        "experiment": EXPERIMENT,
        "split": None,
        "units": {"params": "count", "train_seconds": "s", "render_seconds": "s per mesh"},
        "methods": methods,
        "preset": settings.preset.name,
        "seed": settings.seed,
        "repeats": repeats,
        "device": str(jax.devices()[0].device_kind),
        "runs": runs,
        "started": started_at,
        "finished": common.now_iso(),
        "wall_seconds": time.perf_counter() - started,
    }
    write_json(document, out_dir / "metrics.json")
    write_text(render_table(document), out_dir / "table.md")
    for method, entry in methods.items():
        print(f"{method}: {entry['params']:,} parameters, training {entry['train_hours']:.3f} h, "
              f"rendering {entry['render_seconds']:.4g} s (median of {repeats})")
    print(f"wrote {out_dir}/metrics.json, table.md")
    return document


if __name__ == "__main__":
    cli.run(main)
