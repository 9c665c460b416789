"""Ground-truth fidelity: how close a mesh lies to a structure's true surface.

Distances are point-to-surface (open3d ``RaycastingScene``), never vertex-to-vertex,
in world millimetres, and area-weighted, so a mesh's vertex density does not bias
them. The symmetric distance pools two directions with equal weight:

* truth -> mesh: every true vertex (weight: its share of the true surface area) to
  the mesh surface;
* mesh -> truth: the centroid of every mesh face (weight: the face area) to the
  true surface.

A truth region (the per-vertex ``region`` of a true surface, see
:mod:`spineflow.testing.phantom`: 1 endplate, 2 sharp rims and ridges) restricts the first
direction to the true vertices in the region and the second to the mesh points whose
nearest true point lies in the region (the region of the true vertex nearest to that
point on its triangle). ``mean`` is the average of the two directional means, ``p95``
the 95th percentile of the pooled distances, each direction weighing half.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ..geometry import measures as geometry
from ..geometry.distance import SurfaceIndex, nearest_surface_vertex, surface_distance
from ..io.ply import SurfaceMesh

REGIONS = {"wall": 0, "endplate": 1, "rim": 2}


def face_areas(mesh: SurfaceMesh) -> np.ndarray:
    """(m,) triangle areas in mm^2."""
    return geometry.face_areas(mesh.vertices, mesh.faces)


def vertex_areas(mesh: SurfaceMesh) -> np.ndarray:
    """(n,) a third of the area of the faces around each vertex, mm^2."""
    shares = np.repeat(face_areas(mesh) / 3.0, 3)
    return np.bincount(mesh.faces.ravel(), weights=shares, minlength=len(mesh.vertices))


def mesh_volume(mesh: SurfaceMesh) -> float:
    """Signed enclosed volume in mm^3 (positive for a closed mesh with outward faces)."""
    return geometry.signed_volume(mesh.vertices, mesh.faces)


def weighted_percentile(values: np.ndarray, weights: np.ndarray, percent: float) -> float:
    """The ``percent`` percentile of ``values`` under non-negative ``weights``
    (the smallest value whose cumulative weight reaches ``percent`` % of the total)."""
    values = np.asarray(values, dtype=np.float64)
    weights = np.asarray(weights, dtype=np.float64)
    if len(values) == 0 or weights.sum() <= 0:
        return float("nan")
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    index = np.searchsorted(cumulative, percent / 100.0 * cumulative[-1])
    return float(values[order][min(index, len(values) - 1)])


@dataclass
class Distances:
    """Both directions of a mesh-to-truth comparison, for one region or all of it."""

    truth_to_mesh: np.ndarray
    truth_weights: np.ndarray
    mesh_to_truth: np.ndarray
    mesh_weights: np.ndarray

    def mean(self) -> float:
        """Average of the two area-weighted directional means (mm)."""
        means = [
            np.average(d, weights=w)
            for d, w in ((self.truth_to_mesh, self.truth_weights), (self.mesh_to_truth, self.mesh_weights))
            if len(d) and w.sum() > 0
        ]
        return float(np.mean(means)) if means else float("nan")

    def percentile(self, percent: float = 95.0) -> float:
        """Percentile of the pooled distances, each direction weighing half (mm)."""
        parts = [
            (d, w / w.sum())
            for d, w in ((self.truth_to_mesh, self.truth_weights), (self.mesh_to_truth, self.mesh_weights))
            if len(d) and w.sum() > 0
        ]
        if not parts:
            return float("nan")
        return weighted_percentile(
            np.concatenate([d for d, _ in parts]), np.concatenate([w for _, w in parts]), percent
        )


@dataclass
class Comparison:
    """Point-to-surface distances between a mesh and a true surface, both directions.

    ``truth_distance`` (n_truth,) from every true vertex to the mesh; ``sample_distance``
    (m,) from every mesh face centroid to the truth, ``sample_vertex`` the true vertex
    nearest to that centroid's closest true point; weights are areas (mm^2).
    """

    truth: SurfaceMesh
    truth_distance: np.ndarray
    truth_weights: np.ndarray
    sample_distance: np.ndarray
    sample_weights: np.ndarray
    sample_vertex: np.ndarray

    def distances(self, region: int | None = None) -> Distances:
        """Both directions for truth region ``region`` (None: everywhere)."""
        if region is None:
            return Distances(
                self.truth_distance, self.truth_weights, self.sample_distance, self.sample_weights
            )
        truth_region = np.asarray(self.truth.vertex_data["region"])
        inside = truth_region == region
        keep = truth_region[self.sample_vertex] == region
        return Distances(
            self.truth_distance[inside],
            self.truth_weights[inside],
            self.sample_distance[keep],
            self.sample_weights[keep],
        )


def centred_index(mesh: SurfaceMesh) -> SurfaceIndex:
    """A :class:`SurfaceIndex` of ``mesh`` queried about its centroid (more float32 digits)."""
    origin = mesh.vertices.mean(axis=0) if len(mesh.vertices) else np.zeros(3)
    return SurfaceIndex(mesh, origin)


def compare_surfaces(
    mesh: SurfaceMesh, truth: SurfaceMesh, truth_index: SurfaceIndex | None = None
) -> Comparison:
    """Measure ``mesh`` against ``truth`` (world mm) in both directions, once."""
    truth_index = truth_index or centred_index(truth)
    samples = mesh.vertices[mesh.faces].mean(axis=1)
    sample_distance, sample_vertex = nearest_surface_vertex(samples, truth_index)
    return Comparison(
        truth,
        surface_distance(truth.vertices, centred_index(mesh)),
        vertex_areas(truth),
        sample_distance,
        face_areas(mesh),
        sample_vertex,
    )


def region_distances(
    mesh: SurfaceMesh, truth: SurfaceMesh, region: int | None = None, truth_index: SurfaceIndex | None = None
) -> Distances:
    """Symmetric point-to-surface distances between ``mesh`` and ``truth`` (world mm),
    restricted to truth region ``region`` (``truth.vertex_data['region']``) or not (None)."""
    return compare_surfaces(mesh, truth, truth_index).distances(region)


def score_surface(
    mesh: SurfaceMesh,
    truth: SurfaceMesh,
    regions: dict[str, int] | None = None,
    truth_index: SurfaceIndex | None = None,
) -> dict[str, float]:
    """Fidelity of ``mesh`` to ``truth``: symmetric mean and 95th-percentile distance (mm)
    overall and per truth region, signed mean (mesh -> truth, + outside) and volume change.

    Returns keys ``overall_mean``, ``overall_p95``, ``{region}_mean``, ``{region}_p95`` for
    each of ``regions`` (default: ``endplate`` = 1, ``rim`` = 2; regions absent from the
    truth are omitted; ``truth`` needs a ``region`` vertex property for them),
    ``signed_mean`` (mm), ``volume_change_pct`` (100 (V_mesh - V_truth) / V_truth).
    """
    if regions is None:
        regions = {"endplate": REGIONS["endplate"], "rim": REGIONS["rim"]}
    truth_index = truth_index or centred_index(truth)
    comparison = compare_surfaces(mesh, truth, truth_index)
    overall = comparison.distances()
    scores: dict[str, float] = {"overall_mean": overall.mean(), "overall_p95": overall.percentile(95.0)}
    present = set(np.unique(truth.vertex_data["region"]).tolist()) if "region" in truth.vertex_data else set()
    for name, value in regions.items():
        if value in present:
            distances = comparison.distances(value)
            scores[f"{name}_mean"] = distances.mean()
            scores[f"{name}_p95"] = distances.percentile(95.0)
    samples = mesh.vertices[mesh.faces].mean(axis=1)
    scores["signed_mean"] = float(
        np.average(surface_distance(samples, truth_index, signed=True), weights=comparison.sample_weights)
    )
    truth_volume = mesh_volume(truth)
    scores["volume_change_pct"] = 100.0 * (mesh_volume(mesh) - truth_volume) / truth_volume
    return scores
