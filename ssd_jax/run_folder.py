"""One kind of run folder: the marker that says this program made it, and the record every command reads.

    with claimed(run_dir):                      # refuses a folder this program did not make
        model = method.fit(train, run_dir, ...)
    write_record(run_dir, RunRecord(method, data, fingerprint, split, options), train)
    record = read_record(run_dir)               # cli.json, checked; RunFolderError naming the file

``python -m ssd_jax train`` and the experiments' harness train the same way:
they claim the folder, fit, and write the same record, ``cli.json`` (method,
resolved data path, ``ssd_jax.data.fingerprint.data_fingerprint`` of the data's content, split name and
options, ``methods.training_range`` of the training set). ``render``,
``evaluate``, ``estimate`` and ``view`` read it, whoever trained the run.

A folder is claimed only if it does not exist, is empty, or holds the marker
``ssd_jax_run.json`` that claiming writes; a folder of anything else (a
user's ``config.json``, say) is refused, and nothing in it is touched. A
claim whose training is refused before it wrote anything is undone: the
marker goes, and the folder too where the claim created it.
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Iterator


from ssd_jax import methods
from ssd_jax.io import read_json, write_json

MARKER_FILE = "ssd_jax_run.json"
MARKER = {"written_by": "ssd_jax", "about": "a run folder of ssd_jax: python -m ssd_jax train and the "
          "experiments train only into an empty folder or one holding this file"}
RECORD_FILE = "cli.json"
RECORD_FIELDS = {"method": str, "data": str, "split": str, "options": dict}  # the record's required fields
LEFT_BY_A_REFUSAL = {MARKER_FILE, "run.lock"}  # what a refused training may leave in a folder it claimed


class RunFolderError(ValueError):
    """A folder that is not, or cannot become, a run folder of this program; the message names it."""


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """What a run was trained on: the method, the data file and its content, the split."""

    method: str
    data: str  # the dataset's resolved path
    data_fingerprint: str  # ``data_fingerprint`` of its content
    split: str
    options: dict


def is_marked(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds this program's marker."""
    marker = Path(run_dir) / MARKER_FILE
    if not marker.is_file():
        return False
    document = read_json(marker)
    return isinstance(document, dict) and document.get("written_by") == MARKER["written_by"]


def check_claimable(run_dir: Path) -> None:
    """Refuses (``RunFolderError``) a folder that is neither absent, empty nor marked as this program's."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: not a directory; choose a new or empty folder for the run")
    if not run_dir.exists() or is_marked(run_dir):
        return
    names = sorted(path.name for path in run_dir.iterdir())
    if names:
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        raise RunFolderError(f"{run_dir}: holds {shown} but no {MARKER_FILE}, so it is not a run folder of "
                             "ssd_jax; training claims only a new or empty folder or one of its own runs: "
                             "choose another folder")


def _missing_parents(path: Path) -> list[Path]:
    """``path`` and its ancestors that do not exist, innermost first."""
    missing = []
    while not path.exists():
        missing.append(path)
        path = path.parent
    return missing


def _undo_claim(run_dir: Path, created: list[Path]) -> None:
    """Removes the marker (and the lock) of a claim whose training left nothing else, then the folders
    the claim created, innermost first, while they are empty."""
    if not {path.name for path in run_dir.iterdir()} <= LEFT_BY_A_REFUSAL:
        return
    for name in LEFT_BY_A_REFUSAL:
        (run_dir / name).unlink(missing_ok=True)
    for folder in created:
        with contextlib.suppress(OSError):
            folder.rmdir()


@contextlib.contextmanager
def claimed(run_dir: Path) -> Iterator[Path]:
    """Claims ``run_dir`` for the block's training: refuses it unless ``check_claimable``, writes the
    marker (the first process of a job, once every process has checked), and undoes the claim when
    the block raises before anything but the marker and the lock was written."""
    from ssd_jax import training

    run_dir = Path(run_dir)
    check_claimable(run_dir)
    training.sync_processes(f"checked {run_dir} for a claim")
    created = _missing_parents(run_dir)
    if training.is_primary_process() and not is_marked(run_dir):
        write_json(MARKER, run_dir / MARKER_FILE)
    try:
        yield run_dir
    except BaseException:
        if training.is_primary_process():
            _undo_claim(run_dir, created)
        raise


def write_record(run_dir: Path, record: RunRecord, train) -> Path:
    """Writes the run's record (``RECORD_FILE``), with the training range of ``train``, atomically."""
    document = {**dataclasses.asdict(record), "training_range": methods.training_range(train)}
    return write_json(document, Path(run_dir) / RECORD_FILE)


def read_record(run_dir: Path) -> dict:
    """The run's record (method, data, fingerprint, split, options, training range), checked."""
    run_dir = Path(run_dir)
    path = run_dir / RECORD_FILE
    if not run_dir.is_dir():
        raise RunFolderError(f"--run {run_dir}: no such directory")
    if not path.exists():
        raise RunFolderError(f"{path}: missing; {run_dir} is not a finished run of python -m ssd_jax train "
                             "or of an experiment")
    record = read_json(path)
    if not isinstance(record, dict):
        raise RunFolderError(f"{path}: expected a JSON object, got {type(record).__name__}")
    for field, kind in RECORD_FIELDS.items():
        if not isinstance(record.get(field), kind):
            raise RunFolderError(f"{path}: field {field!r} is missing or not a JSON {kind.__name__}")
    if record["method"] not in methods.REGISTRY:
        raise RunFolderError(f"{path}: field 'method' is {record['method']!r}, not one of "
                             f"{', '.join(methods.names())}")
    return record
