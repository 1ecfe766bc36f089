"""The viewer's browser GUI (viser): SSD's mesh of an object under a contact and a force, re-rendered on every change.

Panel: the object; a scene of the dataset (it sets the contact patch, the
force and the reference ground truth); fx, fy, fz sliders within the
training range (shown beside them); the ground-truth toggle; the time per
update; the Chamfer x 1e3 against the reference scene; one line and a
progress bar per comparison run; a PLY name, an Overwrite box and Save
PLY. Scene: SSD's mesh (click it to press there: the patch is drawn in
red, the force as an arrow ending on it), the reference scene's surface
points (green, at most TRUTH_POINTS_SHOWN of them; the mesh turns
see-through while they show), and each comparison run's shape below
SSD's, labelled.

A change re-renders SSD's mesh at once (``SSDRenderer``: one compiled call)
and pushes its vertices to every open page; the Chamfer and the comparison
shapes (VIRDO's marching cubes take seconds) are computed by a background
thread once the changes pause, always for the latest state.

The session works in the data's normalised frame and the page shows the
session's ``units`` (``--units metric``: metres in the shown object's frame).
The one place between the two is ``Viewer.frame``, the shown object's
transform: every geometry drawn (SSD's mesh, the patch, the force's arrow,
the ground truth, the comparison shapes) and the scene's layout (labels,
spacing, point sizes, camera) are mapped by it, a click's ray is mapped
back by it before the patch is chosen, and Save PLY writes the mesh mapped
by it.

Whatever a page sends is checked against the server's own state
(``validate``): a slider value that is not finite or lies outside the
session's force range, an object or scene that is not one of the server's
options, a click ray that is not finite, a PLY name that is not a bare
``.ply`` name: each is refused with a message in the panel, the controls
go back to the shown state, and nothing is rendered or written. Save PLY
writes only into the save folder (``save_dir``), which the page names by
its folder name alone.

    viewer = Viewer(session, viser.ViserServer(host="127.0.0.1", port=8080), Path("views"))
    viewer.force_sliders[1].value = 2.0     # fires on_update: re-renders
    viewer.wait_idle()                      # the Chamfer and comparisons are done
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh
import viser

from ssd_jax import scoring
from ssd_jax.data import Scene
from ssd_jax.data.transform import ObjectTransform
from ssd_jax.io import export_mesh
from ssd_jax.methods import ReconstructionFailure, SurfacePoints
from ssd_jax.ssd.reconstruct import nominal_contact, to_mesh
from ssd_jax.units import METRIC, in_units
from ssd_jax.viewer.session import Comparison, Session, SSDRenderer, first_hit, patch_at
from ssd_jax.viewer.validate import Refused, check_choice, check_force, check_ray, quoted, save_in_folder

TIMING_WINDOW = 20  # updates in the median shown
CLICK_SAMPLES = 20_000  # surface samples of the mesh a click's patch is taken from
COMPARISON_SPACING = 1.0  # normalised units between the shapes, along -y
LABEL_OFFSET = (0.0, 0.35, 0.0)  # a shape's label, from its origin: above its middle
CAMERA_DIRECTION = (1.7, 0.6, 0.9)  # normalised: the initial camera's position from where it looks
PATCH_POINT_SIZE, TRUTH_POINT_SIZE, COMPARE_POINT_SIZE = 0.02, 0.005, 0.01  # normalised units
ARROW_SHAFT, ARROW_HEAD, ARROW_HEAD_LENGTH = 0.01, 0.03, 0.06  # normalised units
SEE_THROUGH = 0.6  # opacity of SSD's mesh while the ground-truth points (inside it) are shown
TRUTH_POINTS_SHOWN = 5_000  # most ground-truth points drawn (the Chamfer uses them all)
BACKGROUND_QUIET_SECONDS = 0.15  # pause in the changes before the Chamfer and comparisons start
ARROW_LENGTH = 0.4  # normalised length of the arrow of the largest training force
SSD_COLOUR, PATCH_COLOUR, TRUTH_COLOUR, COMPARE_COLOUR = (90, 160, 230), (230, 40, 40), (40, 170, 80), (230, 160, 60)
DEFAULT_PLY = "ssd_view.ply"


@dataclasses.dataclass(frozen=True)
class ViewState:
    """What is shown: an object pressed at a contact patch by a force, and the scene it is compared with."""

    object_id: int
    contact: np.ndarray  # (C, 3) float32
    force: np.ndarray  # (3,) float32, newtons
    reference: Scene | None  # the dataset scene drawn as ground truth and scored against
    nominal_patch: bool  # the contact is the run's nominal patch (comparisons get contact=None)


def scene_option(scene: Scene, test_keys: frozenset) -> str:
    """The scene dropdown's entry: 'nominal' or 'deformation 3 (test), |F| 4.21 N'."""
    if scene.is_nominal:
        return "nominal"
    role = " (test)" if scene.key in test_keys else " (train)" if test_keys else ""
    return f"deformation {scene.deform_id}{role}, |F| {np.linalg.norm(scene.force):.2f} N"


def evenly_spaced(points: np.ndarray, count: int) -> np.ndarray:
    """At most ``count`` rows of ``points`` (N, 3), evenly spaced in their order."""
    if len(points) <= count:
        return points
    return points[np.linspace(0, len(points) - 1, count).round().astype(int)]


def initial_scene(scenes: tuple[Scene, ...]) -> Scene:
    """The scene shown first: the object's first deformed scene, else its first."""
    return next((s for s in scenes if not s.is_nominal), scenes[0])


def format_force(force: np.ndarray) -> str:
    """'(0.10, -2.00, 0.30) N, |F| 2.03 N'."""
    return f"({', '.join(f'{v:.2f}' for v in force)}) N, |F| {np.linalg.norm(force):.2f} N"


def reference_note(state: ViewState) -> str:
    """How the shown (contact, force) relate to the reference scene's."""
    scene = state.reference
    if scene is None:
        return "no reference scene"
    same_force = np.allclose(state.force, scene.force, atol=1e-6)
    same_contact = state.nominal_patch if scene.is_nominal else (
        state.contact.shape == scene.contact.shape and np.allclose(state.contact, scene.contact))
    if same_force and same_contact:
        return f"{scene.label}: its own contact and force"
    changed = [name for name, same in (("contact", same_contact), ("force", same_force)) if not same]
    return f"{scene.label}, with another {' and '.join(changed)}"


class _LatestWorker:
    """Runs ``work(item)`` on a daemon thread for the latest submitted item, once submissions pause.

    An item starts only after ``quiet_seconds`` without a newer one, so a
    slider drag does not compete with its own renders for the CPU.
    """

    def __init__(self, work: Callable[[object], None], quiet_seconds: float):
        self._work = work
        self._quiet_seconds = quiet_seconds
        self._condition = threading.Condition()
        self._pending: object | None = None
        self._submitted = 0  # submissions so far
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._loop, daemon=True, name="viewer-background")
        self._thread.start()

    def close(self, timeout: float) -> None:
        """Drops what is pending and ends the thread, waiting up to ``timeout`` for running work."""
        with self._condition:
            self._closed, self._pending = True, None
            self._condition.notify_all()
        self._thread.join(timeout)

    def submit(self, item: object) -> None:
        with self._condition:
            self._pending = item
            self._submitted += 1
            self._condition.notify_all()

    def has_pending(self) -> bool:
        """Whether a newer item waits (the running work may stop early)."""
        with self._condition:
            return self._pending is not None

    def wait_idle(self, timeout: float) -> bool:
        """Blocks until nothing is pending or running; False on timeout."""
        with self._condition:
            return self._condition.wait_for(lambda: self._pending is None and not self._busy, timeout)

    def _next_item(self) -> object | None:
        """The latest item once submissions pause, or None when closed."""
        with self._condition:
            self._condition.wait_for(lambda: self._pending is not None or self._closed)
            seen = None
            while seen != self._submitted and not self._closed:  # wait out a burst of submissions
                seen = self._submitted
                self._condition.wait(self._quiet_seconds)
            if self._closed:
                return None
            item, self._pending, self._busy = self._pending, None, True
            return item

    def _loop(self) -> None:
        while (item := self._next_item()) is not None:
            try:
                self._work(item)
            finally:
                with self._condition:
                    self._busy = False
                    self._condition.notify_all()


class Viewer:
    """The GUI and scene of one session on a viser server; every handler takes ``_lock``."""

    def __init__(self, session: Session, server: viser.ViserServer, save_dir: Path):
        self.session = session
        self.server = server
        self.save_dir = Path(save_dir)
        self.renderer = SSDRenderer(session.model)
        self._lock = threading.RLock()
        self._syncing = False  # True while the viewer sets its own handles (their callbacks then do nothing)
        self.update_seconds: collections.deque = collections.deque(maxlen=TIMING_WINDOW)
        self.updates = 0
        self.chamfer: dict[str, float | None] = {}  # "ssd" and each comparison's method -> Chamfer x 1e3
        self.vertices: np.ndarray | None = None  # (V, 3) SSD's shown vertices, normalised frame
        first = session.objects[0]
        self.state = self._scene_state(first, initial_scene(session.scenes_of(first)))
        self.placed: ObjectTransform | None = None  # the transform the scene's layout was placed by
        self._build_scene()
        self._build_gui()
        self._background = _LatestWorker(self._background_work, BACKGROUND_QUIET_SECONDS)
        self._refresh(contact_changed=True)

    # --- construction -------------------------------------------------------------------------------

    @property
    def frame(self) -> ObjectTransform:
        """The shown object's map from the normalised frame to the page's units."""
        return self.session.transforms[self.state.object_id]

    def shown(self, points: np.ndarray, object_id: int | None = None) -> np.ndarray:
        """(N, 3) float32: normalised points (N, 3) in the page's units, by the shown object's transform
        (or ``object_id``'s)."""
        transform = self.frame if object_id is None else self.session.transforms[object_id]
        return transform.to_metres(points).astype(np.float32)

    def _build_scene(self) -> None:
        scene = self.server.scene
        scene.set_up_direction("+y")
        self._show_template(self.state.object_id)
        self.ssd_label = scene.add_label("/ssd_label", "SSD")
        self.patch = scene.add_point_cloud("/contact_patch", self.shown(self.state.contact), PATCH_COLOUR,
                                           point_size=PATCH_POINT_SIZE, precision="float32")
        self.arrow = scene.add_arrows("/force", self._arrow_points(self.state), PATCH_COLOUR,
                                      shaft_radius=ARROW_SHAFT, head_radius=ARROW_HEAD, head_length=ARROW_HEAD_LENGTH)
        self.truth = scene.add_point_cloud("/ground_truth", np.zeros((1, 3), np.float32), TRUTH_COLOUR,
                                           point_size=TRUTH_POINT_SIZE, precision="float32")
        self.compare_nodes: dict[int, viser.SceneNodeHandle] = {}
        self.compare_labels = [scene.add_label(f"/compare_label_{index}", comparison.method)
                               for index, comparison in enumerate(self.session.comparisons)]
        self._place_layout()

    def _below(self, index: int) -> np.ndarray:
        """(3,) normalised offset of comparison ``index`` (0-based) from SSD's shape, along -y."""
        return np.array([0.0, -COMPARISON_SPACING * (index + 1), 0.0])

    def _place_layout(self) -> None:
        """Places the labels, point and arrow sizes and the camera by the shown object's transform (open
        pages' cameras too, where another object's transform had placed them)."""
        frame = self.frame
        below = COMPARISON_SPACING * len(self.session.comparisons)
        look_at = np.array([[0.0, -below / 2, 0.0]])
        target = tuple(frame.to_metres(look_at)[0])
        position = tuple(frame.to_metres(look_at + np.array(CAMERA_DIRECTION) * (1 + 0.6 * below))[0])
        self.server.initial_camera.look_at, self.server.initial_camera.position = target, position
        if self.placed is not None:
            for client in self.server.get_clients().values():
                client.camera.look_at, client.camera.position = target, position
        self.ssd_label.position = tuple(frame.to_metres(np.array([LABEL_OFFSET]))[0])
        for index, label in enumerate(self.compare_labels):
            label.position = tuple(frame.to_metres(np.add(LABEL_OFFSET, self._below(index))[None])[0])
        self.patch.point_size = PATCH_POINT_SIZE * frame.scale
        self.truth.point_size = TRUTH_POINT_SIZE * frame.scale
        self.arrow.shaft_radius, self.arrow.head_radius = ARROW_SHAFT * frame.scale, ARROW_HEAD * frame.scale
        self.arrow.head_length = ARROW_HEAD_LENGTH * frame.scale
        self.placed = frame

    def _build_gui(self) -> None:
        gui, session = self.server.gui, self.session
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.main_panel.dock_right()
        gui.add_markdown(f"**SSD** `{session.run_dir}` on `{session.data_path.name}`, lengths "
                         + ("in metres (the object's frame)" if session.units == METRIC else "normalised"))
        self.object_options = {f"{i}: {session.object_names[i]}": i for i in session.objects}
        self.object_dropdown = gui.add_dropdown("Object", tuple(self.object_options))
        self.object_dropdown.on_update(self._on_object)
        self.scene_dropdown = gui.add_dropdown("Scene", self._scene_options(self.state.object_id),
                                               initial_value=scene_option(self.state.reference, session.test_keys))
        self.scene_dropdown.on_update(self._on_scene)
        limits = session.force_range
        self.force_sliders = []
        for axis, name in enumerate(("fx", "fy", "fz")):
            low, high = float(limits.low[axis]), float(limits.high[axis])
            slider = gui.add_slider(f"{name} (N)", low, high, step=max((high - low) / 200, 1e-3),
                                    initial_value=float(limits.clip(self.state.force)[axis]),
                                    marks=((low, f"{low:.2f}"), (high, f"{high:.2f}")))
            slider.on_update(self._on_force)
            self.force_sliders.append(slider)
        gui.add_markdown(f"Training range: {self._range_text()} ({limits.source})")
        self.force_text = gui.add_markdown("")
        self.truth_checkbox = gui.add_checkbox("Ground-truth points", True)
        self.truth_checkbox.on_update(self._on_truth)
        self.timing_text = gui.add_markdown("")
        self.metrics_text = gui.add_markdown("")
        self.compare_texts, self.compare_bars = [], []
        for comparison in session.comparisons:
            self.compare_texts.append(gui.add_markdown(f"**{comparison.method}** `{comparison.run_dir}`"))
            self.compare_bars.append(gui.add_progress_bar(0.0))
        gui.add_markdown(f"Save PLY writes into `{self.save_dir.name}/` on the server.")
        self.ply_name = gui.add_text("PLY name", DEFAULT_PLY, hint=f"a bare .ply name, saved in {self.save_dir.name}/")
        self.overwrite_checkbox = gui.add_checkbox("Overwrite", False, hint="replace a file of that name")
        self.save_button = gui.add_button("Save PLY")
        self.save_button.on_click(self._on_save)
        self.status_text = gui.add_markdown("Click the mesh to press it there.")

    def _range_text(self) -> str:
        limits = self.session.force_range
        return ", ".join(f"{name} [{lo:.2f}, {hi:.2f}]" for name, lo, hi in zip(("fx", "fy", "fz"), limits.low,
                                                                                  limits.high)) + " N"

    def _scene_options(self, object_id: int) -> tuple[str, ...]:
        return tuple(scene_option(s, self.session.test_keys) for s in self.session.scenes_of(object_id))

    def _scene_state(self, object_id: int, scene: Scene) -> ViewState:
        if scene.is_nominal:
            patch = nominal_contact(self.session.model.extras["trivial_contacts"], object_id)
            return ViewState(object_id, patch.astype(np.float32), np.zeros(3, np.float32), scene, True)
        return ViewState(object_id, scene.contact, scene.force.astype(np.float32), scene, False)

    # --- handlers -----------------------------------------------------------------------------------

    def _refuse(self, refusal: Refused, restore: Callable[[], None]) -> None:
        """Shows why a page's value was refused and puts the controls back to the shown state."""
        self.status_text.content = f"Refused: {refusal}"
        self._sync(restore)

    def _on_object(self, _event) -> None:
        with self._lock:
            if self._syncing:
                return
            shown = next(k for k, v in self.object_options.items() if v == self.state.object_id)
            try:
                label = check_choice(self.object_dropdown.value, tuple(self.object_options), "object")
            except Refused as refusal:
                self._refuse(refusal, lambda: self._set_dropdown(self.object_dropdown, tuple(self.object_options),
                                                                 shown))
                return
            object_id = self.object_options[label]
            self._sync(lambda: setattr(self.scene_dropdown, "options", self._scene_options(object_id)))
            self._apply_scene(object_id, initial_scene(self.session.scenes_of(object_id)))

    def _on_scene(self, _event) -> None:
        with self._lock:
            if self._syncing:
                return
            options = self._scene_options(self.state.object_id)
            try:
                choice = check_choice(self.scene_dropdown.value, options, "scene")
            except Refused as refusal:
                shown = scene_option(self.state.reference, self.session.test_keys)
                self._refuse(refusal, lambda: self._set_dropdown(self.scene_dropdown, options, shown))
                return
            scene = self.session.scenes_of(self.state.object_id)[options.index(choice)]
            self._apply_scene(self.state.object_id, scene)

    def _apply_scene(self, object_id: int, scene: Scene) -> None:
        self.state = self._scene_state(object_id, scene)
        self._set_sliders(self.state.force)
        self._sync(lambda: setattr(self.scene_dropdown, "value", scene_option(scene, self.session.test_keys)))
        self._refresh(contact_changed=True)

    def _on_force(self, _event) -> None:
        with self._lock:
            if self._syncing:
                return
            self._sync(self._set_slider_bounds)  # a page may have sent other bounds
            limits = self.session.force_range
            try:
                force = check_force([slider.value for slider in self.force_sliders], limits.low, limits.high)
            except Refused as refusal:
                self._refuse(refusal, lambda: self._set_sliders(self.state.force))
                return
            self.state = dataclasses.replace(self.state, force=force)
            self._refresh()

    def _on_mesh_click(self, event) -> None:
        self.press_at(event.ray_origin, event.ray_direction)

    def press_at(self, ray_origin, ray_direction) -> np.ndarray | None:
        """Presses SSD's shown mesh where the ray (the page's frame) first meets it; returns that (3,)
        point in the page's frame. The ray is mapped into the normalised frame (a uniform scale and a
        shift: the direction is kept), where the patch is chosen."""
        with self._lock:
            try:
                ray_origin, ray_direction = check_ray(ray_origin, ray_direction)
            except Refused as refusal:
                self.status_text.content = f"Refused: {refusal}"
                return None
            mesh = to_mesh(self.vertices, self.renderer.template(self.state.object_id))
            hit = first_hit(mesh, self.frame.to_normalised(ray_origin[None])[0], ray_direction)
            if hit is None:
                self.status_text.content = "The click missed the mesh."
                return None
            samples, _ = trimesh.sample.sample_surface(mesh, CLICK_SAMPLES, seed=0)
            object_id = self.state.object_id
            contact = patch_at(samples, hit, self.session.patch_radius[object_id],
                               self.session.patch_size[object_id])
            self.state = dataclasses.replace(self.state, contact=contact, nominal_patch=False)
            hit = self.frame.to_metres(hit[None])[0]
            self.status_text.content = (f"Pressed at ({', '.join(f'{v:.4g}' for v in hit)}): "
                                        f"{len(contact)} contact points.")
            self._refresh(contact_changed=True)
            return hit

    def _on_truth(self, _event) -> None:
        with self._lock:
            self._show_truth(self.truth_checkbox.value and self.state.reference is not None)

    def _on_save(self, _event) -> None:
        self.save(self.ply_name.value, bool(self.overwrite_checkbox.value))

    def save(self, name: object, overwrite: bool) -> Path | None:
        """Writes SSD's shown mesh, in the page's units, as ``save_dir / name``; the path, or None when
        refused or failed (the panel says why)."""
        with self._lock:
            mesh = in_units(to_mesh(self.vertices, self.renderer.template(self.state.object_id)), self.frame)
            shown = f"{self.save_dir.name}/{name}"
            try:
                written = save_in_folder(lambda path: export_mesh(mesh, path), self.save_dir, name, overwrite)
            except Refused as refusal:
                self.status_text.content = f"Refused: {refusal}; nothing was written."
                return None
            except OSError as error:
                self.status_text.content = f"Could not write {quoted(shown)}: {error.strerror or error}"
                return None
            self.status_text.content = f"Saved {quoted(shown)} ({len(self.vertices)} vertices)."
            return written

    # --- rendering ----------------------------------------------------------------------------------

    def _sync(self, change: Callable[[], None]) -> None:
        """Applies a change to the viewer's own handles with their callbacks silenced."""
        syncing, self._syncing = self._syncing, True
        try:
            change()
        finally:
            self._syncing = syncing

    def _set_sliders(self, force: np.ndarray) -> None:
        clipped = self.session.force_range.clip(force)
        for slider, value in zip(self.force_sliders, clipped):
            self._sync(lambda s=slider, v=value: setattr(s, "value", float(v)))

    def _set_slider_bounds(self) -> None:
        """Puts the sliders' bounds back to the session's force range where they differ."""
        limits = self.session.force_range
        for slider, low, high in zip(self.force_sliders, limits.low, limits.high):
            if slider.min != float(low):
                slider.min = float(low)
            if slider.max != float(high):
                slider.max = float(high)

    @staticmethod
    def _set_dropdown(dropdown, options: tuple[str, ...], value: str) -> None:
        """Puts a dropdown's options and value back to the server's."""
        if tuple(dropdown.options) != options:
            dropdown.options = options
        dropdown.value = value

    def _arrow_points(self, state: ViewState) -> np.ndarray:
        """(1, 2, 3) in the page's units: the force's arrow, ending on the patch's centroid, ARROW_LENGTH
        (normalised) for the largest training force."""
        largest = max(float(np.linalg.norm(np.maximum(np.abs(self.session.force_range.low),
                                                      np.abs(self.session.force_range.high)))), 1e-6)
        end = state.contact.mean(axis=0)
        return self.shown(np.stack([end - ARROW_LENGTH * state.force / largest, end]), state.object_id)[None]

    def _show_template(self, object_id: int) -> None:
        """(Re)places SSD's mesh node with the object's template faces (objects may differ in them)."""
        self.shown_template = self.renderer.template(object_id)
        self.mesh = self.server.scene.add_mesh_simple("/ssd", self.shown(self.shown_template.vertices, object_id),
                                                      self.shown_template.faces, color=SSD_COLOUR, side="double")
        self.mesh.on_click(self._on_mesh_click)

    def _refresh(self, contact_changed: bool = False) -> None:
        """Renders SSD's shape of the state, pushes it, and hands the slow work to the background."""
        state = self.state
        start = time.perf_counter()
        vertices = self.renderer.vertices(state.object_id, state.contact, state.force)
        if not np.all(np.isfinite(vertices)):
            self.status_text.content = f"SSD gave non-finite vertices for force {format_force(state.force)}."
            return
        if self.renderer.template(state.object_id) is not self.shown_template:
            self._show_template(state.object_id)
        if self.frame != self.placed:
            self._place_layout()
        self.mesh.vertices = self.shown(vertices)
        self.vertices = vertices
        if contact_changed:
            self.patch.points = self.shown(state.contact)
            self._show_reference(state.reference)
        self.arrow.points = self._arrow_points(state)
        self.server.flush()  # send now, not at the end of the message window
        seconds = time.perf_counter() - start
        self.update_seconds.append(seconds)
        self.updates += 1
        self.timing_text.content = (f"Update {1e3 * seconds:.1f} ms (median of the last "
                                    f"{len(self.update_seconds)}: {1e3 * np.median(self.update_seconds):.1f} ms), "
                                    f"update #{self.updates}")
        outside = "" if self.session.force_range.contains(state.force) else " (outside the training range)"
        self.force_text.content = f"Force {format_force(state.force)}{outside}"
        self._background.submit((state, vertices))

    def _show_reference(self, scene: Scene | None) -> None:
        if scene is not None:
            self.truth.points = self.shown(evenly_spaced(scene.surface, TRUTH_POINTS_SHOWN))
        self._show_truth(self.truth_checkbox.value and scene is not None)

    def _show_truth(self, visible: bool) -> None:
        """Shows or hides the ground-truth points, SSD's mesh see-through while they show."""
        self.truth.visible = visible
        self.mesh.opacity = SEE_THROUGH if visible else None

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Blocks until the background work of the latest change is done; False on timeout."""
        return self._background.wait_idle(timeout)

    def stop(self, timeout: float = 10.0) -> None:
        """Ends the background thread (waiting up to ``timeout`` for running work), then the server."""
        self._background.close(timeout)
        self.server.stop()

    # --- background: Chamfer and comparisons ----------------------------------------------------------

    def _background_work(self, item: tuple[ViewState, np.ndarray]) -> None:
        state, vertices = item
        try:
            self._score_ssd(state, vertices)
            for index, comparison in enumerate(self.session.comparisons):
                if self._background.has_pending():
                    return
                self._show_comparison(index, comparison, state)
        except Exception as error:  # shown in the page: the server keeps serving
            self.status_text.content = f"Background work failed: {type(error).__name__}: {error}"

    def _score_ssd(self, state: ViewState, vertices: np.ndarray) -> None:
        if state.reference is None:
            self.chamfer["ssd"] = None
            self.metrics_text.content = "Chamfer x 1e3: no reference scene"
            return
        cd = scoring.chamfer_x1e3(to_mesh(vertices, self.renderer.template(state.object_id)), state.reference)
        self.chamfer["ssd"] = cd
        self.metrics_text.content = (f"Chamfer x 1e3 of SSD: **{cd:.4f}** against {reference_note(state)} "
                                     f"({scoring.EVAL_SURFACE_POINTS} points)")

    def _show_comparison(self, index: int, comparison: Comparison, state: ViewState) -> None:
        text, bar = self.compare_texts[index], self.compare_bars[index]
        title = f"**{comparison.method}** `{comparison.run_dir}`"
        text.content = f"{title}: rendering..."
        bar.value, bar.animated = 0.0, True
        start = time.perf_counter()
        contact = None if state.nominal_patch else state.contact
        shape = comparison.module.render(comparison.model, state.object_id, contact, state.force)
        seconds = time.perf_counter() - start
        bar.value, bar.animated = 100.0, False
        transform = self.session.transforms[state.object_id]
        name, offset = f"/compare_{index}", tuple(transform.scale * self._below(index))
        if index in self.compare_nodes:
            self.compare_nodes.pop(index).remove()
        if isinstance(shape, ReconstructionFailure):
            self.chamfer[comparison.method] = None
            text.content = f"{title}: no shape ({shape.reason})"
            return
        if isinstance(shape, SurfacePoints):
            node = self.server.scene.add_point_cloud(name, self.shown(shape.points, state.object_id), COMPARE_COLOUR,
                                                     point_size=COMPARE_POINT_SIZE * transform.scale,
                                                     precision="float32", position=offset)
        else:
            node = self.server.scene.add_mesh_simple(name, self.shown(shape.vertices, state.object_id), shape.faces,
                                                     color=COMPARE_COLOUR, side="double", position=offset)
        self.compare_nodes[index] = node
        cd = None if state.reference is None else scoring.chamfer_x1e3(shape, state.reference)
        self.chamfer[comparison.method] = cd
        score = "" if cd is None else f", Chamfer x 1e3 **{cd:.4f}**"
        text.content = f"{title}: {seconds:.2f} s{score}"


def serve(session: Session, host: str, port: int, save_dir: Path) -> Viewer:
    """A viser server on ``host``:``port`` (0: any free port) showing ``session``, saving PLY files into
    ``save_dir`` (created on the first save)."""
    return Viewer(session, viser.ViserServer(host=host, port=port, verbose=False), save_dir)
