"""Utensil solids in metres and their structured tetrahedral meshes.

Frame: the long axis of every utensil is z (the handle's grasped end at z = 0,
the blade's tip at the largest z), the blade's thickness direction is y, the
width is x. Every solid is mirror-symmetric about the plane x = 0 and has no
through-holes.

A utensil is a planform (its outline in the x-z plane) extruded through a
thickness in y that varies along z, around a mid-surface y = c(x, z) that is
zero for flat utensils and dips for a curved spoon bowl. The planform is the
image of the parameter square (s, t) in [-1, 1] x [0, 1]:

    x = w(z_lin) * phi(s),  z = z_lin + g(t) * D * sqrt(1 - phi(s)^2),  z_lin = t * L

with w the outline's half-width, L the length of the straight part, D the
depth of the rounded (semi-elliptic) tip cap and g a ramp from 0 at the
blade's start to 1 at t = 1, so the line t = 1 is exactly the ellipse of
half-axes (w(L), D). A grid of (2 n_half) x n_length x n_thick hexahedra in
(s, t, layer) is split into six tetrahedra each (Kuhn split, mirrored in the
cells with x < 0 so the mesh itself is mirror-symmetric and conforming).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

# Blend of a uniform and a sine spacing across the width: finer cells near the outline.
SINE_SPACING_WEIGHT = 0.5


@dataclasses.dataclass(frozen=True)
class Utensil:
    """One utensil's solid, all lengths in metres.

    Fields:
      name: short identifier, e.g. 'turner'.
      outline: ((z, half_width), ...) control points of the planform's half-width
        along the straight part, z increasing from 0 to its end L; piecewise linear.
      thickness: ((z, thickness), ...) control points of the y-thickness along z.
      tip_depth: D, depth (along z) of the semi-elliptic cap beyond z = L.
      blade_start: z where the blade begins (the tip cap's ramp starts here).
      grip_length: the handle's grasped region z < grip_length is held fixed.
      bowl_depth: depth of a curved bowl (mid-surface dips to y = -bowl_depth); 0 = flat.
      bowl_centre_z, bowl_half_width, bowl_half_length: the bowl's elliptic footprint.
      poisson_ratio: the material's Poisson ratio.
    """

    name: str
    outline: tuple[tuple[float, float], ...]
    thickness: tuple[tuple[float, float], ...]
    tip_depth: float
    blade_start: float
    grip_length: float
    bowl_depth: float = 0.0
    bowl_centre_z: float = 0.0
    bowl_half_width: float = 1.0
    bowl_half_length: float = 1.0
    poisson_ratio: float = 0.35

    @property
    def straight_length(self) -> float:
        """L: z at the end of the outline's control points (start of the tip cap)."""
        return float(self.outline[-1][0])

    @property
    def length(self) -> float:
        """Overall length along z, tip cap included."""
        return self.straight_length + self.tip_depth

    def half_width(self, z: np.ndarray) -> np.ndarray:
        """Half-width of the straight part's outline at z, (n,) -> (n,)."""
        zs, ws = np.asarray(self.outline, dtype=np.float64).T
        return np.interp(z, zs, ws)

    def thickness_at(self, z: np.ndarray) -> np.ndarray:
        """Thickness in y at z, (n,) -> (n,)."""
        zs, hs = np.asarray(self.thickness, dtype=np.float64).T
        return np.interp(z, zs, hs)

    def mid_surface(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """y of the mid-surface: -depth (1 - rho^2)^2 inside the bowl's ellipse, 0 outside."""
        if self.bowl_depth == 0.0:
            return np.zeros_like(x)
        rho_sq = (x / self.bowl_half_width) ** 2 + (
            (z - self.bowl_centre_z) / self.bowl_half_length
        ) ** 2
        return -self.bowl_depth * np.clip(1.0 - rho_sq, 0.0, None) ** 2

    def planform(self, s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, z) of planform parameters s in [-1, 1], t in [0, 1]; arrays of one shape."""
        s = np.asarray(s, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        phi = (1.0 - SINE_SPACING_WEIGHT) * s + SINE_SPACING_WEIGHT * np.sin(0.5 * np.pi * s)
        z_lin = t * self.straight_length
        ramp_start = self.blade_start / self.straight_length
        ramp = np.clip((t - ramp_start) / (1.0 - ramp_start), 0.0, 1.0) ** 2
        x = self.half_width(z_lin) * phi
        z = z_lin + ramp * self.tip_depth * np.sqrt(np.clip(1.0 - phi**2, 0.0, None))
        return x, z

    def blade_t_range(self) -> tuple[float, float]:
        """The planform parameter t spanned by the blade: (blade_start / L, 1)."""
        return self.blade_start / self.straight_length, 1.0


@dataclasses.dataclass(frozen=True)
class TetMesh:
    """A tetrahedral mesh with the structure it was built from.

    Fields:
      vertices: (V, 3) float64, metres.
      tets: (T, 4) int64, positively oriented.
      layer: (V,) int64, 0 on the bottom face (smallest y), num_layers on the top face.
      num_layers: element layers through the thickness.
    """

    vertices: np.ndarray
    tets: np.ndarray
    layer: np.ndarray
    num_layers: int


def _kuhn_cell_offsets(mirrored: bool) -> np.ndarray:
    """(6, 4, 3) corner offsets (di, dj, dk) of the six Kuhn tetrahedra of a unit cell.

    Each tetrahedron walks from corner (0,0,0) to (1,1,1) along the axes in one
    order; ``mirrored`` reflects the first axis (di -> 1 - di).
    """
    tets = []
    for order in itertools.permutations(range(3)):
        corner = np.zeros(3, dtype=np.int64)
        path = [corner.copy()]
        for axis in order:
            corner[axis] = 1
            path.append(corner.copy())
        tets.append(path)
    offsets = np.array(tets, dtype=np.int64)
    if mirrored:
        offsets[..., 0] = 1 - offsets[..., 0]
    return offsets


def structured_tet_mesh(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedra of a structured grid of hexahedra, mirror-symmetric in its first axis.

    Args:
      positions: (ni+1, nj+1, nk+1, 3) float64 vertex positions, ni even; the
        cells with index i < ni/2 use the mirrored Kuhn split.

    Returns:
      vertices (V, 3) float64 and tets (T, 4) int64 with positive volume.

    Raises:
      ValueError: a degenerate (zero-volume) or folded (inverted) cell.
    """
    ni, nj, nk = (n - 1 for n in positions.shape[:3])
    if ni % 2:
        raise ValueError(f"structured_tet_mesh: need an even number of cells across, got {ni}")
    index = np.arange((ni + 1) * (nj + 1) * (nk + 1)).reshape(ni + 1, nj + 1, nk + 1)
    ci, cj, ck = np.meshgrid(np.arange(ni), np.arange(nj), np.arange(nk), indexing="ij")
    vertices = positions.reshape(-1, 3)
    scale = np.ptp(vertices, axis=0).max() ** 3
    oriented = []
    for mirrored, in_half in ((True, ci < ni // 2), (False, ci >= ni // 2)):
        base = np.stack([ci[in_half], cj[in_half], ck[in_half]], axis=-1)  # (cells, 3)
        corners = base[:, None, None, :] + _kuhn_cell_offsets(mirrored)[None]  # (cells, 6, 4, 3)
        block = index[corners[..., 0], corners[..., 1], corners[..., 2]]  # (cells, 6, 4)
        for kind in range(block.shape[1]):  # one Kuhn tetrahedron kind: one orientation
            tets_of_kind = block[:, kind]
            volume = _signed_volumes(vertices, tets_of_kind)
            if np.any(np.abs(volume) <= 1e-12 * scale):
                raise ValueError("structured_tet_mesh: degenerate tetrahedra (zero volume)")
            if np.any(volume > 0) and np.any(volume < 0):
                raise ValueError("structured_tet_mesh: folded grid (inverted tetrahedra)")
            oriented.append(tets_of_kind if volume[0] > 0 else tets_of_kind[:, [0, 1, 3, 2]])
    tets = np.concatenate(oriented)
    return vertices, tets


def _signed_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T,) six times the signed volume of each tetrahedron."""
    a, b, c, d = (vertices[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)


def utensil_mesh(utensil: Utensil, n_half_width: int, n_length: int, n_thick: int) -> TetMesh:
    """The utensil's solid: 2 n_half_width x n_length x n_thick hexahedra, six tets each."""
    s = np.linspace(-1.0, 1.0, 2 * n_half_width + 1)
    t = np.linspace(0.0, 1.0, n_length + 1)
    fraction = np.linspace(-0.5, 0.5, n_thick + 1)
    ss, tt = np.meshgrid(s, t, indexing="ij")
    x, z = utensil.planform(ss, tt)
    y_mid = utensil.mid_surface(x, z)
    thickness = utensil.thickness_at(tt * utensil.straight_length)
    y = y_mid[..., None] + thickness[..., None] * fraction
    shape = y.shape
    positions = np.stack(
        [np.broadcast_to(x[..., None], shape), y, np.broadcast_to(z[..., None], shape)], axis=-1
    )
    vertices, tets = structured_tet_mesh(positions)
    layer = np.broadcast_to(np.arange(n_thick + 1), shape).reshape(-1).astype(np.int64)
    return TetMesh(vertices, tets, layer, n_thick)


def box_mesh(size: tuple[float, float, float], cells: tuple[int, int, int]) -> TetMesh:
    """A box [-a/2, a/2] x [-b/2, b/2] x [0, c] of (nx, ny, nz) cells, for tests; layers along y."""
    (a, b, c), (nx, ny, nz) = size, cells
    xs = np.linspace(-a / 2, a / 2, nx + 1)
    ys = np.linspace(-b / 2, b / 2, ny + 1)
    zs = np.linspace(0.0, c, nz + 1)
    grid = np.stack(np.meshgrid(xs, zs, ys, indexing="ij"), axis=-1)  # (i, j=z, k=y)
    positions = grid[..., [0, 2, 1]]
    vertices, tets = structured_tet_mesh(positions)
    layer = np.broadcast_to(np.arange(ny + 1), positions.shape[:3]).reshape(-1).astype(np.int64)
    return TetMesh(vertices, tets, layer, ny)


def _ellipse_outline(
    neck: tuple[tuple[float, float], ...], centre_z: float, half_width: float, half_length: float
) -> tuple[tuple[float, float], ...]:
    """Outline points: the neck's polyline, then max(neck, bowl ellipse) up to its centre."""
    neck_z, neck_w = np.asarray(neck, dtype=np.float64).T
    z = np.concatenate(
        [neck_z[neck_z < centre_z - half_length], np.linspace(centre_z - half_length, centre_z, 13)]
    )
    ellipse = half_width * np.sqrt(np.clip(1.0 - ((z - centre_z) / half_length) ** 2, 0.0, None))
    width = np.maximum(np.interp(z, neck_z, neck_w), ellipse)
    return tuple((float(a), float(b)) for a, b in zip(z, width))


def utensils() -> tuple[Utensil, ...]:
    """The six utensils of the dataset: three spatulas and three spoons."""
    return (
        Utensil(
            name="turner",
            outline=((0.0, 0.011), (0.12, 0.010), (0.15, 0.030), (0.24, 0.038)),
            thickness=((0.0, 0.007), (0.12, 0.006), (0.15, 0.0024), (0.252, 0.0024)),
            tip_depth=0.012,
            blade_start=0.15,
            grip_length=0.07,
        ),
        Utensil(
            name="palette_knife",
            outline=((0.0, 0.010), (0.11, 0.009), (0.125, 0.014), (0.235, 0.015)),
            thickness=((0.0, 0.008), (0.11, 0.008), (0.125, 0.0016), (0.25, 0.0016)),
            tip_depth=0.015,
            blade_start=0.125,
            grip_length=0.07,
        ),
        Utensil(
            name="tapered_spatula",
            outline=((0.0, 0.012), (0.11, 0.011), (0.14, 0.029), (0.235, 0.017)),
            thickness=((0.0, 0.006), (0.11, 0.006), (0.14, 0.0032), (0.243, 0.0018)),
            tip_depth=0.008,
            blade_start=0.14,
            grip_length=0.07,
        ),
        Utensil(
            name="deep_spoon",
            outline=_ellipse_outline(
                ((0.0, 0.008), (0.12, 0.007), (0.155, 0.005), (0.2, 0.005)), 0.195, 0.022, 0.036
            ),
            thickness=((0.0, 0.005), (0.12, 0.005), (0.155, 0.0022), (0.231, 0.0022)),
            tip_depth=0.036,
            blade_start=0.159,
            grip_length=0.07,
            bowl_depth=0.011,
            bowl_centre_z=0.195,
            bowl_half_width=0.0225,
            bowl_half_length=0.037,
        ),
        Utensil(
            name="round_spoon",
            outline=_ellipse_outline(
                ((0.0, 0.010), (0.11, 0.008), (0.15, 0.006), (0.2, 0.006)), 0.18, 0.026, 0.028
            ),
            thickness=((0.0, 0.0045), (0.11, 0.0045), (0.15, 0.0026), (0.208, 0.0026)),
            tip_depth=0.028,
            blade_start=0.152,
            grip_length=0.07,
            bowl_depth=0.005,
            bowl_centre_z=0.18,
            bowl_half_width=0.0265,
            bowl_half_length=0.0285,
        ),
        Utensil(
            name="flat_paddle",
            outline=_ellipse_outline(
                ((0.0, 0.013), (0.13, 0.011), (0.16, 0.012), (0.25, 0.012)), 0.215, 0.030, 0.05
            ),
            thickness=((0.0, 0.009), (0.13, 0.008), (0.165, 0.0035), (0.265, 0.0030)),
            tip_depth=0.05,
            blade_start=0.165,
            grip_length=0.08,
        ),
    )
