"""The viewer (``ssd_jax.viewer``) on a smoke SSD run of the simulator's tiny data, driven from Python.

GUI handles are set from Python (which fires their ``on_update`` callbacks,
as a page does), and the server's mesh is checked against an independent
``ssd.render`` of the same object, contact and force; the Chamfer against
``scoring``; the comparison run against ``nearest.render``; the refusals of
``python -m ssd_jax view`` against their one-line messages.

What a page may send is tried as a hostile page would: Save PLY with names
that leave the save folder, non-finite and out-of-range slider values (also
after rewriting a slider's bounds), choices outside the dropdowns, non-finite
click rays. Each refusal is checked against its message in the panel and
against checksums of every file under the test's folder, taken before and
after (nothing outside the save folder changes; on a refusal nothing at all).
The command's default address is checked in the kernel's table of listening
sockets (``/proc/net/tcp``) and by connecting through this machine's other
interfaces' addresses.
"""

import argparse
import errno
import hashlib
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import trimesh

from ssd_jax import __main__ as cli
from ssd_jax import methods, scoring
from ssd_jax.data import load, splits
from ssd_jax.io import write_json
from ssd_jax.sim import default_dataset_path
from ssd_jax.ssd import configs
from ssd_jax.viewer.app import SEE_THROUGH, TRUTH_POINTS_SHOWN, evenly_spaced, serve
from ssd_jax.viewer.command import add_options, command_view, exposure_warning, is_loopback
from ssd_jax.viewer.session import first_hit, load_session, patch_at, training_force_range
from ssd_jax.viewer import validate
from ssd_jax.viewer.validate import Refused, check_choice, check_force, check_ray, check_save_name, save_in_folder

REPOSITORY = Path(__file__).resolve().parents[1]

SPLIT, SPLIT_OPTIONS = "highest", {"num_withheld": 1}
# The smoke model with learning rates high enough that 30 epochs give shapes that follow the force;
# one checkpoint at the end (writing checkpoints is most of a smoke run's time).
RUN_CONFIG = configs.preset("smoke", epochs=30, lr_networks=1e-2, lr_object_codes=1e-2, lr_schedule="cosine",
                            warmup_fraction=0.05, checkpoint_every=10_000, log_every=100)


def train_viewer_runs(root):
    """An SSD run (with the ``cli.json`` that ``python -m ssd_jax train`` writes) and a nearest run in the
    harness layout (``runs/nearest``), on the tiny data's 'highest' split; reused when already in ``root``."""
    data = default_dataset_path("tiny")
    split = splits.make(SPLIT, load(data), **SPLIT_OPTIONS)
    ssd_run, nearest_run = root / "viewer_ssd", root / "runs" / "nearest"
    methods.get("ssd").fit(split.train, ssd_run, preset=RUN_CONFIG, progress=False)
    write_json({"method": "ssd", "data": str(data), "split": SPLIT, "options": SPLIT_OPTIONS}, ssd_run / cli.CLI_FILE)
    if not (nearest_run / "config.json").exists():
        methods.get("nearest").fit(split.train, nearest_run, preset="smoke", progress=False)
    return ssd_run, nearest_run, split


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return train_viewer_runs(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def viewer(runs, tmp_path_factory):
    ssd_run, nearest_run, _ = runs
    save_dir = tmp_path_factory.mktemp("saving") / "views"
    shown = serve(load_session(ssd_run, compare=[nearest_run]), "127.0.0.1", 0, save_dir)
    yield shown
    shown.stop()


def checksums(root: Path) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under ``root`` (a link: of its target's name)."""
    sums = {}
    for path in sorted(root.rglob("*")):
        if path.is_symlink():
            sums[str(path.relative_to(root))] = "link to " + str(path.readlink())
        elif path.is_file():
            sums[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return sums


def click_save(viewer, name, overwrite=False) -> str:
    """Types ``name`` in the panel, sets Overwrite, presses Save PLY; the panel's status afterwards."""
    viewer.overwrite_checkbox.value = overwrite
    viewer.ply_name.value = name
    viewer.save_button.value = True  # a click
    return viewer.status_text.content


def ssd_vertices(viewer, object_id, contact, force):
    """SSD's own rendering (``ssd.render``) of the shape, independent of the viewer's fast path."""
    return methods.get("ssd").render(viewer.session.model, object_id, contact, np.asarray(force)).vertices


def pick_scene(viewer, scene):
    """Chooses a dataset scene in the page's dropdowns."""
    object_label = next(k for k, v in viewer.object_options.items() if v == scene.object_id)
    viewer.object_dropdown.value = object_label
    options = viewer.scene_dropdown.options
    viewer.scene_dropdown.value = options[[s.key for s in viewer.session.scenes_of(scene.object_id)].index(scene.key)]


def test_force_sliders_span_the_training_range(viewer, runs):
    _, _, split = runs
    forces = np.array([np.zeros(3)] + [s.force for s in split.train.deformed()])
    for axis, slider in enumerate(viewer.force_sliders):
        assert slider.min == pytest.approx(forces[:, axis].min()) and slider.max == pytest.approx(forces[:, axis].max())
    test_keys = {s.key for s in split.test}
    for object_id in (0, 1):
        options = viewer._scene_options(object_id)
        for scene, option in zip(viewer.session.scenes_of(object_id), options):
            role = "nominal" if scene.is_nominal else "(test)" if scene.key in test_keys else "(train)"
            assert role in option


def test_moving_a_slider_renders_ssds_shape(viewer, runs):
    _, _, split = runs
    scene = split.train.deformed(1)[0]
    pick_scene(viewer, scene)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 1, scene.contact, scene.force), atol=1e-5)
    before = np.array(viewer.mesh.vertices)
    slider = viewer.force_sliders[1]
    target = slider.min if scene.force[1] > (slider.min + slider.max) / 2 else slider.max
    slider.value = float(target)
    force = np.array([scene.force[0], target, scene.force[2]], np.float32)
    np.testing.assert_allclose(viewer.state.force, force, atol=1e-6)
    expected = ssd_vertices(viewer, 1, scene.contact, force)
    np.testing.assert_allclose(viewer.mesh.vertices, expected, atol=1e-5)
    assert np.abs(expected - before).max() > 1e-2  # the force moved the shape: the check above can fail
    assert len(viewer.update_seconds) > 0 and all(s > 0 for s in viewer.update_seconds)
    assert f"update #{viewer.updates}" in viewer.timing_text.content and " ms" in viewer.timing_text.content


def test_an_object_opens_on_its_first_deformed_scene_and_nominal_is_a_choice(viewer):
    viewer.object_dropdown.value = next(k for k, v in viewer.object_options.items() if v == 0)
    first = viewer.session.dataset.deformed(0)[0]
    assert viewer.scene_dropdown.value.startswith(f"deformation {first.deform_id} ")
    np.testing.assert_allclose(viewer.state.force, first.force)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 0, first.contact, first.force), atol=1e-5)
    viewer.scene_dropdown.value = "nominal"
    assert all(s.value == 0.0 for s in viewer.force_sliders)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 0, None, np.zeros(3)), atol=1e-5)


def test_a_click_presses_the_mesh_where_the_ray_meets_it(viewer):
    viewer.object_dropdown.value = next(k for k, v in viewer.object_options.items() if v == 0)
    origin, direction = np.array([0.05, 3.0, 0.6]), np.array([0.0, -1.0, 0.0])
    pressed = trimesh.Trimesh(viewer.mesh.vertices, viewer.mesh.faces, process=False)  # the shape clicked on
    hit = viewer.press_at(origin, direction)
    _, distance, _ = trimesh.proximity.closest_point(pressed, hit[None])
    crossings, _, _ = pressed.ray.intersects_location(origin[None], direction[None], multiple_hits=True)
    assert np.allclose(hit[[0, 2]], origin[[0, 2]]) and distance[0] < 1e-6  # on the ray and on the mesh
    assert len(crossings) >= 2 and hit[1] == pytest.approx(crossings[:, 1].max())  # the first crossing
    contact = viewer.state.contact
    radius, size = viewer.session.patch_radius[0], viewer.session.patch_size[0]
    assert 3 <= len(contact) <= size and np.linalg.norm(contact - hit, axis=1).max() <= radius + 1e-6
    assert np.allclose(viewer.patch.points, contact)
    force = np.array([s.value for s in viewer.force_sliders], np.float32)
    np.testing.assert_allclose(viewer.mesh.vertices, ssd_vertices(viewer, 0, contact, force), atol=1e-5)
    assert viewer.press_at(origin + [5.0, 0.0, 0.0], direction) is None and "missed" in viewer.status_text.content


def test_ground_truth_toggle_and_chamfer_of_the_reference_scene(viewer, runs):
    _, _, split = runs
    scene = split.test.deformed(0)[0]
    pick_scene(viewer, scene)
    assert viewer.wait_idle()
    assert not viewer.session.force_range.contains(scene.force)  # a withheld force: beyond the sliders
    np.testing.assert_allclose(viewer.state.force, scene.force)
    assert "outside the training range" in viewer.force_text.content
    assert len(scene.surface) <= TRUTH_POINTS_SHOWN  # the tiny data's cloud is drawn whole
    np.testing.assert_allclose(viewer.truth.points, scene.surface)
    assert viewer.truth.visible
    expected = scoring.chamfer_x1e3(methods.get("ssd").render(viewer.session.model, 0, scene.contact, scene.force),
                                    scene)
    assert viewer.chamfer["ssd"] == pytest.approx(expected, rel=1e-4)
    assert f"{expected:.4f}" in viewer.metrics_text.content
    assert viewer.mesh.opacity == SEE_THROUGH  # the points inside the mesh show through it
    viewer.truth_checkbox.value = False
    assert not viewer.truth.visible and viewer.mesh.opacity is None
    viewer.truth_checkbox.value = True
    assert viewer.truth.visible and viewer.mesh.opacity == SEE_THROUGH


def test_the_comparison_run_shows_nearests_answer(viewer, runs):
    _, nearest_run, split = runs
    scene = split.train.deformed(1)[1]
    pick_scene(viewer, scene)
    assert viewer.wait_idle()
    nearest = methods.get("nearest")
    answer = nearest.render(nearest.load(nearest_run), 1, scene.contact, scene.force)
    np.testing.assert_allclose(viewer.compare_nodes[0].points, answer.points)
    assert viewer.chamfer["nearest"] == pytest.approx(scoring.chamfer_x1e3(answer, scene), rel=1e-6)
    assert viewer.compare_bars[0].value == 100.0 and "Chamfer" in viewer.compare_texts[0].content


def test_save_writes_the_shown_mesh_in_the_save_folder_only(viewer, runs):
    root, save_dir = viewer.save_dir.parent, viewer.save_dir
    (root / "sentinel.ply").write_bytes(b"the user's own file")
    before = checksums(root)
    assert "Saved `'views/shown.ply'`" in click_save(viewer, "shown.ply")
    path = save_dir / "shown.ply"
    saved = trimesh.load(path, process=False)
    np.testing.assert_allclose(saved.vertices, viewer.mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(saved.faces, viewer.renderer.template(viewer.state.object_id).faces)
    after = checksums(root)
    assert after.pop("views/shown.ply") and after == before  # one new file, nothing else changed

    first = path.read_bytes()
    pick_scene(viewer, runs[2].train.deformed(0)[1])  # another shape
    assert "already exists in the save folder; tick Overwrite" in click_save(viewer, "shown.ply")
    assert path.read_bytes() == first
    assert "Saved `'views/shown.ply'`" in click_save(viewer, "shown.ply", overwrite=True)
    np.testing.assert_allclose(trimesh.load(path, process=False).vertices, viewer.mesh.vertices, atol=1e-6)
    assert path.read_bytes() != first and sorted(p.name for p in save_dir.iterdir()) == ["shown.ply"]


def test_save_refuses_names_that_leave_the_save_folder(viewer, tmp_path):
    root, save_dir = viewer.save_dir.parent, viewer.save_dir
    save_dir.mkdir(exist_ok=True)
    (root / "x.ply").write_bytes(b"where ../x.ply would land")
    victim = tmp_path / "victim.ply"
    victim.write_bytes(b"the user's own file")
    (save_dir / "link.ply").symlink_to(victim)
    refused = {
        "../x.ply": "would leave the save folder ('..')",
        str(victim): "is an absolute path",
        "sub/x.ply": "names a folder",
        "..\\x.ply": "would leave the save folder",
        "..": "would leave the save folder",
        ".hidden.ply": "hidden name",
        "x\x00.ply": "control characters",
        "x.txt": "does not end in .ply",
        "": "the PLY name is empty",
        "link.ply": "already exists in the save folder",
    }
    before, outside = checksums(root), checksums(tmp_path)
    for name, reason in refused.items():
        status = click_save(viewer, name)
        assert status.startswith("Refused: ") and reason in status and "nothing was written" in status, name
    status = click_save(viewer, "link.ply", overwrite=True)  # a link is never written through
    assert "is not a regular file; it is left as it is" in status
    assert checksums(root) == before and checksums(tmp_path) == outside


def test_save_in_folder_without_hard_links_still_never_replaces_a_file(tmp_path, monkeypatch):
    def no_links(source, target):
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(validate.os, "link", no_links)
    folder = tmp_path / "views"
    path = save_in_folder(lambda written: written.write_bytes(b"first"), folder, "a.ply", overwrite=False)
    assert path == folder / "a.ply" and path.read_bytes() == b"first"
    with pytest.raises(Refused, match="already exists in the save folder"):
        save_in_folder(lambda written: written.write_bytes(b"second"), folder, "a.ply", overwrite=False)
    assert path.read_bytes() == b"first" and sorted(p.name for p in folder.iterdir()) == ["a.ply"]


@pytest.mark.parametrize("name", ["shown.ply", "a b.PLY", "mesh-1_final.v2.ply", "é.ply"])
def test_check_save_name_accepts_bare_ply_names(name):
    assert check_save_name(name) == name


@pytest.mark.parametrize("name, reason", [
    ("../x", "would leave the save folder ('..')"),
    ("/etc/passwd.ply", "is an absolute path"),
    ("\\server\\x.ply", "is an absolute path"),
    ("a/b.ply", "names a folder"),
    ("a\\b.ply", "names a folder"),
    (".", "hidden name"),
    (".ply", "hidden name"),
    ("..x.ply", "hidden name"),
    ("x\n.ply", "control characters"),
    ("x\u202e.ply", "control characters"),  # a right-to-left override
    ("x" * 252 + ".ply", "longer than 255 bytes"),
    ("mesh.ply.txt", "does not end in .ply"),
    ("   ", "the PLY name is empty"),
    (None, "the PLY name is empty"),
])
def test_check_save_name_refuses(name, reason):
    with pytest.raises(Refused) as refusal:
        check_save_name(name)
    assert reason in str(refusal.value) and "\n" not in str(refusal.value)


def test_check_force_accepts_the_range_and_refuses_the_rest():
    low, high = np.array([-1.0, 0.0, -2.0], np.float32), np.array([1.0, 3.0, 0.0], np.float32)
    np.testing.assert_array_equal(check_force([0.5, 3.0, -2.0], low, high), [0.5, 3.0, -2.0])
    assert check_force([0.5, 3.0, -2.0], low, high).dtype == np.float32
    np.testing.assert_array_equal(check_force([1 + 1e-7, 0, 0], low, high), [1.0, 0.0, 0.0])  # a step's rounding
    for values, reason in [([float("nan"), 0, 0], "fx = nan N is not a finite number"),
                           ([0, float("inf"), 0], "fy = inf N is not a finite number"),
                           ([0, 0, -float("inf")], "fz = -inf N is not a finite number"),
                           ([0, 3.01, 0], "fy = 3.01 N is outside its slider's range [0.00, 3.00] N"),
                           ([0, 0, 1e30], "fz = 1e+30 N is outside its slider's range [-2.00, 0.00] N"),
                           ([True, 0, 0], "fx = `True` is not a number"),
                           (["1", 0, 0], "fx = `'1'` is not a number"),
                           ([0, 0], "the force has 2 components, not 3")]:
        with pytest.raises(Refused, match=re.escape(reason)):
            check_force(values, low, high)


def test_check_ray_and_check_choice():
    origin, direction = check_ray((0, 3, 0), (0, -2, 0))
    np.testing.assert_array_equal(origin, [0, 3, 0])
    np.testing.assert_array_equal(direction, [0, -1, 0])
    for ray, reason in [(((0, float("nan"), 0), (0, 1, 0)), "origin `(0.0, nan, 0.0)` is not finite"),
                        (((0, 0, 0), (0, float("inf"), 0)), "direction `(0.0, inf, 0.0)` is not finite"),
                        (((2e6, 0, 0), (0, 1, 0)), "beyond 1e+06"),
                        (((0, 0, 0), (0, 0, 0)), "has no direction"),
                        (((0, 0), (0, 1, 0)), "origin `(0, 0)` is not 3 numbers")]:
        with pytest.raises(Refused, match=re.escape(reason)):
            check_ray(*ray)
    assert check_choice("b", ("a", "b"), "scene") == "b"
    with pytest.raises(Refused, match=re.escape("scene `'c'` is not one of its 2 options")):
        check_choice("c", ("a", "b"), "scene")


def test_a_page_cannot_send_a_force_outside_the_range(viewer, runs):
    pick_scene(viewer, runs[2].train.deformed(1)[0])
    force, vertices, updates = viewer.state.force.copy(), np.array(viewer.mesh.vertices), viewer.updates
    slider = viewer.force_sliders[1]
    shown = slider.value
    for value, reason in [(float("nan"), "fy = nan N is not a finite number"),
                          (float("inf"), "fy = inf N is not a finite number"),
                          (slider.max + 10.0, "outside its slider's range")]:
        slider.value = value  # what a page's message does (viser casts it to float)
        assert viewer.status_text.content.startswith("Refused: fy = ") and reason in viewer.status_text.content
        assert slider.value == shown and viewer.updates == updates
        np.testing.assert_array_equal(viewer.state.force, force)
        np.testing.assert_array_equal(viewer.mesh.vertices, vertices)
    high = float(viewer.session.force_range.high[1])
    slider.max = 1e9  # a page may rewrite the bounds too: the server's range still holds
    slider.value = 1e9
    assert "outside its slider's range" in viewer.status_text.content and slider.max == pytest.approx(high)
    np.testing.assert_array_equal(viewer.state.force, force)


def test_a_page_cannot_choose_outside_the_dropdowns_or_click_a_non_finite_ray(viewer, runs):
    pick_scene(viewer, runs[2].train.deformed(1)[0])
    state, object_shown, scene_shown = viewer.state, viewer.object_dropdown.value, viewer.scene_dropdown.value
    viewer.object_dropdown.value = "7: not an object"
    assert "Refused: object `'7: not an object'` is not one of its" in viewer.status_text.content
    viewer.scene_dropdown.options = ("a scene of the page's own",)  # what a page's message can do
    viewer.scene_dropdown.value = "a scene of the page's own"
    assert "Refused: scene `\"a scene of the page's own\"` is not one of its" in viewer.status_text.content
    assert viewer.object_dropdown.value == object_shown and viewer.scene_dropdown.value == scene_shown
    assert scene_shown in viewer.scene_dropdown.options and viewer.state is state
    assert viewer.press_at((float("nan"), 0, 0), (0, -1, 0)) is None
    assert "Refused: the click's ray origin" in viewer.status_text.content and viewer.state is state


def test_patch_at_takes_the_samples_within_the_radius():
    samples = np.array([[0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [1, 0, 0], [0, 0.05, 0]], np.float32)
    np.testing.assert_array_equal(patch_at(samples, np.zeros(3), 0.2, 10), samples[[0, 1, 4]])
    assert len(patch_at(samples, np.zeros(3), 0.2, 2)) == 2
    np.testing.assert_array_equal(patch_at(samples, np.array([5.0, 0, 0]), 0.2, 10), samples[[1, 2, 3]])


def test_evenly_spaced_keeps_the_ends_and_the_order():
    points = np.arange(30, dtype=np.float32).reshape(10, 3)
    np.testing.assert_array_equal(evenly_spaced(points, 4), points[[0, 3, 6, 9]])
    assert evenly_spaced(points, 20) is points


def test_first_hit_is_the_nearest_crossing_of_the_ray():
    box = trimesh.creation.box(extents=(2, 2, 2))
    np.testing.assert_allclose(first_hit(box, (0, 5, 0), (0, -1, 0)), [0, 1, 0], atol=1e-9)
    assert first_hit(box, (0, 5, 0), (0, 1, 0)) is None


def test_training_force_range_includes_zero():
    scenes = [type("S", (), {"force": np.array(f, np.float32)}) for f in ([1, 2, 3], [2, -1, 4])]
    limits = training_force_range(scenes, "two scenes")
    np.testing.assert_array_equal(limits.low, [0, -1, 0])
    np.testing.assert_array_equal(limits.high, [2, 2, 4])
    assert limits.contains(np.array([1, 0, 1])) and not limits.contains(np.array([3, 0, 0]))


def refusal(arguments, port="0") -> str:
    """The one-line message ``python -m ssd_jax view`` exits with."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["view", *arguments, "--port", port])
    message = str(exit_info.value)
    assert "\n" not in message
    return message


def test_view_refuses_a_missing_or_unreadable_run(tmp_path, runs):
    assert f"--run {tmp_path / 'absent'}: no such directory" in refusal(["--run", str(tmp_path / "absent")])
    assert f"--run {tmp_path}: not a readable ssd run" in refusal(["--run", str(tmp_path)])
    (tmp_path / "elsewhere").mkdir()
    assert "cannot tell its method" in refusal(["--run", str(runs[0]), "--compare", str(tmp_path / "elsewhere")])
    assert "--data" in refusal(["--run", str(runs[0]), "--data", str(tmp_path / "absent.npz")])


def test_view_refuses_a_busy_port(runs):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit, match=f"--port {port}: 127.0.0.1:{port} is already in use"):
            cli.main(["view", "--run", str(runs[0]), "--host", "127.0.0.1", "--port", str(port)])


def local_addresses() -> set[str]:
    """This machine's own IPv4 addresses, from the kernel's routing table (``/proc/net/fib_trie``)."""
    lines = Path("/proc/net/fib_trie").read_text().splitlines()
    return {lines[i - 1].split()[-1] for i, line in enumerate(lines) if line.strip() == "/32 host LOCAL"}


def listening_addresses(pid: int) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket that process ``pid`` listens on (``/proc``)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        target = str(fd.readlink()) if fd.is_symlink() else ""
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    found = set()
    for table, width in (("tcp", 4), ("tcp6", 16)):
        for row in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = row.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and inode in inodes:  # LISTEN
                hex_address, hex_port = local.split(":")
                raw = bytes.fromhex(hex_address)
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, width, 4))  # per 32-bit word, host order
                family = socket.AF_INET if width == 4 else socket.AF_INET6
                found.add((socket.inet_ntop(family, raw), int(hex_port, 16)))
    return found


def connects(host: str, port: int) -> bool:
    """Whether a TCP connection to ``host``:``port`` is accepted."""
    try:
        socket.create_connection((host, port), timeout=5).close()
        return True
    except OSError:
        return False


def first_line(stream, timeout: float, pattern: str) -> str:
    """The first line of ``stream`` matching ``pattern``, read on a thread; AssertionError after ``timeout``."""
    found = []

    def read():
        for line in stream:
            if re.search(pattern, line):
                found.append(line)
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout)
    assert found, f"no line matching {pattern!r} within {timeout:.0f} s"
    return found[0]


def test_the_method_sees_a_socket_open_to_every_interface():
    """The two checks below can fail: a socket on every interface shows as 0.0.0.0 and is reachable."""
    with socket.socket() as wide:
        wide.bind(("0.0.0.0", 0))
        wide.listen()
        port = wide.getsockname()[1]
        assert ("0.0.0.0", port) in listening_addresses(os.getpid())
        assert all(connects(address, port) for address in local_addresses())


def test_view_listens_on_127_0_0_1_only_by_default(runs):
    others = local_addresses() - {"127.0.0.1"}
    command = [sys.executable, "-m", "ssd_jax", "view", "--run", str(runs[0]), "--port", "0"]
    process = subprocess.Popen(command, cwd=REPOSITORY, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = first_line(process.stdout, 240, r"SSD viewer: http://")
        assert re.match(r"SSD viewer: http://127\.0\.0\.1:\d+ ", line), line
        port = int(re.search(r":(\d+) ", line).group(1))
        assert listening_addresses(process.pid) == {("127.0.0.1", port)}
        assert connects("127.0.0.1", port)
        assert not any(connects(address, port) for address in others), others
    finally:
        process.send_signal(signal.SIGINT)
        _, errors = process.communicate(timeout=60)
    assert process.returncode == 0 and "warning" not in errors.lower()
    assert not (runs[0].parent / "views").exists()  # the save folder is made by the first save only


@pytest.mark.parametrize("port", ["99999", "65536", "-1"])
def test_view_refuses_a_port_out_of_range(runs, port):
    before = checksums(runs[0].parent)
    message = refusal(["--run", str(runs[0])], port=port)
    assert message == f"error: --port {port}: not a port number; give 1-65535 (0 picks a free one)"
    assert checksums(runs[0].parent) == before


def test_view_refuses_an_address_of_another_machine(runs):
    before = checksums(runs[0].parent)
    message = refusal(["--run", str(runs[0]), "--host", "8.8.8.8"])
    assert message.startswith("error: --host 8.8.8.8: not an address of this machine (")
    assert "give one of its interfaces' addresses, or leave --host out for 127.0.0.1" in message
    assert "port" not in message.split(";")[0]
    assert checksums(runs[0].parent) == before


def view_options(arguments) -> argparse.Namespace:
    """``arguments`` parsed by the ``view`` subcommand's own options."""
    parser = argparse.ArgumentParser()
    add_options(parser)
    return parser.parse_args(arguments)


def test_view_options_default_to_loopback_and_a_folder_beside_the_run(runs, tmp_path):
    options = view_options(["--run", str(runs[0])])
    assert options.host == "127.0.0.1" and options.save_dir is None
    (tmp_path / "a_file").write_bytes(b"not a folder")
    before = checksums(tmp_path)
    for save_dir, reason in [(tmp_path / "a_file", "not a directory"),
                             (tmp_path / "a_file" / "views", f"{tmp_path / 'a_file'} is not a directory")]:
        with pytest.raises(SystemExit) as exit_info:
            command_view(view_options(["--run", str(runs[0]), "--port", "0", "--save-dir", str(save_dir)]))
        assert str(exit_info.value) == f"error: --save-dir {save_dir}: {reason}"
    assert checksums(tmp_path) == before


def test_exposure_warning_names_who_can_reach_the_page(tmp_path):
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert is_loopback(host) and exposure_warning(host, 8080, tmp_path) is None
    every = exposure_warning("0.0.0.0", 8080, tmp_path)
    assert every.startswith("warning: --host 0.0.0.0: the viewer listens on every interface of this machine, "
                            "port 8080, with no authentication: anyone who can reach it over the network")
    assert f"save PLY files into {tmp_path}" in every and "ssh -L 8080:localhost:8080" in every
    one = exposure_warning("192.0.2.7", 9000, tmp_path)
    assert "listens on 192.0.2.7, port 9000, with no authentication" in one and "\n" not in one
    assert not is_loopback("::") and not is_loopback("")
