"""What the viewer's server accepts from a browser: checked names, forces, frames, rays, choices; the one way it writes.

A page can send any value for any of its controls (viser casts a slider's
value to ``float``, so ``"nan"`` and ``1e309`` arrive as numbers, and a page
may also rewrite a slider's bounds or a dropdown's options). Every check here
is therefore made against what the server holds (the session's force range,
its own option lists), never against the GUI's state, and raises ``Refused``
with one line that the GUI shows.

Save PLY writes only into the save folder fixed on the command line, under a
bare file name (``check_save_name``), never over an existing file unless
overwrite is asked, and never through a symbolic link:

    name = check_save_name("bent.ply")                          # "bent.ply"
    force = check_force([0.1, -2.0, 0.3], low, high)            # (3,) float32
    frame = check_frame(3, len(sequence))                       # 3
    path = save_in_folder(write, Path("views"), name, overwrite=False)
"""

from __future__ import annotations

import errno
import math
import os
import shutil
import tempfile
import unicodedata
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

PLY_SUFFIX = ".ply"
MAX_NAME_BYTES = 255  # a file name's limit on common file systems
FORCE_NAMES = ("fx", "fy", "fz")
FORCE_TOLERANCE = 1e-6  # relative to a slider's span: a step's rounding past its end is still accepted
MAX_RAY_COORDINATE = 1e6  # the page's units (normalised, or metres); the shapes lie within a few of the origin
QUOTED_CHARACTERS = 60  # most characters of a refused value quoted back in a message


class Refused(ValueError):
    """A value from the page that the server does not accept; the message is one line."""


def quoted(value: object) -> str:
    """``value`` as a short, inert piece of a markdown message: its repr, cut, without backticks, in code."""
    text = repr(value).replace("`", "'")
    if len(text) > QUOTED_CHARACTERS:
        text = text[: QUOTED_CHARACTERS - 3] + "..."
    return f"`{text}`"


def check_save_name(name: str) -> str:
    """``name`` if it is a bare ``.ply`` file name; ``Refused`` naming the rule it breaks otherwise.

    Refused: empty names, absolute paths, ``..`` and any other folder
    separator (``/`` or ``\\``), ``.`` and hidden names, control characters,
    names over MAX_NAME_BYTES bytes (UTF-8), and names not ending in ``.ply``.
    """
    if not isinstance(name, str) or not name.strip():
        raise Refused("the PLY name is empty; give a file name such as ssd_view.ply")
    shown = quoted(name)
    parts = name.replace("\\", "/").split("/")
    if name.startswith(("/", "\\")) or os.path.isabs(name):
        raise Refused(f"{shown} is an absolute path; give a bare file name, saved in the save folder")
    if ".." in parts:
        raise Refused(f"{shown} would leave the save folder ('..'); give a bare file name")
    if len(parts) > 1:
        raise Refused(f"{shown} names a folder ('/' or '\\'); give a bare file name, saved in the save folder")
    if name.startswith("."):
        raise Refused(f"{shown} starts with '.' (a hidden name); give a file name that does not")
    if any(unicodedata.category(c).startswith("C") for c in name):
        raise Refused(f"{shown} holds control characters; give a plain file name")
    if len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        raise Refused(f"{shown} is longer than {MAX_NAME_BYTES} bytes; give a shorter file name")
    if not name.lower().endswith(PLY_SUFFIX) or len(name) == len(PLY_SUFFIX):
        raise Refused(f"{shown} does not end in {PLY_SUFFIX}; give a name such as ssd_view.ply")
    return name


def check_force(values: Sequence[object], low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The sliders' ``values`` (3 numbers) as a force (3,) float32, if each is finite and within its
    slider's range [``low``, ``high``] (3,) (a step's rounding past an end is clipped back).

    ``Refused`` names the first component that is not a real number, not
    finite or out of range, with the range.
    """
    if len(values) != len(FORCE_NAMES):
        raise Refused(f"the force has {len(values)} components, not {len(FORCE_NAMES)}")
    force = np.zeros(len(FORCE_NAMES), np.float64)
    for axis, (name, value) in enumerate(zip(FORCE_NAMES, values)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise Refused(f"{name} = {quoted(value)} is not a number")
        value = float(value)
        if not math.isfinite(value):
            raise Refused(f"{name} = {value} N is not a finite number")
        lo, hi = float(low[axis]), float(high[axis])
        slack = FORCE_TOLERANCE * max(hi - lo, 1.0)
        if not lo - slack <= value <= hi + slack:
            raise Refused(f"{name} = {value:.6g} N is outside its slider's range [{lo:.2f}, {hi:.2f}] N")
        force[axis] = min(max(value, lo), hi)
    return force.astype(np.float32)


def check_ray(origin: Sequence[object], direction: Sequence[object]) -> tuple[np.ndarray, np.ndarray]:
    """A click's ray as (3,) float64 ``origin`` and unit ``direction``, if both are 3 finite numbers
    within MAX_RAY_COORDINATE and the direction is not zero; ``Refused`` otherwise."""
    checked = []
    for label, vector in (("origin", origin), ("direction", direction)):
        try:
            array = np.asarray(vector, np.float64).reshape(3)
        except (TypeError, ValueError):
            raise Refused(f"the click's ray {label} {quoted(vector)} is not 3 numbers") from None
        if not np.all(np.isfinite(array)) or np.abs(array).max() > MAX_RAY_COORDINATE:
            raise Refused(f"the click's ray {label} {quoted(tuple(array.tolist()))} is not finite "
                          f"or beyond {MAX_RAY_COORDINATE:g}")
        checked.append(array)
    length = float(np.linalg.norm(checked[1]))
    if length == 0.0:
        raise Refused("the click's ray has no direction")
    return checked[0], checked[1] / length


def check_frame(value: object, count: int) -> int:
    """The frame slider's ``value`` as a frame number, if it is a whole number in [0, ``count`` - 1];
    ``Refused`` naming the value and the frames otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise Refused(f"frame {quoted(value)} is not a number")
    if not math.isfinite(value) or value != int(value):
        raise Refused(f"frame {value!r} is not a whole number")
    if not 0 <= value < count:
        raise Refused(f"frame {int(value)} is outside the sequence's frames 0-{count - 1}")
    return int(value)


def check_choice(value: object, options: Sequence[str], label: str) -> str:
    """``value`` if it is one of the server's ``options``; ``Refused`` naming ``label`` otherwise."""
    if not isinstance(value, str) or value not in options:
        raise Refused(f"{label} {quoted(value)} is not one of its {len(options)} options")
    return value


def save_folder_refusal(folder: Path) -> str | None:
    """Why ``folder`` cannot be the save folder (it, or its nearest existing parent, is not a directory),
    or None. Nothing is created."""
    if folder.exists() and not folder.is_dir():
        return f"--save-dir {folder}: not a directory"
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        return f"--save-dir {folder}: {existing} is not a directory"
    return None


def save_in_folder(write: Callable[[Path], object], folder: Path, name: str, overwrite: bool) -> Path:
    """Has ``write(path)`` write a file, then places it as ``folder / name``; returns that path.

    ``name`` is checked (``check_save_name``). The file is written in a
    private folder inside ``folder`` (created if missing), then linked into
    place: without ``overwrite`` an existing entry of that name is never
    replaced (the link fails atomically), with it only a regular file is (a
    symbolic link or folder of that name is refused either way). ``Refused``
    when it exists; OSError when writing fails. Nothing else in ``folder``
    changes.
    """
    name = check_save_name(name)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / name
    existing = target.is_symlink() or target.exists()
    if existing and not overwrite:
        raise _already_there(name)
    if existing and (target.is_symlink() or not target.is_file()):
        raise Refused(f"{quoted(name)} in the save folder is not a regular file; it is left as it is")
    private = Path(tempfile.mkdtemp(prefix=".saving-", dir=folder))
    try:
        written = private / name
        write(written)
        if overwrite:
            os.replace(written, target)  # replaces the entry itself, never a link's target
        else:
            try:
                os.link(written, target)
            except FileExistsError:
                raise _already_there(name) from None
            except OSError as error:
                if error.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV):
                    raise
                _create_exclusively(written, target)  # a file system without hard links
    finally:
        shutil.rmtree(private, ignore_errors=True)
    return target


def _already_there(name: str) -> Refused:
    """The refusal of a name already taken in the save folder."""
    return Refused(f"{quoted(name)} already exists in the save folder; tick Overwrite to replace it")


def _create_exclusively(source: Path, target: Path) -> None:
    """Copies ``source`` to a new ``target``; ``Refused`` if ``target`` exists (never follows a link)."""
    try:
        handle = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
    except FileExistsError:
        raise _already_there(target.name) from None
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(source.read_bytes())
    except BaseException:
        target.unlink(missing_ok=True)
        raise
