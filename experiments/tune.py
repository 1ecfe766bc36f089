"""Choosing SSD's settings honestly: train on a split's training set minus validation scenes carved
out of it by the split's own rule (``ssd_jax.data.splits.validation``), score the validation scenes.

    python -m experiments.tune --split highest [--set lr_networks=1e-3 --set epochs=300 ...]
                               [--name NAME] [--preset cpu] [--data PATH] [--out DIR] [--seed N]

``--split`` is a Table II split (random, lowest, highest, direction), ``known``,
or ``k0``..``k4`` (Table III with the paper's target). ``--set`` overrides any
field of the preset's ``SSDConfig``. Each call appends one row (settings,
validation Chamfer x 1e3, F-score, normal consistency, the nominal training
scenes' Chamfer, training seconds) to ``<out>/<split>/ablation.jsonl`` and
rewrites ``<out>/<split>/ablation.md`` from every row. Test scenes are never
built, trained on or scored here. Default out: ``results/tune``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from experiments import cli, common, force_gen, object_gen, tables
from ssd_jax import methods, scoring
from ssd_jax.data import splits
from ssd_jax.io import markdown_table, write_text
from ssd_jax.ssd import configs

ABLATION_FILE = "ablation.jsonl"


def parse_override(text: str) -> tuple[str, object]:
    """``key=value`` for an SSDConfig field, the value typed by the field's default."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--set {text!r} is not of the form key=value")
    key, value = text.split("=", 1)
    fields = {f.name: f for f in dataclasses.fields(configs.SSDConfig)}
    if key not in fields:
        raise argparse.ArgumentTypeError(f"--set {key}: not an SSDConfig field")
    default = getattr(configs.SSDConfig(), key)
    if isinstance(default, tuple):
        return key, tuple(int(v) for v in value.split(",") if v)
    if isinstance(default, bool):
        return key, value.lower() in ("1", "true", "yes")
    return key, type(default)(value)


def split_of(name: str, settings: common.Settings) -> tuple[str, dict]:
    """(split name for ``splits.make``, its options) of a --split choice."""
    if name == "known":
        return "known", {}
    if name.startswith("k") and name[1:].isdigit():
        k = int(name[1:])
        return object_gen.split_name(k), object_gen.split_options(k, settings.preset.target, settings.seed)
    return name, force_gen.split_options(name, settings)


def run(args: argparse.Namespace) -> dict:
    """Trains one setting on the carved training set; returns the ablation row written."""
    settings = common.settings_from_args(args)
    dataset = common.load_dataset(settings.data_path)
    split_name, options = split_of(args.split, settings)
    split = common.make_split(split_name, dataset, **options)
    # The split's own options, with the preset's count sizing the validation set.
    carved = splits.validation(split_name, split.train, **{**options, "num_withheld": settings.preset.num_withheld})
    overrides = dict(args.set)
    config = configs.preset(settings.preset.name, seed=settings.seed, **overrides)
    name = args.name or (",".join(f"{k}={v}" for k, v in overrides.items()) or "preset")
    out_dir = Path(args.out) / args.split
    ssd = methods.get("ssd")
    started = time.perf_counter()
    model = ssd.fit(carved.train, out_dir / "runs" / name.replace("/", "_"), preset=config,
                    fresh=settings.fresh, progress=settings.progress, **common.device_options(settings))
    wall = time.perf_counter() - started
    nominal = [s for s in carved.train if s.is_nominal]
    scenes = list(carved.test) + nominal
    per_scene, failures = scoring.score_all(ssd.reconstruct(model, scenes), scenes, settings.preset.eval_points)
    validation = scoring.summary([e for e in per_scene if e["deform_id"] is not None],
                                 [f for f in failures if f["deform_id"] is not None])
    row = {
        "name": name, "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "preset": settings.preset.name, "split": args.split, "options": options, "seed": settings.seed,
        "validation": validation,
        "nominal_train": scoring.summary([e for e in per_scene if e["deform_id"] is None],
                                         [f for f in failures if f["deform_id"] is None]),
        "num_train_scenes": len(carved.train), "num_validation_scenes": len(carved.test),
        "train_seconds": model.train_seconds, "epochs": model.epochs, "fit_wall_seconds": wall,
        "eval_points": settings.preset.eval_points,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    with (out_dir / ABLATION_FILE).open("a") as log:
        log.write(json.dumps(row) + "\n")
    write_text(ablation_table(out_dir / ABLATION_FILE), out_dir / "ablation.md")
    return row


def ablation_table(path: Path) -> str:
    """Markdown of every row of an ablation log."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    header = ["setting", "epochs", "validation CD x 1e3", "F@0.01", "F@0.02", "normal consistency",
              "nominal (train) CD x 1e3", "training s"]
    body = []
    for row in rows:
        cells = tables.metric_cells(row["validation"])
        nominal = row["nominal_train"]["cd_mean"]
        body.append([row["name"], row["epochs"], *cells, "—" if nominal is None else f"{nominal:.4g}",
                     f"{row['train_seconds']:.0f}"])
    first = rows[0] if rows else {}
    return (f"# SSD settings on validation scenes: split `{first.get('split')}`\n\n"
            f"Validation scenes carved out of the split's training set by its own rule "
            f"(`ssd_jax.data.splits.validation`): {first.get('num_validation_scenes')} scenes, trained on "
            f"{first.get('num_train_scenes')}; test scenes are never used. Metrics as the tables "
            f"({first.get('eval_points')} samples per mesh); the nominal column scores the training "
            "set's nominal shapes (Table I's nominal cell).\n\n" + markdown_table(header, body))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.tune", description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="highest",
                        help="random, lowest, highest, direction, known or k0..k4 (default highest)")
    parser.add_argument("--set", action="append", type=parse_override, default=[], metavar="FIELD=VALUE",
                        help="override an SSDConfig field of the preset")
    parser.add_argument("--name", help="the row's name (default: the overrides)")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = common.RESULTS_ROOT / "tune"
    row = run(args)
    v = row["validation"]
    print(f"{row['name']}: validation CD x1e3 {v['cd_mean']:.4g} ± {v['cd_std']:.4g}, "
          f"F@0.01 {v['fscore']['0.01']['mean']:.3f}, NC {v['normal_consistency']['mean']:.3f}; nominal "
          f"{row['nominal_train']['cd_mean']:.4g}; training {row['train_seconds']:.0f} s")
    return row


if __name__ == "__main__":
    cli.run(main)
