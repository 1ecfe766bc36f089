"""A new object without retraining (``python -m experiments.object_gen --k K --adapt``), beside retraining.

SSD is trained once on every scene of the *other* objects (the base run, in
``adapt_base[_target<T>]/runs/ssd`` beside the adaptation's folder:
``results/object_gen/adapt_base/`` for the paper's target, reused by every k;
recorded as split ``without_target``, so that the commands of ``python -m
ssd_jax`` read it as any run).
For split k (``object_gen``'s: the target's nominal shape plus k of its
deformations in training), ``ssd_jax.ssd.adapt`` fits the target's code to
those k + 1 scenes, with the networks frozen or, where the validation below
chose it, fitted with the code in the same loop at a small rate, and the
adapted model reconstructs the split's test scenes.

The adaptation's settings are chosen on a validation scene carved out of the
split's own training scenes, never on its test scenes: the last of the
target's k deformed training scenes is held out, each of ``CANDIDATES`` (the
code alone, or the code and every network together for 100, 200 or 400
steps at two network rates) adapts to the other k scenes, and the one with
the lowest Chamfer distance on the held-out scene adapts to all k + 1. With
k = 0 there is nothing to hold out and the code alone is fitted. Retraining is the ordinary
``object_gen`` run of the same split (its metrics.json in ``object_gen``'s
``--retrained`` folder, by default ``results/object_gen/<stem>``, read when it
is there and of the same run):
its CD and training time stand beside the adaptation's CD and seconds.

VIRDO (``--method virdo``) follows the same path with its own base run
(``adapt_base[_target<T>]/runs/virdo``) and ``ssd_jax.virdo.adapt``: the code
alone, every network frozen, nothing to choose.

Writes the folder ``object_gen`` names (its ``--out``, by default the
retrained run's folder with ``_adapt`` (SSD) or ``_adapt_virdo`` appended):
metrics.json in the harness's schema, the adapted model under its method's
name, plus ``adaptation``: its seconds, the base run's training seconds, the
chosen config, the validation and the retraining entry; and table.md. Why the
candidates are what they are: docs/decisions.md.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from experiments import common
from ssd_jax import methods, scoring, sim, training
from ssd_jax.data import Dataset
from ssd_jax.io import markdown_table, write_json, write_text
from ssd_jax.ssd import model as ssd_model
from ssd_jax.ssd.adapt import AdaptConfig, adapt
from ssd_jax.virdo.adapt import AdaptConfig as VirdoAdaptConfig
from ssd_jax.virdo.adapt import adapt as virdo_adapt


NO_FORCE_ENCODER = ("alpha", "hyper", "od")  # fine-tuned parts with the force encoder frozen

JOINT_CODE_LR = AdaptConfig().code_lr  # the code's rate when fitted with the networks: the code fit's own

CANDIDATES = (  # the adaptations the validation scene chooses among
    AdaptConfig(),
    # the code and every network together in one loop (one compilation; the code at its own rate)
    *(AdaptConfig(code_steps=0, finetune_steps=steps, finetune_lr=rate, finetune_code_lr=JOINT_CODE_LR)
      for steps in (100, 200, 400) for rate in (1e-4, 3e-4)),
)


def config_fields(config) -> dict:
    """An adaptation's config (SSD's or VIRDO's AdaptConfig) as the JSON it is saved as (tuples as lists)."""
    return {name: list(value) if isinstance(value, tuple) else value
            for name, value in dataclasses.asdict(config).items()}


def validation_run(base, nominal, deformed, held_out, config: AdaptConfig, eval_points: int) -> dict:
    """{"validation_cd": CD x 1e3 on ``held_out`` of ``base`` adapted to ``nominal`` and ``deformed``
    (None: it failed), "seconds": that adaptation's}."""
    adapted = adapt(base, nominal, deformed, config)
    outputs = list(methods.get("ssd").reconstruct(adapted, [held_out]))
    per_scene, _ = scoring.score_all(outputs, [held_out], eval_points, scoring.EVAL_SEED)
    return {"validation_cd": per_scene[0]["cd"] if per_scene else None, "seconds": float(adapted.train_seconds)}


def choose_adaptation(base, nominal, deformed, eval_points: int) -> tuple[AdaptConfig, dict]:
    """(the chosen AdaptConfig, {"held_out": its label, "candidates": one {config, validation_cd,
    seconds} per candidate}): the last deformed training scene held out, the others adapted to, the
    lowest CD chosen; with none, the code alone and no candidates."""
    if not deformed:
        return AdaptConfig(), {"held_out": None, "candidates": []}
    held_out, rest = deformed[-1], list(deformed[:-1])
    tried = [{"config": config_fields(candidate),
              **validation_run(base, nominal, rest, held_out, candidate, eval_points)}
             for candidate in CANDIDATES]
    scored = [(entry["validation_cd"], k) for k, entry in enumerate(tried) if entry["validation_cd"] is not None]
    chosen = CANDIDATES[min(scored)[1]] if scored else AdaptConfig()
    return chosen, {"held_out": held_out.label, "candidates": tried}


BASE_SPLIT = "without_target"  # the base run's split, as its record names it


def base_split(dataset: Dataset, target: int) -> common.NamedSplit:
    """Split ``without_target``: train = test = every scene of the objects other than ``target``
    (as ``known`` tests what it trained on)."""
    return common.make_split(BASE_SPLIT, dataset, target=target)


def retraining_entry(out_dir: Path, identity: dict, method: str = "ssd") -> dict | None:
    """``method``'s entry of the ordinary object_gen run of the same split in ``out_dir`` (its summary,
    seconds and per-scene scores, which the report's other Chamfer conventions read), or None if absent."""
    document = common.harness_document(out_dir / common.METRICS_FILE)
    if document is None or common.identity_differences(document, identity) or method not in document["methods"]:
        return None
    entry = document["methods"][method]
    return {"cd_mean": entry["cd_mean"], "cd_std": entry["cd_std"], "train_seconds": entry["train_seconds"],
            "num_failures": entry["num_failures"], "per_scene": entry["per_scene"],
            "source": str(Path(out_dir.name) / common.METRICS_FILE)}


def render_table(document: dict) -> str:
    """table.md: the adaptation's CD and seconds beside retraining's."""
    method = adapted_method(document)
    adapted, facts = document["methods"][method], document["adaptation"]
    retrain, config = facts["retraining"], facts["adapt_config"]
    scored = lambda entry: (f"{entry['cd_mean']:.4f} ± {entry['cd_std']:.4f}"  # noqa: E731
                            if entry["cd_mean"] is not None else "all failed")
    cells = [f"{document['options'].get('k', 0)}", scored(adapted), f"{facts['adapt_seconds']:.1f} s"]
    if retrain is None:
        cells += ["not run", "-", "-"]
    else:
        ratio = (f"{adapted['cd_mean'] / retrain['cd_mean']:.2f}x CD"
                 if adapted["cd_mean"] is not None and retrain["cd_mean"] else "-")
        cells += [scored(retrain), f"{retrain['train_seconds']:.0f} s",
                  f"{ratio} in {100 * facts['adapt_seconds'] / retrain['train_seconds']:.1f} % of the time"]
    header = ["k", "adapted CD x 1e3", "adaptation", "retrained CD x 1e3", "retraining", "adapted / retrained"]
    return (f"# A new object without retraining: target {document['options']['target']}, k = "
            f"{document['options'].get('k', 0)}\n\n{DISPLAY[method]} trained once without the target (base run: "
            f"{facts['base_train_seconds']:.0f} s), then the target's code fitted to its k + 1 training scenes "
            f"({schedule_text(config)}), against retraining on the split. "
            + validation_text(facts.get("validation"), method) + "Test scenes: "
            f"{document['num_test_scenes']}.\n\n" + markdown_table(header, [cells]) + "\n")


DISPLAY = {"ssd": "SSD", "virdo": "VIRDO"}  # the methods that adapt, as the tables name them


def adapted_method(document: dict) -> str:
    """The method an adaptation document holds (its one entry under ``methods``)."""
    (method,) = document["methods"]
    return method


def parts_text(config: dict) -> str:
    """Which parameters an adaptation's fine-tuning fits: 'every parameter' or 'every parameter but
    the force encoder' or the parts' names (configs saved before ``finetune_parts`` fitted all)."""
    parts = set(config.get("finetune_parts", ssd_model.PARTS))
    if parts == set(ssd_model.PARTS):
        return "every parameter"
    if parts == set(NO_FORCE_ENCODER):
        return "every parameter but the force encoder"
    return ", ".join(part for part in ssd_model.PARTS if part in parts)


def steps_text(config: dict) -> str:
    """A fine-tuning's 'N fine-tuning steps at LR' (and the parts, unless every parameter), or
    'N joint steps at LR (code at LR)' where the code is fitted in the same loop at its own rate."""
    if not config.get("finetune_steps"):
        return "0 fine-tuning steps"
    joint, parts = config.get("finetune_code_lr") is not None, parts_text(config)
    notes = [] if parts == "every parameter" else [parts]
    notes += [f"code at {config['finetune_code_lr']:g}"] if joint else []
    return (f"{config['finetune_steps']} {'joint' if joint else 'fine-tuning'} steps at {config['finetune_lr']:g}"
            + (f" ({', '.join(notes)})" if notes else ""))


def fitted_text(config: dict) -> str:
    """What an adaptation fitted, for the report: 'code only', 'code, then N fine-tuning steps at LR'
    or 'code and networks, N joint steps at LR (code at LR)'."""
    if not config.get("finetune_steps"):
        return "code only"
    return ("code, then " if config.get("code_steps") else "code and networks, ") + steps_text(config)


def schedule_text(config: dict) -> str:
    """The table's account of the fit: 'N Adam steps at LR[, then M on PARTS at LR]' or 'M Adam steps
    on PARTS at once, the code at LR and the networks at LR'."""
    code = f"{config['code_steps']} Adam steps at {config['code_lr']:g}" if config.get("code_steps") else ""
    if not config.get("finetune_steps"):
        tuned = ""
    elif config.get("finetune_code_lr") is not None:
        tuned = (f"{config['finetune_steps']} Adam steps on {parts_text(config)} at once, the code "
                 f"at {config['finetune_code_lr']:g} and the networks at {config['finetune_lr']:g}")
    else:
        tuned = f"{config['finetune_steps']} on {parts_text(config)} at {config['finetune_lr']:g}"
    return ", then ".join(text for text in (code, tuned) if text)


def validation_text(validation: dict | None, method: str = "ssd") -> str:
    """The table's sentence on how ``method``'s adaptation was chosen."""
    if method != "ssd":
        return f"The code alone ({DISPLAY[method]}'s networks are not fine-tuned). "
    if not validation or not validation["candidates"]:
        return "No deformed training scene to validate on: the code alone. "
    tried = "; ".join(f"{steps_text(c['config'])}: "
                      + (f"{c['validation_cd']:.4f}" if c["validation_cd"] is not None else "failed")
                      + f" in {c['seconds']:.1f} s"
                      for c in validation["candidates"])
    return (f"Chosen on the held-out training scene {validation['held_out']} (CD x 1e3, adapted to the other "
            f"training scenes; {validation['seconds']:.0f} s): {tried}. ")


def adapt_run(method: str, base, nominal, deformed, eval_points: int) -> tuple[object, object, dict, float, float]:
    """(adapted model, chosen config, validation facts, choosing seconds, adaptation seconds): SSD
    chooses among ``CANDIDATES`` on a held-out training scene; VIRDO fits the code alone."""
    started = time.perf_counter()
    if method == "ssd":
        chosen, validation = choose_adaptation(base, nominal, deformed, eval_points)
        adapt_fn = adapt
    else:
        chosen, validation = VirdoAdaptConfig(), {"held_out": None, "candidates": []}
        adapt_fn = virdo_adapt
    choose_seconds = time.perf_counter() - started
    started = time.perf_counter()
    adapted = adapt_fn(base, nominal, deformed, chosen)
    return adapted, chosen, validation, choose_seconds, time.perf_counter() - started


def run(k: int, target: int, split, split_name: str, options: dict, dataset: Dataset,
        settings: common.Settings, out_dir: Path, base_dir: Path, retrain_dir: Path, method: str = "ssd") -> dict:
    """Adapts ``method``'s base run to split k's target, scores it, writes ``out_dir``; returns the
    document."""
    identity = {"experiment": "object_gen", "split": split_name, "options": options,
                "preset": settings.preset.name, "seed": settings.seed,
                "data": sim.portable_data_path(settings.data_path)}
    adapt_identity = {**identity, "experiment": "object_gen_adapt"}
    module = methods.get(method)
    with training.run_dir_lock(out_dir):
        common.check_output_folder(out_dir, adapt_identity, (), split.test.scenes, settings.fresh)
        base, _ = common.fit_method(module, base_split(dataset, target), settings, base_dir / "runs" / method)
        target_scenes = [s for s in split.train if s.object_id == target]
        nominal = next(s for s in target_scenes if s.is_nominal)
        deformed = [s for s in target_scenes if not s.is_nominal]
        adapted, chosen, validation, choose_seconds, adapt_seconds = adapt_run(
            method, base, nominal, deformed, settings.preset.eval_points)
        scenes = list(split.test.scenes)
        outputs, _ = common.reconstruct_scenes(module, adapted, scenes, settings.progress)
        per_scene, failures = scoring.score_all(outputs, scenes, settings.preset.eval_points, scoring.EVAL_SEED)
        entry = {**scoring.summary(per_scene, failures), "per_scene": per_scene, "failures": failures,
                 "num_test_scenes": len(scenes), "params": int(adapted.num_params),
                 "train_seconds": float(adapt_seconds), "epochs": 0, "preset": settings.preset.name,
                 "run_dir": str(Path("..") / base_dir.name / "runs" / method),
                 "provenance": common.entry_provenance("experiments.adaptation", method)}
        document = {
            **adapt_identity, "units": scoring.UNITS, "methods": {method: entry},
            "adaptation": {"adapt_seconds": adapt_seconds, "base_train_seconds": float(base.train_seconds),
                           "adapt_config": config_fields(chosen),
                           "validation": {**validation, "seconds": choose_seconds},
                           "retraining": retraining_entry(retrain_dir, identity, method)},
            "eval": {"num_points": settings.preset.eval_points, "seed": scoring.EVAL_SEED,
                     "fscore_taus": list(scoring.FSCORE_TAUS)},
            "num_train_scenes": len(split.train.scenes), "num_test_scenes": len(scenes), "figures": [],
        }
        table = render_table(document)
        common.claim(out_dir, [out_dir / common.METRICS_FILE, out_dir / common.TABLE_FILE])
        write_json(document, out_dir / common.METRICS_FILE)
        write_text(table, out_dir / common.TABLE_FILE)
    print(table)
    return document
