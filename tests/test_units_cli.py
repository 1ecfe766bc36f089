"""Metres in and out of ``render`` and ``estimate`` (``--units metric``): a beam scanned in millimetres and bent by
a known field, imported, looked up by the nearest baseline and rendered back in metres, against its analytic
bounding box; metric and normalised answers one transform apart; data without offsets warned about."""

import numpy as np
import pytest
import trimesh

from ssd_jax import __main__ as cli
from ssd_jax.data import Dataset, load, save
from ssd_jax.data import __main__ as data_cli
from ssd_jax.data.transform import object_transform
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
