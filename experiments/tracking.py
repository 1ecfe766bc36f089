"""Tracking: each method's whole shape at every frame of a simulated depth stream and wrist force.

    python -m experiments.tracking [--split random] [--visibility camera] [--noise 0 0.005 0.01]
        [--outliers 0] [--up 30] [--down 15] [--orbit 0] [--data-seed 0] [--sequences N]
        [--tuning-sequences 6] [--single-shot-every K]
        [--method ssd|virdo|nearest|all] [--preset cpu] [--data PATH] [--out DIR] [--seed 0]

Each method is trained on the split's training scenes (or its run in
``DIR/runs/<method>`` reused, as every experiment does; SSD with the template
the state estimate trains with, ``experiments.state_estimation``). Every test
scene becomes a sequence (``ssd_jax.sim.sequence``): its load ramped from
zero to its force in ``--up`` frames and back in ``--down``, at its contact
patch, observed at ``--visibility`` from the scene's camera (turning
``--orbit`` degrees a frame), with each ``--noise`` level (one sequence per
level) and an ``--outliers`` share of stray points. The simulator is solved
again for the scenes' objects, so the data must be the simulator's
(``--sim-preset``, default the preset's, and ``--data-seed``): a scene whose
force is not the simulator's is refused before anything runs.

Per method, one ``ssd_jax.track.Tracker`` follows each sequence, frame by
frame, frames carrying up to twice the object's largest training force. Its
settings are the method's ``tuning_grid()`` entry of lowest mean CD on
sequences of ``--tuning-sequences`` deformed *training* scenes at the largest
noise level and the outlier share asked (the grid's every score recorded).
Every frame is scored against the frame's whole ground-truth surface (CD x
1e3 and F-score, ``ssd_jax.scoring``'s sampling) and timed from the call to
the finished answer, after a warm-up track of each object that compiles
what the frames run; the machine's matmul reference
(``benchmarks.common.matmul_gflops``) is measured before and after, since
latency is only comparable at the same reference. With
``--single-shot-every K`` every K-th frame is also estimated cold by each of
the method's ``estimate`` strategies, scored on the same frames.

Writes to ``DIR`` (default ``results/tracking/<split>``): metrics.json (the
harness's schema; per method ``per_frame`` rows with their noise level, a
summary per level under ``noise`` with the latency's median and 95th
percentile, the watertight share and the refused frames), table.md,
figures/cd_latency.png (CD and latency over the frames), figures/track.gif
(one sequence: observed points, the first method's answer, the ground
truth) and sequences/ (that sequence's file, for ``python -m ssd_jax
track``). The folder follows the harness's rules (``experiments.common``).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from benchmarks.common import matmul_gflops  # noqa: E402
from experiments import cli, common, force_gen, paper_numbers, state_estimation  # noqa: E402
from experiments.figures import METHOD_ORDER  # noqa: E402
from ssd_jax import methods, provenance, scoring, sim, training  # noqa: E402
from ssd_jax.chamfer import chamfer_from_distances, nearest_distances_kdtree  # noqa: E402
from ssd_jax.data import Scene, partial  # noqa: E402
from ssd_jax.data.sequence import FrameSequence, write_sequence  # noqa: E402
from ssd_jax.io import markdown_table, write_json, write_text  # noqa: E402
from ssd_jax.methods import ReconstructionFailure, SurfacePoints  # noqa: E402
from ssd_jax.sim import dataset as sim_dataset  # noqa: E402
from ssd_jax.sim.sequence import NOISE_LEVELS, SequenceOptions, simulate_sequences  # noqa: E402
from ssd_jax.track import TRACKERS, Tracker, force_limit_of, tracker_module  # noqa: E402

EXPERIMENT = "tracking"
TUNING_SEQUENCES = 6  # deformed training scenes whose sequences choose each method's settings (default)
WARM_UP_FRAMES = 3  # frames of an untimed track per object before the timed ones
FIGURE_POINTS = 3000  # points of each cloud drawn in the animation
MATMUL_SIZE = 512  # the matmul reference's size (benchmarks.common)


def check_simulated(scenes: Sequence[Scene], sim_preset: str, data_seed: int) -> None:
    """Refuses scenes whose force is not the simulator's (``sim_preset``, ``data_seed``) load case of
    their deformation: the sequences would ramp another scene."""
    config = sim_dataset.get_preset(sim_preset)
    cases = {}
    for scene in scenes:
        if scene.object_id not in cases:
            if scene.object_id >= len(config.utensil_names):
                raise ValueError(f"{scene.label}: simulator preset {sim_preset!r} has no object {scene.object_id}")
            cases[scene.object_id] = {c.deform_id: c.force for c in
                                      sim_dataset.object_load_cases(config, scene.object_id, data_seed)}
        force = cases[scene.object_id].get(scene.deform_id)
        if force is None or not np.allclose(force, scene.force, rtol=1e-5, atol=1e-6):
            raise ValueError(f"{scene.label}: its force is not the simulator's (preset {sim_preset!r}, seed "
                             f"{data_seed}); pass the --sim-preset and --data-seed the data was generated with")


def score_frame(answer, sequence: FrameSequence, frame: int, num_points: int) -> dict | str:
    """CD x 1e3, F-score and normal consistency of one frame's answer against the frame's ground-truth
    cloud (``ssd_jax.scoring``'s metrics), or why it has none."""
    if isinstance(answer, ReconstructionFailure):
        return answer.reason
    try:
        points, normals = scoring.sample_reconstruction(answer, num_points, scoring.EVAL_SEED)
    except ValueError as error:
        return str(error)
    truth = sequence.surface(frame)
    forward, backward = nearest_distances_kdtree(points, truth)
    return {"cd": 1e3 * chamfer_from_distances(forward, backward),
            "fscore": {scoring.tau_key(tau): scoring.fscore(forward, backward, tau) for tau in scoring.FSCORE_TAUS},
            "normal_consistency": scoring.normal_consistency(points, normals, truth, sequence.surface_normals(frame))}


def percentile(values: Sequence[float], share: float) -> float | None:
    """The ``share`` (0-100) percentile of ``values``, None when there are none."""
    return float(np.percentile(values, share)) if len(values) else None


def track_sequence(model, config, sequence: FrameSequence, force_limit: float | None, num_points: int,
                   noise: float, every: int = 1) -> tuple[list[dict], list[dict], list]:
    """(scored frames, failed frames, answers) of one tracked sequence; frames are timed and, every
    ``every``-th, scored."""
    tracker = Tracker(model, sequence.object_id, config, force_limit)
    scored, failed, answers = [], [], []
    for frame in range(len(sequence)):
        start = time.perf_counter()
        answer = tracker.update(sequence.observed[frame], sequence.force[frame])
        seconds = time.perf_counter() - start
        answers.append(answer)
        if frame % every:
            continue
        key = {"noise": noise, "object_id": sequence.object_id, "deform_id": sequence.deform_id, "frame": frame,
               "fraction": float(sequence.fraction[frame]), "seconds": seconds}
        metrics = score_frame(answer, sequence, frame, num_points)
        if isinstance(metrics, str):
            failed.append({**key, "reason": metrics})
        else:
            scored.append({**key, **metrics, "watertight": bool(getattr(answer, "is_watertight", False))})
    return scored, failed, answers


def level_entry(scored: list[dict], failed: list[dict]) -> dict:
    """One noise level's summary: the scoring summary, latency median and 95th percentile, the watertight
    share and the refused frames."""
    seconds = [e["seconds"] for e in scored + failed]
    return {**scoring.summary(scored, failed), "latency_median_s": percentile(seconds, 50),
            "latency_p95_s": percentile(seconds, 95),
            "watertight_share": statistics.fmean(e["watertight"] for e in scored) if scored else None,
            "refused": [{k: e[k] for k in ("object_id", "deform_id", "frame", "reason")} for e in failed]}


def choose_config(name: str, model, sequences: Sequence[FrameSequence], ranges: dict, num_points: int,
                  progress: bool) -> tuple[str, dict]:
    """(the label of the method's tuning-grid entry of lowest mean CD on ``sequences``, every label's mean
    CD, None where all its frames failed)."""
    grid = tracker_module(name).tuning_grid()
    scores = {}
    for label, config in tqdm(grid.items(), desc=f"choose {name}'s tracker on training sequences",
                              unit="setting", disable=not progress):
        scored = [e for s in sequences
                  for e in track_sequence(model, config, s, force_limit_of(ranges, s.object_id), num_points, 0.0)[0]]
        scores[label] = statistics.fmean(e["cd"] for e in scored) if scored else None
    finite = {label: score for label, score in scores.items() if score is not None}
    return (min(finite, key=finite.get) if finite else next(iter(grid))), scores


def warm_up(model, config, sequences: Sequence[FrameSequence], ranges: dict) -> None:
    """An untimed track of WARM_UP_FRAMES frames of each object's first sequence: compiles the jitted
    calls the timed frames make (the templates' sizes differ between objects)."""
    for object_id in sorted({s.object_id for s in sequences}):
        sequence = next(s for s in sequences if s.object_id == object_id)
        tracker = Tracker(model, object_id, config, force_limit_of(ranges, object_id))
        for frame in range(min(WARM_UP_FRAMES, len(sequence))):
            tracker.update(sequence.observed[frame], sequence.force[frame])


def single_shot_entries(module, model, sequences: dict, tracked: list[dict], every: int, num_points: int,
                        progress: bool) -> dict:
    """{strategy: {noise: summary, plus the tracker's CD on the same frames}} of the method's cold
    ``estimate`` on every ``every``-th frame."""
    out = {}
    for strategy in state_estimation.strategies(module):
        estimate = state_estimation.estimator(module, strategy)
        out[strategy] = {}
        for noise, level_sequences in sequences.items():
            scored, failed = [], []
            frames = [(s, f) for s in level_sequences for f in range(0, len(s), every)]
            for sequence, frame in tqdm(frames, desc=f"single-shot {model.method} {strategy} (noise {noise})",
                                        unit="frame", disable=not progress):
                answer = estimate(model, sequence.object_id, sequence.force[frame], sequence.observed[frame]) \
                    if len(sequence.observed[frame]) else ReconstructionFailure(sequence.object_id, None, "empty")
                metrics = score_frame(answer, sequence, frame, num_points)
                key = {"object_id": sequence.object_id, "deform_id": sequence.deform_id, "frame": frame}
                (failed if isinstance(metrics, str) else scored).append(
                    {**key, "reason": metrics} if isinstance(metrics, str) else {**key, **metrics})
            same = [e["cd"] for e in tracked if e["noise"] == noise and e["frame"] % every == 0]
            out[strategy][str(noise)] = {**scoring.summary(scored, failed),
                                         "tracker_cd_mean_same_frames": statistics.fmean(same) if same else None}
    return out


def run_method(name: str, split, sequences: dict, tuning: Sequence[FrameSequence], settings: common.Settings,
               out_dir: Path, single_shot_every: int) -> tuple[dict, list]:
    """(metrics entry, answers of the first sequence of the first noise level) of one method."""
    module = methods.get(name)
    run_dir = out_dir / "runs" / name
    model, _ = common.fit_method(module, split, settings, run_dir,
                                 preset=state_estimation.training_preset(name, settings))
    ranges = methods.training_range(split.train)
    num_points = settings.preset.eval_points
    label, tuning_scores = choose_config(name, model, tuning, ranges, num_points, settings.progress)
    config = tracker_module(name).tuning_grid()[label]
    warm_up(model, config, [s for level in sequences.values() for s in level], ranges)
    reference_before = matmul_gflops(MATMUL_SIZE)
    per_frame, failures, by_level, first_answers = [], [], {}, None
    for noise, level_sequences in sequences.items():
        level_scored, level_failed = [], []
        for sequence in tqdm(level_sequences, desc=f"track {name} (noise {noise})", unit="sequence",
                             disable=not settings.progress):
            limit = force_limit_of(ranges, sequence.object_id)
            scored, failed, answers = track_sequence(model, config, sequence, limit, num_points, noise)
            first_answers = answers if first_answers is None else first_answers
            level_scored += scored
            level_failed += failed
        by_level[str(noise)] = level_entry(level_scored, level_failed)
        per_frame += level_scored
        failures += level_failed
    entry = {
        **scoring.summary(per_frame, failures), "noise": by_level, "per_frame": per_frame, "failures": failures,
        "track_config": {"label": label, "settings": repr(config)}, "tuning": tuning_scores,
        "matmul_gflops": {"before": reference_before, "after": matmul_gflops(MATMUL_SIZE), "size": MATMUL_SIZE},
        "num_sequences": sum(len(level) for level in sequences.values()), "params": int(model.num_params),
        "train_seconds": float(model.train_seconds), "epochs": int(model.epochs), "preset": settings.preset.name,
        "run_dir": str(run_dir.relative_to(out_dir)),
        "provenance": provenance.provenance(("experiments.tracking", methods.REGISTRY[name], TRACKERS[name])),
    }
    if single_shot_every:
        entry["single_shot"] = single_shot_entries(module, model, sequences, per_frame, single_shot_every,
                                                   num_points, settings.progress)
    return entry, first_answers


def method_names(document: dict) -> list[str]:
    """The document's methods in figure order."""
    names = [n for n in METHOD_ORDER if n in document["methods"]]
    return names + [n for n in document["methods"] if n not in names]


def milliseconds(seconds: float | None) -> str:
    return "-" if seconds is None else f"{1e3 * seconds:.1f}"


def render_table(document: dict) -> str:
    """table.md: per method and noise level, CD x 1e3, F@0.01, latency median and 95th percentile, the
    watertight share and refused frames; then the chosen settings, the matmul reference and any
    single-shot rows."""
    tau = scoring.tau_key(scoring.FSCORE_TAUS[0])
    rows, notes = [], []
    for name in method_names(document):
        entry = document["methods"][name]
        label = paper_numbers.METHOD_NAMES.get(name, name)
        for noise, level in entry["noise"].items():
            cd = "all failed" if level["cd_mean"] is None else f"{level['cd_mean']:.4f} ± {level['cd_std']:.4f}"
            fscore = "-" if level["fscore"][tau]["mean"] is None else f"{level['fscore'][tau]['mean']:.3f}"
            watertight = "-" if level["watertight_share"] is None else f"{100 * level['watertight_share']:.0f} %"
            rows.append([label, noise, cd, fscore, milliseconds(level["latency_median_s"]),
                         milliseconds(level["latency_p95_s"]), watertight, len(level["refused"])])
        reference = entry["matmul_gflops"]
        notes.append(f"- {label}: settings `{entry['track_config']['label']}` (lowest mean CD on training "
                     f"sequences: {', '.join(f'{k} {v:.4f}' for k, v in entry['tuning'].items() if v is not None)}); "
                     f"matmul reference {reference['before']:.1f} / {reference['after']:.1f} GFLOP/s before / after")
        for strategy, levels in entry.get("single_shot", {}).items():
            for noise, level in levels.items():
                if level["cd_mean"] is not None and level["tracker_cd_mean_same_frames"] is not None:
                    notes.append(f"- {label}, single-shot {strategy} at noise {noise}: CD {level['cd_mean']:.4f} "
                                 f"on every {document['options']['single_shot_every']}th frame, the tracker "
                                 f"{level['tracker_cd_mean_same_frames']:.4f} on the same frames")
    options = document["options"]
    header = ["method", "noise std", "CD x 1e3", f"F@{tau}", "latency median (ms)", "latency p95 (ms)",
              "watertight", "refused frames"]
    return (f"# Tracking on the {document['split']} split: a mesh every frame from a depth stream and a force\n\n"
            f"{document['num_sequences_per_level']} sequences per noise level ({options['up']} frames up, "
            f"{options['down']} down, {options['visibility']} visibility, outliers {options['outliers']}, "
            f"camera orbit {options['orbit']} deg a frame, observation seed {document['seed']}); CD x 1e3 against "
            "each frame's whole ground-truth surface (mean ± std over frames); latency per frame after "
            "compilation, the answer included.\n\n" + markdown_table(header, rows) + "\n\n" + "\n".join(notes) + "\n")


def cd_latency_figure(path: Path, document: dict) -> Path:
    """figures/cd_latency.png: per noise level, mean CD over the sequences by frame (top) and median latency
    by frame (bottom), one line per method."""
    levels = list(document["options"]["noise"])
    figure, axes = plt.subplots(2, len(levels), figsize=(4.2 * len(levels), 6), squeeze=False)
    for column, noise in enumerate(levels):
        for name in method_names(document):
            rows = [e for e in document["methods"][name]["per_frame"] if e["noise"] == noise]
            frames = sorted({e["frame"] for e in rows})
            label = paper_numbers.METHOD_NAMES.get(name, name)
            axes[0, column].plot(frames, [statistics.fmean(e["cd"] for e in rows if e["frame"] == f) for f in frames],
                                 label=label)
            axes[1, column].plot(frames, [1e3 * statistics.median(e["seconds"] for e in rows if e["frame"] == f)
                                          for f in frames], label=label)
        axes[0, column].set_title(f"noise std {noise}", fontsize=9)
        axes[0, column].set_ylabel("CD x 1e3 (mean over sequences)")
        axes[1, column].set_ylabel("latency, ms (median)")
        axes[1, column].set_xlabel("frame")
        for ax in axes[:, column]:
            ax.set_yscale("log")
            ax.legend(fontsize=7)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path


def _subsample(points: np.ndarray, count: int = FIGURE_POINTS) -> np.ndarray:
    return points if len(points) <= count else points[np.linspace(0, len(points) - 1, count).astype(int)]


def answer_points(answer) -> np.ndarray | None:
    """Points of an answer to draw: a mesh's vertices, a point set's points; None for a failure."""
    if isinstance(answer, ReconstructionFailure):
        return None
    return np.asarray(answer.points if isinstance(answer, SurfacePoints) else answer.vertices)


def track_animation(path: Path, sequence: FrameSequence, answers: list, label: str) -> Path:
    """figures/track.gif: each frame of ``sequence`` in the x-z view, the ground truth (grey), the
    tracked answer (blue) and the observed points (black)."""
    figure, ax = plt.subplots(figsize=(4, 4.5))
    everything = np.concatenate([sequence.surface(f) for f in range(len(sequence))])
    low, high = everything.min(axis=0) - 0.05, everything.max(axis=0) + 0.05

    def draw(frame: int):
        ax.clear()
        truth = _subsample(sequence.surface(frame))
        ax.scatter(truth[:, 2], truth[:, 0], s=0.4, c="0.75", linewidths=0)
        points = answer_points(answers[frame])
        if points is not None:
            shown = _subsample(points)
            ax.scatter(shown[:, 2], shown[:, 0], s=0.4, c="tab:blue", linewidths=0)
        seen = _subsample(sequence.observed[frame], FIGURE_POINTS // 3)
        ax.scatter(seen[:, 2], seen[:, 0], s=0.4, c="black", linewidths=0)
        ax.set_xlim(low[2], high[2])
        ax.set_ylim(low[0], high[0])
        ax.set_title(f"{label}, object {sequence.object_id}: frame {frame}, load {sequence.fraction[frame]:.2f}",
                     fontsize=8)

    movie = animation.FuncAnimation(figure, draw, frames=len(sequence))
    path.parent.mkdir(parents=True, exist_ok=True)
    movie.save(path, writer=animation.PillowWriter(fps=10), dpi=80)
    plt.close(figure)
    return path


def tuning_scenes(split, count: int) -> list[tuple[int, int]]:
    """(object, deform) of ``count`` deformed training scenes, taken from the objects in turn."""
    deformed = [s.key for s in split.train.scenes if not s.is_nominal]
    by_object = [[key for key in deformed if key[0] == o] for o in sorted({o for o, _ in deformed})]
    return [key for group in itertools.zip_longest(*by_object) for key in group if key is not None][:count]


def main(argv: list[str] | None = None) -> dict:
    """Runs the tracking for every method asked; returns the metrics document."""
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{EXPERIMENT}", description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=state_estimation.SPLITS, default="random",
                        help="the force_gen split whose test scenes become sequences")
    parser.add_argument("--visibility", choices=partial.VISIBILITY_LEVELS, default="camera")
    parser.add_argument("--noise", type=float, nargs="+", default=list(NOISE_LEVELS),
                        help="Gaussian noise std of the observed points, one sequence per scene and level")
    parser.add_argument("--outliers", type=float, default=0.0, help="share of each frame's points that are strays")
    parser.add_argument("--up", type=common.positive_int, default=30, help="frames rising to the scene's force")
    parser.add_argument("--down", type=int, default=15, help="frames back to zero")
    parser.add_argument("--orbit", type=float, default=0.0, help="the camera's turn per frame, degrees")
    parser.add_argument("--sim-preset", choices=tuple(sim_dataset.PRESETS), default=None,
                        help="the simulator preset the data was generated with (default: the preset's)")
    parser.add_argument("--data-seed", type=int, default=0, help="the simulator seed the data was generated with")
    parser.add_argument("--sequences", type=common.positive_int, default=None,
                        help="track only the first N test scenes (default: all)")
    parser.add_argument("--tuning-sequences", type=common.positive_int, default=TUNING_SEQUENCES,
                        help="deformed training scenes whose sequences choose each method's settings")
    parser.add_argument("--single-shot-every", type=int, default=0, metavar="K",
                        help="also estimate every K-th frame cold with each estimate strategy (0: never)")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    for value in args.noise:
        if not value >= 0:
            parser.error(f"--noise must be >= 0, got {value}")
    if args.down < 0 or args.single_shot_every < 0:
        parser.error("--down and --single-shot-every must be >= 0")
    if not 0 <= args.outliers < 1:
        parser.error(f"--outliers must be in [0, 1), got {args.outliers}")
    settings = common.settings_from_args(args)
    sim_preset = args.sim_preset or settings.preset.data_preset
    split_options = force_gen.split_options(args.split, settings)
    split = common.make_split(args.split, common.load_dataset(settings.data_path), **split_options)
    out_dir = Path(args.out or common.default_out(EXPERIMENT, args.split))
    options = {**split_options, "visibility": args.visibility, "noise": [float(n) for n in args.noise],
               "outliers": args.outliers, "up": args.up, "down": args.down, "orbit": args.orbit,
               "sim_preset": sim_preset, "data_seed": args.data_seed, "sequences": args.sequences,
               "tuning_sequences": args.tuning_sequences,
               "single_shot_every": args.single_shot_every}
    identity = {"experiment": EXPERIMENT, "split": args.split, "options": options, "preset": settings.preset.name,
                "seed": settings.seed, "data": sim.portable_data_path(settings.data_path)}
    with training.run_dir_lock(out_dir):
        document = run_locked(split, identity, settings, out_dir)
    print(render_table(document))
    print(f"wrote {out_dir / common.METRICS_FILE}, {common.TABLE_FILE}, figures/, sequences/")
    return document


def make_sequences(keys: Sequence[tuple[int, int]], options: dict, noise: float, outliers: float,
                   seed: int, progress: bool) -> list[FrameSequence]:
    """The sequences of scenes ``keys`` at one noise level and outlier share (the run's options)."""
    sequence_options = SequenceOptions(up=options["up"], down=options["down"], noise_std=noise,
                                       outlier_fraction=outliers, orbit_degrees=options["orbit"],
                                       visibility=options["visibility"], seed=seed)
    return simulate_sequences(options["sim_preset"], options["data_seed"], keys, sequence_options, progress)


def run_locked(split, identity: dict, settings: common.Settings, out_dir: Path) -> dict:
    """``main``'s work while the output folder is locked (the harness's folder rules, ``experiments.common``)."""
    options = identity["options"]
    scenes = [s for s in split.test.scenes if not s.is_nominal][:options["sequences"]]
    if not scenes:
        raise ValueError(f"the {identity['split']} split has no deformed test scene to track")
    check_simulated(scenes + [s for s in split.train.scenes if not s.is_nominal], options["sim_preset"],
                    options["data_seed"])
    common.check_output_folder(out_dir, identity, (), scenes, settings.fresh)
    kept = common.kept_methods(out_dir, identity, settings.methods)
    keys = [s.key for s in scenes]
    sequences = {noise: make_sequences(keys, options, noise, options["outliers"], settings.seed, settings.progress)
                 for noise in options["noise"]}
    tuning = make_sequences(tuning_scenes(split, options["tuning_sequences"]), options, max(options["noise"]),
                            options["outliers"], settings.seed, settings.progress)
    metrics, first_answers = dict(kept), {}
    for name in settings.methods:
        metrics[name], first_answers[name] = run_method(name, split, sequences, tuning, settings, out_dir,
                                                        options["single_shot_every"])
    document = {
        **identity, "units": scoring.UNITS,
        "methods": {name: metrics[name] for name in common.METHODS if name in metrics},
        "num_train_scenes": len(split.train.scenes), "num_test_scenes": len(split.test.scenes),
        "num_sequences_per_level": len(scenes), "frames_per_sequence": options["up"] + options["down"],
        "eval": {"num_points": settings.preset.eval_points, "seed": scoring.EVAL_SEED,
                 "fscore_taus": list(scoring.FSCORE_TAUS)},
    }
    first = sequences[options["noise"][0]][0]
    shown = next(iter(first_answers), None)  # the first method run now: its answers are drawn
    figure, sequence_file = out_dir / "figures" / "cd_latency.png", out_dir / "sequences" / \
        f"{common.scene_name(first.object_id, first.deform_id)}.npz"
    movie = out_dir / "figures" / "track.gif"
    figures = [figure] + ([movie] if shown else [])
    common.claim(out_dir, figures + [sequence_file, out_dir / common.METRICS_FILE, out_dir / common.TABLE_FILE])
    cd_latency_figure(figure, document)
    write_sequence(first, sequence_file)
    if shown:
        track_animation(movie, first, first_answers[shown], paper_numbers.METHOD_NAMES.get(shown, shown))
    document["figures"] = [str(path.relative_to(out_dir)) for path in figures]
    document["sequence_file"] = str(sequence_file.relative_to(out_dir))
    write_json(document, out_dir / common.METRICS_FILE)
    write_text(render_table(document), out_dir / common.TABLE_FILE)
    return document


if __name__ == "__main__":
    cli.run(main)
