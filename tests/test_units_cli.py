"""Metres in and out of ``render``, ``estimate`` and ``track`` (``--units metric``): a beam scanned in millimetres
and bent by a known field, imported, looked up by the nearest baseline and rendered back in metres, against its
analytic bounding box; metric and normalised answers one transform apart (the track's PLYs too, frame by frame);
data without offsets warned about; a sequence in millimetres given as metres refused frame by frame."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from ssd_jax import __main__ as cli
from ssd_jax.data import Dataset, load, save
from ssd_jax.data import __main__ as data_cli
from ssd_jax.data.sequence import FrameSequence, write_sequence
from ssd_jax.data.transform import object_transform
from ssd_jax.sim.sequence import surface_draw
from tests import bent_beam

FORCE_INDEX = 3  # the 2 N press
BOUNDING_BOX_TOLERANCE = 0.02  # of the beam's extent along each axis


@pytest.fixture(scope="module")
def beam_run(tmp_path_factory):
    """(folder, the imported data, a nearest run trained on every scene of it)."""
    folder = tmp_path_factory.mktemp("units")
    data = folder / "beam.npz"
    data_cli.main(["import", str(bent_beam.write_folder(folder / "scans")), "--out", str(data), "--on-surface",
                   "2000", "--near", "300", "--uniform", "200", "--surface", "2000"])
    cli.main(["train", "--method", "nearest", "--data", str(data), "--split", "known", "--out", str(folder / "run"),
              "--preset", "smoke"])
    return folder, data, folder / "run"


def contact_file(folder, force_y: float, units: str, data) -> str:
    """A contact file of the press under F_y, in metres or in the normalised frame of the data."""
    point = bent_beam.contact_point(force_y)[None]
    if units == "normalised":
        point = object_transform(load(data), 0).to_normalised(point)
    path = folder / f"contact_{units}.txt"
    np.savetxt(path, point)
    return str(path)


def render(folder, run, data, units: str, out: str) -> np.ndarray:
    """The vertices (or points) ``render`` writes for the 2 N press in ``units``."""
    force_y = bent_beam.FORCES[FORCE_INDEX]
    cli.main(["render", "--run", str(run), "--object", "0", "--force", f"0,{force_y},0", "--contact",
              contact_file(folder, force_y, units, data), "--units", units, "--out", str(folder / out), "--overwrite"])
    return np.asarray(trimesh.load(folder / out, process=False).vertices)


def assert_bounding_box_matches(points: np.ndarray, force_y: float) -> None:
    """Each face of the points' bounding box within 2 % of the beam's extent along its axis of the analytic one."""
    truth = bent_beam.bounds(force_y)
    error = np.abs(np.stack([points.min(axis=0), points.max(axis=0)]) - truth) / (truth[1] - truth[0])
    assert error.max() <= BOUNDING_BOX_TOLERANCE, error


def test_a_shape_rendered_in_metres_has_the_bent_beams_bounding_box(beam_run):
    folder, data, run = beam_run
    assert_bounding_box_matches(render(folder, run, data, "metric", "metric.ply"), bent_beam.FORCES[FORCE_INDEX])


def test_metric_and_normalised_answers_are_one_recorded_transform_apart(beam_run):
    folder, data, run = beam_run
    metric = render(folder, run, data, "metric", "metric.ply")
    normalised = render(folder, run, data, "normalised", "normalised.ply")
    np.testing.assert_allclose(metric, object_transform(load(data), 0).to_metres(normalised), rtol=0, atol=1e-6)


def test_an_estimate_from_a_partial_cloud_in_metres_is_given_in_metres(beam_run):
    folder, _, run = beam_run
    force_y = bent_beam.FORCES[FORCE_INDEX]
    vertices = bent_beam.bent_beam(force_y).vertices
    np.savetxt(folder / "seen.txt", vertices[vertices[:, 0] > 0])  # one side of the beam, metres
    cli.main(["estimate", "--run", str(run), "--object", "0", "--force", "0", str(force_y), "0", "--points",
              str(folder / "seen.txt"), "--units", "metric", "--out", str(folder / "estimate.ply")])
    assert_bounding_box_matches(np.asarray(trimesh.load(folder / "estimate.ply", process=False).vertices), force_y)


def test_metres_from_data_without_offsets_are_warned_to_be_about_the_normalisation_centre(beam_run, capsys):
    folder, data, _ = beam_run
    unplaced = folder / "unplaced.npz"
    save(Dataset(load(data).scenes, ("beam",)), unplaced)
    cli.main(["train", "--method", "nearest", "--data", str(unplaced), "--split", "known", "--out",
              str(folder / "unplaced_run"), "--preset", "smoke"])
    capsys.readouterr()
    cli.main(["render", "--run", str(folder / "unplaced_run"), "--object", "0", "--force", "0,2,0", "--units",
              "metric", "--out", str(folder / "unplaced.ply")])
    assert "records no object offsets" in capsys.readouterr().err


def test_observed_points_in_millimetres_given_as_metres_are_refused_naming_the_mapping(beam_run):
    folder, _, run = beam_run
    np.savetxt(folder / "seen_mm.txt", bent_beam.bent_beam(2.0).vertices * 1000.0)
    with pytest.raises(SystemExit) as refusal:
        cli.main(["estimate", "--run", str(run), "--object", "0", "--force", "0", "2", "0", "--points",
                  str(folder / "seen_mm.txt"), "--units", "metric", "--out", str(folder / "mm.ply")])
    assert "(given in metres, mapped by the data's transform of the object); give them in metres" in str(refusal.value)
    assert not (folder / "mm.ply").exists()


def beam_sequence_in_metres() -> FrameSequence:
    """The beam pressed at F_y = 1 N, then 2 N: each frame the top half of its bent vertices, metres."""
    forces = (1.0, 2.0)
    rest = bent_beam.bent_beam(0.0)
    vertices, faces = np.asarray(rest.vertices), np.asarray(rest.faces)
    surface_faces, weights = surface_draw(vertices, faces, 200, np.random.default_rng(0))
    observed = []
    for force_y in forces:
        bent = np.asarray(bent_beam.bent_beam(force_y).vertices)
        observed.append(bent[bent[:, 1] > bent[:, 1].mean()].astype(np.float32))
    return FrameSequence(
        object_id=0, deform_id=1, fraction=np.array(forces) / forces[-1],
        force=np.float32([[0.0, f, 0.0] for f in forces]), camera=np.float32([[0.0, 0.5, 0.1]] * len(forces)),
        observed=tuple(observed), rest_vertices=vertices.astype(np.float32),
        displacement=(np.asarray(bent_beam.bent_beam(forces[-1]).vertices) - vertices).astype(np.float32),
        faces=faces, surface_faces=surface_faces, surface_weights=weights.astype(np.float32), noise_std=0.0,
        outlier_fraction=0.0, seed=0, scale=1.0)


def track(run, sequence_file, out, units: str) -> list[np.ndarray]:
    """The vertices (or points) of each frame's PLY that ``track`` writes in ``units``."""
    cli.main(["track", "--run", str(run), "--object", "0", "--sequence", str(sequence_file), "--out", str(out),
              "--units", units])
    assert json.loads((out / "latencies.json").read_text())["units"] == units
    return [np.asarray(trimesh.load(out / f"frame_{frame:04d}.ply", process=False).vertices) for frame in (0, 1)]


def test_tracked_plys_in_metres_are_the_normalised_ones_mapped_by_the_recorded_transform(beam_run):
    folder, data, run = beam_run
    metres = beam_sequence_in_metres()
    transform = object_transform(load(data), 0)
    scale, offset = transform.scale, np.asarray(transform.offset)
    by_hand = dataclasses.replace(metres, observed=tuple(((p - offset) / scale).astype(np.float32)
                                                         for p in metres.observed))
    normalised = track(run, write_sequence(by_hand, folder / "seq_normalised.npz"), folder / "track_n", "normalised")
    metric = track(run, write_sequence(metres, folder / "seq_metres.npz"), folder / "track_m", "metric")
    for frame_metric, frame_normalised in zip(metric, normalised):
        np.testing.assert_allclose(frame_metric, frame_normalised * scale + offset, rtol=0, atol=1e-6)
    assert_bounding_box_matches(metric[1], 2.0)  # the 2 N press looked up, back in metres


def test_a_sequence_in_millimetres_given_as_metres_is_refused_frame_by_frame(beam_run, capsys):
    folder, _, run = beam_run
    metres = beam_sequence_in_metres()
    millimetres = dataclasses.replace(metres, observed=tuple(p * 1000.0 for p in metres.observed))
    cli.main(["track", "--run", str(run), "--object", "0", "--sequence",
              str(write_sequence(millimetres, folder / "seq_mm.npz")), "--out", str(folder / "track_mm"),
              "--units", "metric"])
    captured = capsys.readouterr()
    assert "warning: frame 0: observed points reach" in captured.err and "refused frames 0, 1" in captured.out
    assert not (folder / "track_mm" / "frame_0000.ply").exists()
