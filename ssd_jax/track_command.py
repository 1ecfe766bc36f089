"""``python -m ssd_jax track``: a run tracks one object through a sequence file, a PLY per frame.

    python -m ssd_jax track --run RUN --object K --sequence FILE --out meshes/ [--overwrite]
                            [--units normalised|metric]

The run (any registered method's, ``ssd_jax.run_folder``) follows the
sequence (``ssd_jax.data.sequence``, as ``experiments.tracking`` and
``ssd_jax.sim.sequence`` write it) with ``ssd_jax.track.Tracker``, frames
carrying up to twice the object's largest training force
(``ssd_jax.track.force_limit_of``). Each answered frame is written as
``OUT/frame_NNNN.ply`` (a mesh, or the lookup's points), and
``OUT/latencies.json`` holds every frame's seconds, the median and 95th
percentile after the first frame (which compiles) and the refused frames.
A bad frame (no point, a non-finite value, a force outside the range) is one
warning line naming its number, and the track goes on.

``--units metric`` (``ssd_jax.units``): the sequence's lengths (observed
points, cameras, ground-truth vertices) are metres in the object's frame,
mapped into the normalised frame by the transform the run's data records of
the object before the frames are checked and tracked, and every PLY is
written in metres. ``normalised`` (the default) takes and writes the data's
frame as it is. Forces are newtons in either.

``--out`` may not be inside the run folder; a file there that this program
did not write (a PLY without its mark, a latencies.json of anything else) is
refused unless ``--overwrite``. A sequence of another object than
``--object`` is refused.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ssd_jax import methods, run_folder, units
from ssd_jax.data.sequence import read_sequence
from ssd_jax.io import export_mesh, read_json, write_json, written_by_export_mesh
from ssd_jax.methods import ReconstructionFailure
from ssd_jax.track import Tracker, force_limit_of

LATENCIES_FILE = "latencies.json"
LATENCIES_KIND = "ssd_jax track latencies"  # the mark by which a latencies.json of this command is known


def frame_file(out: Path, frame: int) -> Path:
    """``OUT/frame_NNNN.ply``."""
    return out / f"frame_{frame:04d}.ply"


def ours(path: Path) -> bool:
    """Whether an existing file at ``path`` is one this command writes."""
    if path.suffix == ".ply":
        return written_by_export_mesh(path)
    try:
        return read_json(path).get("kind") == LATENCIES_KIND
    except (OSError, ValueError, AttributeError):
        return False


def check_out(out: Path, run_dir: Path, frames: int, overwrite: bool) -> None:
    """Refuses an ``--out`` inside the run folder, or one holding files this command would replace and
    did not write (unless ``overwrite``)."""
    if out.resolve().is_relative_to(run_dir.resolve()):
        raise ValueError(f"--out {out} is inside the run folder {run_dir}; choose another folder")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    targets = [frame_file(out, frame) for frame in range(frames)] + [out / LATENCIES_FILE]
    foreign = [path for path in targets if path.exists() and not ours(path)]
    if foreign and not overwrite:
        raise ValueError(f"{foreign[0]}: not written by ssd_jax ({len(foreign)} such file(s) in --out); pass "
                         "--overwrite to replace them, or choose another --out")


def latency_summary(seconds: list[float]) -> dict:
    """Median and 95th percentile of the frames after the first (None without them)."""
    after = seconds[1:]
    return {"median_s": float(np.median(after)) if after else None,
            "p95_s": float(np.percentile(after, 95)) if after else None}


def command_track(args: argparse.Namespace) -> None:
    """The ``track`` subcommand (the module docstring)."""
    run_dir, out = Path(args.run), Path(args.out)
    record = run_folder.read_record(run_dir)
    sequence = read_sequence(args.sequence)
    if sequence.object_id != args.object:
        raise ValueError(f"{args.sequence} is a sequence of object {sequence.object_id}, not --object {args.object}")
    check_out(out, run_dir, len(sequence), args.overwrite)
    transform = units.run_transform(args.units, record, args.object)
    sequence = units.sequence_to_normalised(sequence, transform)
    model = methods.get(record["method"]).load(run_dir)
    limit = force_limit_of(record.get("training_range") or {}, args.object)
    tracker = Tracker(model, args.object, force_limit=limit)
    out.mkdir(parents=True, exist_ok=True)
    rows, seconds = [], []
    for frame in tqdm(range(len(sequence)), desc=f"track object {args.object}", unit="frame", file=sys.stderr):
        start = time.perf_counter()
        answer = tracker.update(sequence.observed[frame], sequence.force[frame])
        seconds.append(time.perf_counter() - start)
        if isinstance(answer, ReconstructionFailure):
            print(f"warning: {answer.reason}", file=sys.stderr)
            rows.append({"frame": frame, "seconds": seconds[-1], "written": None, "refused": answer.reason})
            continue
        path = export_mesh(units.in_units(answer, transform), frame_file(out, frame))
        rows.append({"frame": frame, "seconds": seconds[-1], "written": path.name, "refused": None})
    write_json({"kind": LATENCIES_KIND, "method": record["method"], "object": args.object,
                "sequence": str(args.sequence), "units": args.units, "force_limit_n": limit, "frames": rows,
                "after_first_frame": latency_summary(seconds),
                "refused_frames": [frame for frame, _ in tracker.refused]}, out / LATENCIES_FILE)
    written = sum(row["written"] is not None for row in rows)
    print(f"wrote {written} of {len(rows)} frames to {out} and {out / LATENCIES_FILE}"
          + (f"; refused frames {', '.join(str(f) for f, _ in tracker.refused)}" if tracker.refused else ""))


def add_parser(commands) -> None:
    """Adds the ``track`` subcommand to the command line's subparsers."""
    track = commands.add_parser("track", help="track an object through a sequence file, one PLY per frame")
    track.add_argument("--run", required=True)
    track.add_argument("--object", type=int, required=True)
    track.add_argument("--sequence", required=True, help="a sequence .npz (ssd_jax.data.sequence)")
    track.add_argument("--out", required=True, help="output folder of frame_NNNN.ply and latencies.json")
    track.add_argument("--overwrite", action="store_true", help="replace files in --out that ssd_jax did not write")
    units.add_option(track)
    track.set_defaults(handler=command_track)
