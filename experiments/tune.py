"""Choosing settings honestly: train on a split's training set minus validation scenes carved out of
it by the split's own rule (``ssd_jax.data.splits.validation``), score the validation scenes.

    python -m experiments.tune --split highest [--set lr_networks=1e-3 --set epochs=300 ...]
                               [--name NAME] [--preset cpu] [--data PATH] [--out DIR] [--seed N]
    python -m experiments.tune --method nearest [--split S] [--preset cpu] [--data PATH] [--out DIR]

SSD (the default ``--method``): ``--split`` is a Table II split (random, lowest,
highest, direction), ``known``, or ``k0``..``k4`` (Table III with the paper's
target). ``--set`` overrides any field of the preset's ``SSDConfig``. Each call
appends one row (settings, validation Chamfer x 1e3, F-score, normal
consistency, the nominal training scenes' Chamfer, training seconds) to
``<out>/<split>/ablation.jsonl`` and rewrites ``<out>/<split>/ablation.md``
from every row.

The ``nearest`` lookup: every rule of ``nearest_rules`` (the contact
centroid's weight, raw or standardised features, nominal scenes in the pool
or not) answers the validation scenes of each Table II split (or of
``--split`` alone), from records of the carved training set. The rule of
lowest geometric mean over the splits of the validation Chamfer x 1e3 is the
one chosen; ``<out>/nearest/validation.json`` and ``validation.md`` hold every
rule's numbers. Test scenes are never built, trained on or scored here.
Default out: ``results/tune``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import re
import time
from pathlib import Path

from experiments import cli, common, force_gen, object_gen, tables
from ssd_jax import methods, provenance, retrieval, scoring, sim
from ssd_jax.data import splits
from ssd_jax.data.splits import Split
from ssd_jax.io import markdown_table, write_json, write_text
from ssd_jax.methods import SurfacePoints
from ssd_jax.nearest import configs as nearest_configs
from ssd_jax.retrieval import FeatureRule
from ssd_jax.ssd import configs

ABLATION_FILE = "ablation.jsonl"
NEAREST_DIR = "nearest"
NEAREST_FILE = "validation.json"
CONTACT_WEIGHTS = (0.0, 0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)  # the contact centroid's, tried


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
    run_provenance = provenance.provenance(("experiments.tune", methods.REGISTRY["ssd"]))  # the code that trains
    started = time.perf_counter()
    model = ssd.fit(carved.train, out_dir / "runs" / name.replace("/", "_"), preset=config,
                    fresh=settings.fresh, progress=settings.progress, **common.device_options(settings))
    wall = time.perf_counter() - started
    nominal = [s for s in carved.train if s.is_nominal]
    deformed_train = [s for s in carved.train if not s.is_nominal]
    scenes = list(carved.test) + nominal + deformed_train
    per_scene, failures = scoring.score_all(ssd.reconstruct(model, scenes), scenes, settings.preset.eval_points)
    validation_keys = {(s.object_id, s.deform_id) for s in carved.test}
    groups = {"validation": lambda key: key in validation_keys,
              "nominal_train": lambda key: key[1] is None,
              "deformed_train": lambda key: key[1] is not None and key not in validation_keys}
    summaries = {group: scoring.summary([e for e in per_scene if chosen((e["object_id"], e["deform_id"]))],
                                        [f for f in failures if chosen((f["object_id"], f["deform_id"]))])
                 for group, chosen in groups.items()}
    row = {
        "name": name, "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "preset": settings.preset.name, "split": args.split, "options": options, "seed": settings.seed,
        **summaries,
        "num_train_scenes": len(carved.train), "num_validation_scenes": len(carved.test),
        "train_seconds": model.train_seconds, "epochs": model.epochs, "fit_wall_seconds": wall,
        "eval_points": settings.preset.eval_points,
        "provenance": run_provenance,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    with (out_dir / ABLATION_FILE).open("a") as log:
        log.write(json.dumps(row) + "\n")
    write_text(ablation_table(out_dir / ABLATION_FILE), out_dir / "ablation.md")
    return row


def ablation_table(path: Path) -> str:
    """Markdown of every row of an ablation log."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    header = ["setting", "seed", "epochs", "validation CD x 1e3", "F@0.01", "F@0.02", "normal consistency",
              "nominal (train) CD x 1e3", "deformed (train) CD x 1e3", "F@0.01 (train)", "training s"]
    body = []
    for row in rows:
        cells = tables.metric_cells(row["validation"])
        nominal = row["nominal_train"]["cd_mean"]
        train = row.get("deformed_train", {})  # rows written before it have none
        body.append([row["name"], row.get("seed", "—"), row["epochs"], *cells,
                     "—" if nominal is None else f"{nominal:.4g}",
                     "—" if train.get("cd_mean") is None else f"{train['cd_mean']:.4g}",
                     "—" if "fscore" not in train else tables.fmt_mean_std(train["fscore"][scoring.tau_key(0.01)]),
                     f"{row['train_seconds']:.0f}"])
    first = rows[0] if rows else {}
    return (f"# SSD settings on validation scenes: split `{first.get('split')}`\n\n"
            f"Validation scenes carved out of the split's training set by its own rule "
            f"(`ssd_jax.data.splits.validation`): {first.get('num_validation_scenes')} scenes, trained on "
            f"{first.get('num_train_scenes')}; test scenes are never used. Metrics as the tables "
            f"({first.get('eval_points')} samples per mesh); the nominal column scores the training "
            "set's nominal shapes (Table I's nominal cell), the deformed (train) columns its deformed "
            "scenes (Table I's known cell).\n\n" + markdown_table(header, body) + seed_summary(rows))


def setting_of(name: str) -> str:
    """A row's setting: its name without a trailing seed mark (' s1', ' s2', ...)."""
    return re.sub(r" s\d+$", "", name)


def seed_summary(rows: list[dict]) -> str:
    """Markdown: per setting run with several training seeds, the mean ± std over its seeds (population
    std) of each seed's mean validation CD, deformed and nominal training CD, and F@0.01."""
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(setting_of(row["name"]), []).append(row)
    columns = [("validation CD x 1e3", lambda r: r["validation"]["cd_mean"]),
               ("validation F@0.01", lambda r: r["validation"]["fscore"][scoring.tau_key(0.01)]["mean"]),
               ("validation normal consistency", lambda r: r["validation"]["normal_consistency"]["mean"]),
               ("deformed (train) CD x 1e3", lambda r: r.get("deformed_train", {}).get("cd_mean")),
               ("deformed (train) F@0.01",
                lambda r: r.get("deformed_train", {}).get("fscore", {}).get(scoring.tau_key(0.01), {}).get("mean")),
               ("nominal (train) CD x 1e3", lambda r: r["nominal_train"]["cd_mean"])]
    body = []
    for setting, members in groups.items():
        seeds = sorted({r.get("seed") for r in members})
        if len(members) < 2 or len(seeds) != len(members):
            continue
        cells = []
        for _, value in columns:
            values = [value(r) for r in members]
            mean, std = scoring.mean_std(values) if None not in values else (None, None)
            cells.append("—" if mean is None else f"{tables.fmt_number(mean)} ± {tables.fmt_number(std)}")
        body.append([setting, ", ".join(map(str, seeds)), *cells])
    if not body:
        return ""
    return ("\n## Over training seeds\n\nEach cell: the mean ± std over the seeds of each seed's mean over its "
            "scenes.\n\n" + markdown_table(["setting", "seeds", *(c for c, _ in columns)], body))


def nearest_rules() -> list[FeatureRule]:
    """Every lookup rule tried: each contact weight, on raw and on standardised features, with and
    without the nominal scenes in the pool."""
    return [FeatureRule(weight, standardised, nominal) for standardised, nominal, weight
            in itertools.product((False, True), (True, False), CONTACT_WEIGHTS)]


def validation_means(carved: Split, config, rules: list[FeatureRule], eval_points: int) -> list[float]:
    """Each rule's mean validation Chamfer x 1e3: the validation scenes (``carved.test``) answered
    from records of ``carved.train`` (``config``: a NearestConfig), every (scene, answer) scored once."""
    records = retrieval.build_records(carved.train, config.surface_points, config.seed)
    scored: dict[tuple, float] = {}

    def chamfer(scene, row: int) -> float:
        if (scene.key, row) not in scored:
            answer = SurfacePoints(records.surface[row], records.normals[row])
            scored[scene.key, row] = scoring.chamfer_x1e3(answer, scene, eval_points, scoring.EVAL_SEED)
        return scored[scene.key, row]

    return [sum(chamfer(s, retrieval.nearest_by_features(records, s.object_id, s.force, s.contact, rule))
                for s in carved.test) / len(carved.test) for rule in rules]


def geometric_mean(values: list[float]) -> float:
    return math.exp(sum(math.log(v) for v in values) / len(values))


def run_nearest(args: argparse.Namespace) -> dict:
    """Scores every lookup rule on the validation scenes of each split; returns the document written."""
    settings = common.settings_from_args(args)
    dataset = common.load_dataset(settings.data_path)
    config = nearest_configs.preset(settings.preset.name, seed=settings.seed)
    names = (args.split,) if args.split else force_gen.SPLITS
    rules, per_split, sizes = nearest_rules(), {}, {}
    for name in names:
        options = force_gen.split_options(name, settings)
        split = common.make_split(name, dataset, **options)
        carved = splits.validation(name, split.train, **{**options, "num_withheld": settings.preset.num_withheld})
        per_split[name] = validation_means(carved, config, rules, settings.preset.eval_points)
        sizes[name] = {"num_train_scenes": len(carved.train), "num_validation_scenes": len(carved.test)}
    rows = [{"rule": dataclasses.asdict(rule), "validation_cd": {n: per_split[n][i] for n in names},
             "geometric_mean": geometric_mean([per_split[n][i] for n in names])} for i, rule in enumerate(rules)]
    document = {"experiment": "tune_nearest", "preset": settings.preset.name, "seed": settings.seed,
                "data": sim.portable_data_path(settings.data_path), "eval_points": settings.preset.eval_points,
                "splits": sizes, "rules": rows, "chosen": min(rows, key=lambda row: row["geometric_mean"]),
                "provenance": provenance.provenance(("experiments.tune", methods.REGISTRY["nearest"]))}
    out_dir = Path(args.out) / NEAREST_DIR
    write_json(document, out_dir / NEAREST_FILE)
    write_text(nearest_table(document), out_dir / "validation.md")
    return document


def nearest_table(document: dict) -> str:
    """Markdown of every rule's validation Chamfer x 1e3 per split, the chosen rule first."""
    names = list(document["splits"])
    ordered = sorted(document["rules"], key=lambda row: row["geometric_mean"])
    body = [[row["rule"]["contact_weight"], "standardised" if row["rule"]["standardised"] else "raw",
             "yes" if row["rule"]["nominal_in_pool"] else "no", *(f"{row['validation_cd'][n]:.4g}" for n in names),
             f"{row['geometric_mean']:.4g}"] for row in ordered]
    sizes = ", ".join(f"{n} {s['num_validation_scenes']} (trained on {s['num_train_scenes']})"
                      for n, s in document["splits"].items())
    return ("# The nearest lookup's rule on validation scenes\n\n"
            "Validation scenes carved out of each split's training set by its own rule "
            f"(`ssd_jax.data.splits.validation`): {sizes}; test scenes are never used. Chamfer x 1e3 means "
            f"({document['eval_points']} samples per answer), best rule first.\n\n"
            + markdown_table(["contact weight", "features", "nominal in pool", *names, "geometric mean"], body))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.tune", description=__doc__.splitlines()[0])
    parser.add_argument("--split", default=None, help="random, lowest, highest, direction, known or k0..k4 "
                        "(default: highest for SSD, the four Table II splits for nearest)")
    parser.add_argument("--set", action="append", type=parse_override, default=[], metavar="FIELD=VALUE",
                        help="override an SSDConfig field of the preset")
    parser.add_argument("--name", help="the row's name (default: the overrides)")
    common.add_common_options(parser)
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = common.RESULTS_ROOT / "tune"
    if args.method == "nearest":
        if args.split not in (None, *force_gen.SPLITS):
            parser.error(f"--method nearest: --split must be one of {', '.join(force_gen.SPLITS)}")
        document = run_nearest(args)
        chosen = document["chosen"]
        print(f"nearest: chosen {chosen['rule']}, validation CD x1e3 "
              + ", ".join(f"{n} {v:.4g}" for n, v in chosen["validation_cd"].items()))
        return document
    if args.method != "ssd":
        parser.error(f"--method {args.method}: tuning is for ssd and nearest")
    args.split = args.split or "highest"
    row = run(args)
    v = row["validation"]
    print(f"{row['name']}: validation CD x1e3 {v['cd_mean']:.4g} ± {v['cd_std']:.4g}, "
          f"F@0.01 {v['fscore']['0.01']['mean']:.3f}, NC {v['normal_consistency']['mean']:.3f}; nominal "
          f"{row['nominal_train']['cd_mean']:.4g}; training {row['train_seconds']:.0f} s")
    return row


if __name__ == "__main__":
    cli.run(main)
