"""Quasi-static linear elasticity on quadratic (P2) tetrahedra with scikit-fem.

An ``ElasticBody`` is one solid, clamped on a region, whose stiffness is
assembled and factorised once (sparse LU of the free-free block) and then
solves any number of load cases. Loads are tractions over sets of boundary
facets: a uniform traction ``force / area`` over a patch, which integrates to
exactly ``force`` because the P2 basis is a partition of unity. Quadratic
elements are used because linear tetrahedra lock in bending of thin plates.

The body's boundary is also a triangle mesh for geometry: every boundary
facet of the tetrahedra is split into four triangles at its P2 edge-midpoint
nodes, so the deformed surface follows the quadratic displacement field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import scipy.sparse.linalg
from skfem import (
    Basis,
    BilinearForm,
    ElementTetP2,
    ElementVector,
    FacetBasis,
    Functional,
    LinearForm,
    MeshTet,
    asm,
)
from skfem.helpers import ddot, div, sym_grad
from skfem.models.elasticity import lame_parameters

from ssd_jax.sim.geometry import TetMesh

# P2 gradients are linear on straight-sided tetrahedra: degree-2 quadrature integrates the
# stiffness exactly (scikit-fem's default, degree 4, gives the same matrix at 2.5x the cost).
STIFFNESS_QUADRATURE_ORDER = 2


def isotropic_elasticity(lam: float, mu: float) -> BilinearForm:
    """The bilinear form lam div(u) div(v) + 2 mu eps(u) : eps(v) of isotropic linear elasticity."""

    @BilinearForm
    def form(u, v, w):
        return lam * div(u) * div(v) + 2.0 * mu * ddot(sym_grad(u), sym_grad(v))

    return form


@dataclasses.dataclass(frozen=True)
class SurfaceMesh:
    """The body's boundary as a closed, outward-oriented triangle mesh.

    Fields:
      rest_vertices: (Vs, 3) float64, undeformed positions (boundary vertices, then edge midpoints).
      faces: (Fs, 3) int64 into rest_vertices, counter-clockwise seen from outside.
      vertex_dofs: (Vs, 3) int64, the displacement DOFs (x, y, z) of each surface vertex.
      parent_facet: (Fs,) int64, the mesh facet each triangle subdivides.
    """

    rest_vertices: np.ndarray
    faces: np.ndarray
    vertex_dofs: np.ndarray
    parent_facet: np.ndarray

    def deformed_vertices(self, displacement: np.ndarray) -> np.ndarray:
        """(Vs, 3) vertex positions under a displacement DOF vector (N,)."""
        return self.rest_vertices + displacement[self.vertex_dofs]


class ElasticBody:
    """A clamped linear-elastic solid on P2 tetrahedra, factorised once.

    Args:
      mesh: the solid's tetrahedra.
      youngs_modulus: E in pascals.
      poisson_ratio: nu.
      is_clamped: maps points (3, n) to a bool (n,) mask; every DOF located
        where it is True is held at zero displacement.
    """

    def __init__(
        self,
        mesh: TetMesh,
        youngs_modulus: float,
        poisson_ratio: float,
        is_clamped: Callable[[np.ndarray], np.ndarray],
    ):
        self.tet_mesh = mesh
        self.youngs_modulus = float(youngs_modulus)
        self.poisson_ratio = float(poisson_ratio)
        self.mesh = MeshTet(
            np.ascontiguousarray(mesh.vertices.T), np.ascontiguousarray(mesh.tets.T)
        )
        self.element = ElementVector(ElementTetP2())
        self.basis = Basis(self.mesh, self.element, intorder=STIFFNESS_QUADRATURE_ORDER)
        self.stiffness = asm(
            isotropic_elasticity(*lame_parameters(self.youngs_modulus, self.poisson_ratio)),
            self.basis,
        ).tocsr()
        clamped = np.asarray(is_clamped(self.basis.doflocs), dtype=bool)
        if not clamped.any():
            raise ValueError("ElasticBody: the clamp holds no DOF; the body would float")
        self.fixed_dofs = np.flatnonzero(clamped)
        self.free_dofs = np.flatnonzero(~clamped)
        free_block = self.stiffness[self.free_dofs][:, self.free_dofs].tocsc()
        self._factor = scipy.sparse.linalg.splu(free_block, permc_spec="MMD_AT_PLUS_A")
        self.dof_component = self._dof_components()

    @property
    def num_dofs(self) -> int:
        return int(self.basis.N)

    def _dof_components(self) -> np.ndarray:
        """(N,) int: which displacement component (0 = x, 1 = y, 2 = z) each DOF is."""
        component = np.full(self.num_dofs, -1, dtype=np.int64)
        for axis in range(3):
            component[self.basis.nodal_dofs[axis]] = axis
            component[self.basis.edge_dofs[axis]] = axis
        if np.any(component < 0):
            raise RuntimeError("ElasticBody: P2 DOFs other than vertex and edge DOFs")
        return component

    def boundary_facets(self) -> np.ndarray:
        """(B,) indices of the mesh's boundary facets."""
        return self.mesh.boundary_facets()

    def facet_centroids(self, facets: np.ndarray) -> np.ndarray:
        """(len(facets), 3) centroids of mesh facets."""
        return self.mesh.p[:, self.mesh.facets[:, facets]].mean(axis=1).T

    def facet_area(self, facets: np.ndarray) -> float:
        """Total area of a set of boundary facets, m^2."""
        facet_basis = FacetBasis(self.mesh, self.element, facets=facets)
        return float(asm(Functional(lambda w: 1.0 + 0.0 * w.x[0]), facet_basis))

    def traction_load(self, facets: np.ndarray, force: np.ndarray) -> np.ndarray:
        """(N,) load vector of a uniform traction on ``facets`` with resultant ``force`` (3,), N."""
        facets = np.asarray(facets, dtype=np.int64)
        if facets.size == 0:
            raise ValueError("traction_load: empty facet set")
        traction = np.asarray(force, dtype=np.float64) / self.facet_area(facets)
        facet_basis = FacetBasis(self.mesh, self.element, facets=facets)

        @LinearForm
        def uniform_traction(v, w):
            return sum(traction[axis] * v[axis] for axis in range(3))

        return asm(uniform_traction, facet_basis)

    def solve(self, loads: np.ndarray) -> np.ndarray:
        """Displacements (N,) or (N, k) for load vectors (N,) or (N, k); zero on the clamp."""
        loads = np.asarray(loads, dtype=np.float64)
        displacement = np.zeros_like(loads)
        displacement[self.free_dofs] = self._factor.solve(
            np.ascontiguousarray(loads[self.free_dofs])
        )
        return displacement

    def support_reaction(self, displacement: np.ndarray, load: np.ndarray) -> np.ndarray:
        """(3,) resultant force the clamp exerts on the body: sum over fixed DOFs of K u - f."""
        residual = self.stiffness @ displacement - load
        fixed = self.fixed_dofs
        return np.bincount(self.dof_component[fixed], weights=residual[fixed], minlength=3)

    def displacement_at_vertices(self, displacement: np.ndarray) -> np.ndarray:
        """(V, 3) displacement of every mesh vertex."""
        return displacement[self.basis.nodal_dofs.T]

    def surface(self) -> SurfaceMesh:
        """The boundary as outward triangles, each facet split in four at its edge midpoints."""
        mesh = self.mesh
        facets = self.boundary_facets()
        tri = mesh.facets[:, facets].T.copy()  # (B, 3)
        points = mesh.p.T
        owner = mesh.f2t[0, facets]
        opposite = self._opposite_vertices(owner, tri)
        normal = np.cross(
            points[tri[:, 1]] - points[tri[:, 0]], points[tri[:, 2]] - points[tri[:, 0]]
        )
        inward = np.einsum("ij,ij->i", normal, points[opposite] - points[tri[:, 0]]) > 0
        tri[inward] = tri[inward][:, [0, 2, 1]]
        vertex_ids = np.unique(tri)
        pairs = np.stack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]], axis=1)  # (B, 3, 2)
        edge_ids = self._edge_index(pairs.reshape(-1, 2)).reshape(-1, 3)
        unique_edges = np.unique(edge_ids)
        vertex_slot = np.full(mesh.nvertices, -1, dtype=np.int64)
        vertex_slot[vertex_ids] = np.arange(len(vertex_ids))
        edge_slot = np.full(mesh.nedges, -1, dtype=np.int64)
        edge_slot[unique_edges] = len(vertex_ids) + np.arange(len(unique_edges))
        a, b, c = (vertex_slot[tri[:, i]] for i in range(3))
        ab, bc, ca = (edge_slot[edge_ids[:, i]] for i in range(3))
        faces = np.concatenate(
            [np.stack(f, axis=1) for f in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
        parent = np.tile(facets, 4)
        rest = np.concatenate(
            [points[vertex_ids], points[mesh.edges[:, unique_edges]].mean(axis=0)]
        )
        dofs = np.concatenate(
            [self.basis.nodal_dofs[:, vertex_ids].T, self.basis.edge_dofs[:, unique_edges].T]
        )
        return SurfaceMesh(
            rest, faces.astype(np.int64), dofs.astype(np.int64), parent.astype(np.int64)
        )

    def _opposite_vertices(self, tets: np.ndarray, tri: np.ndarray) -> np.ndarray:
        """(B,) the vertex of each tetrahedron that is not on its facet."""
        corners = self.mesh.t[:, tets].T  # (B, 4)
        on_facet = (corners[:, :, None] == tri[:, None, :]).any(axis=2)
        return corners[~on_facet]

    def _edge_index(self, pairs: np.ndarray) -> np.ndarray:
        """Mesh edge index of each vertex pair (n, 2)."""
        n = np.int64(self.mesh.nvertices)
        edge_keys = np.sort(self.mesh.edges, axis=0)
        keys = edge_keys[0] * n + edge_keys[1]
        order = np.argsort(keys)
        lo, hi = np.sort(pairs, axis=1).T
        position = np.searchsorted(keys[order], lo * n + hi)
        found = order[np.clip(position, 0, len(order) - 1)]
        if np.any(keys[found] != lo * n + hi):
            raise RuntimeError("ElasticBody: a boundary edge is missing from the mesh's edges")
        return found
