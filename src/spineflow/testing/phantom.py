"""Synthetic spines with ground truth: implicit shapes, label maps and true surfaces.

Every structure is an implicit function ``f(x)`` of world points (mm, RAS+: x right,
y anterior, z superior) that is negative inside and approximately the signed distance
near its surface. A vertebra is a union of parts (body, neural arch, spinous process,
two transverse processes, optional rim osteophytes); each part is an intersection of
constraints (``f_part = max_k g_k``). The body has concave upper and lower endplates
that meet its wall at a sharp rim; a disc is bounded above and below by exactly the
same endplate functions as the vertebrae it touches, so true disc and vertebra
surfaces coincide at the contact.

* label map: voxel centres classified by the implicit functions, on a grid of any
  spacing and orientation code (``'PIR'``, ``'RAS'``, ``'LPS'``...), same world geometry;
* true surface: marching cubes of the implicit function on a world-aligned lattice of
  ``truth_step_mm`` (0.2 mm), outward faces, computed on demand and cached;
* truth regions per true vertebra vertex (``region``): 0 other wall, 1 endplate (in
  contact with a disc), 2 within ``ridge_mm`` of a sharp edge (endplate rims, the
  edges of the arch, spinous and transverse processes). True disc vertices get 1 where
  they touch a vertebra (2 near the vertebrae's rims).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..io.atomic import atomic_file
from ..io.labels import CRANIOCAUDAL_ORDER, LabelMap, structure_name
from ..io.ply import SurfaceMesh, read_ply, write_ply

REGION_WALL, REGION_ENDPLATE, REGION_RIDGE = 0, 1, 2

_AXIS_CODES = {"R": (0, 1.0), "L": (0, -1.0), "A": (1, 1.0), "P": (1, -1.0), "S": (2, 1.0), "I": (2, -1.0)}

# Anatomical position (C1 = 1 ... L5 = 24, S1 = 25) of each SPINEPS label.
_POSITION = {**{x: float(x) for x in range(1, 25)}, 28: 19.5, 25: 24.5, 26: 25.0, 27: 26.0}
_LUMBAR_OR_CERVICAL = frozenset(list(range(1, 8)) + list(range(20, 28)))

# Size table in mm at anchor positions C3, C7, T6, T12, L3, L5, S1 (linear in between).
_ANCHORS = np.array([3.0, 7.0, 13.0, 19.0, 22.0, 24.0, 25.0])
_SIZES = {
    "body_a": [9.0, 10.5, 14.0, 20.0, 23.0, 25.0, 25.0],  # half width (left-right)
    "body_b": [8.0, 9.0, 13.0, 16.0, 18.0, 18.0, 18.0],  # anterior half depth
    "body_h": [12.0, 13.0, 19.0, 23.0, 27.0, 26.0, 26.0],  # height
    "disc_h": [5.0, 5.5, 5.0, 7.0, 10.0, 11.0, 11.0],  # disc below, at its centre
    "dish": [0.8, 1.0, 1.3, 1.6, 2.0, 2.0, 2.0],  # endplate concavity depth
    "canal_w": [7.0, 7.5, 8.0, 9.5, 11.0, 12.0, 12.0],  # canal half width
    "canal_d": [12.0, 12.0, 14.0, 15.0, 16.0, 16.0, 16.0],  # canal depth (anterior-posterior)
    "ped_w": [3.0, 3.5, 4.0, 5.0, 5.5, 6.0, 6.0],  # pedicle width
    "lam_t": [3.0, 3.5, 4.0, 5.0, 5.5, 5.5, 5.5],  # lamina thickness
    "sp_len": [12.0, 20.0, 22.0, 24.0, 28.0, 22.0, 18.0],  # spinous process length
    "sp_h": [5.0, 6.0, 8.0, 11.0, 14.0, 13.0, 11.0],  # spinous process height
    "sp_t": [4.0, 5.0, 6.0, 7.0, 8.0, 8.0, 8.0],  # spinous process thickness
    "sp_tilt": [12.0, 10.0, 12.0, 6.0, 0.0, 0.0, 0.0],  # degrees, tip downwards
    "tp_len": [6.0, 9.0, 13.0, 9.0, 17.0, 14.0, 14.0],  # transverse process length
    "tp_h": [4.0, 5.0, 7.0, 7.0, 7.0, 8.0, 8.0],  # transverse process height
    "tp_t": [4.0, 5.0, 6.0, 6.0, 6.0, 7.0, 7.0],  # transverse process thickness
}
_WAIST = 0.06  # body wall is this much narrower at mid height than at the endplates
_POSTERIOR_DEPTH = 0.75  # posterior half depth of the body / anterior half depth


def level_sizes(label: int) -> dict[str, float]:
    """Plausible dimensions (mm, degrees for ``sp_tilt``) of vertebra ``label``."""
    position = _POSITION[label]
    return {key: float(np.interp(position, _ANCHORS, values)) for key, values in _SIZES.items()}


def spine_levels(top: int, bottom: int) -> tuple[int, ...]:
    """Vertebra labels from ``top`` to ``bottom`` in cranio-caudal order, without the
    variants T13 (28) and L6 (25) unless they are an end: ``spine_levels(3, 24)`` is C3-L5."""
    order = list(CRANIOCAUDAL_ORDER)
    i, j = order.index(top), order.index(bottom)
    if j < i:
        raise ValueError(f"vertebra {bottom} is not below {top}")
    return tuple(x for x in order[i : j + 1] if x not in (25, 28) or x in (top, bottom))


# ----------------------------------------------------------------------------- shapes


def _local(points: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """``points @ frame`` for (n, 3) points without BLAS threads (slow when cores are busy)."""
    return np.einsum("ni,ij->nj", points, frame)


def _ellipse_distance(x: np.ndarray, y: np.ndarray, a, b) -> np.ndarray:
    """First-order signed distance (mm) to the ellipse (x/a)^2 + (y/b)^2 = 1; < 0 inside."""
    ex, ey = x / a, y / b
    rho = np.sqrt(ex * ex + ey * ey)
    gradient = np.sqrt((ex / a) ** 2 + (ey / b) ** 2)
    deep = gradient < 1e-9
    value = (rho - 1.0) * rho / np.where(deep, 1.0, gradient)
    return np.where(deep, -np.minimum(a, b), value)


@dataclass
class Endplate:
    """A concave endplate surface: a plane with an elliptic dish into its vertebra.

    ``height(x)`` is the signed height (mm) of world points above the surface along
    ``normal`` (which points superior). ``dish`` is +1 for a lower endplate (dish goes
    up into the vertebra above it) and -1 for an upper endplate.
    """

    centre: np.ndarray
    normal: np.ndarray
    axis_s: np.ndarray
    axis_t: np.ndarray
    a: float
    b_anterior: float
    b_posterior: float
    depth: float
    dish: float

    def height(self, points: np.ndarray) -> np.ndarray:
        q = points - self.centre
        sigma, tau, eta = _local(q, np.stack([self.axis_s, self.axis_t, self.normal], axis=1)).T
        b = np.where(tau >= 0.0, self.b_anterior, self.b_posterior)
        inside = np.clip(1.0 - (sigma / self.a) ** 2 - (tau / b) ** 2, 0.0, None)
        return eta - self.dish * self.depth * inside * inside


@dataclass
class Part:
    """An intersection of constraints ``g_k(x) <= 0`` (world mm -> approx. signed mm).

    ``function(points (n, 3)) -> (n, k)`` gives all constraint values at once.
    ``exposed[k]`` false marks a constraint whose surface is buried in another part, so
    its edges are not sharp edges of the structure. ``corners`` (8, 3) world points
    bound the part.
    """

    function: Callable[[np.ndarray], np.ndarray]
    exposed: np.ndarray
    corners: np.ndarray

    def __post_init__(self) -> None:
        self.lower = self.corners.min(axis=0)
        self.upper = self.corners.max(axis=0)

    def values(self, points: np.ndarray, pad_mm: float = 3.0) -> np.ndarray:
        """(n, k) constraint values at world points (n, 3). Points more than ``pad_mm``
        outside the bounding box get ``pad_mm`` plus their distance to the padded box in
        every constraint (a lower bound of their distance to the part)."""
        low, high = self.lower - pad_mm, self.upper + pad_mm
        far = np.zeros(len(points), dtype=bool)
        for axis in range(3):
            far |= (points[:, axis] < low[axis]) | (points[:, axis] > high[axis])
        if not far.any():
            return self.function(points)
        values = np.empty((len(points), len(self.exposed)))
        distant = points[far]
        outside = np.maximum(np.maximum(low - distant, distant - high), 0.0)
        values[far] = (np.sqrt((outside * outside).sum(axis=1)) + pad_mm)[:, None]
        if not far.all():
            values[~far] = self.function(points[~far])
        return values

    def value(self, points: np.ndarray, pad_mm: float = 3.0) -> np.ndarray:
        """(n,) the part's implicit function: the largest constraint value (same
        lower bound as :meth:`values` far from the part)."""
        low, high = self.lower - pad_mm, self.upper + pad_mm
        outside = np.zeros(len(points))
        for axis in range(3):
            gap = np.maximum(np.maximum(low[axis] - points[:, axis], points[:, axis] - high[axis]), 0.0)
            outside += gap * gap
        near = np.flatnonzero(outside == 0.0)
        result = np.sqrt(outside)
        result += pad_mm
        if len(near):
            result[near] = _row_max(self.function(points[near]))
        return result


def _row_max(values: np.ndarray) -> np.ndarray:
    result = values[:, 0].copy()
    for column in range(1, values.shape[1]):
        np.maximum(result, values[:, column], out=result)
    return result


def _frame_corners(centre, frame, low, high) -> np.ndarray:
    grid = np.array(
        [[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])]
    )
    return centre + grid @ frame.T


def _box(centre: np.ndarray, frame: np.ndarray, half: np.ndarray, buried: tuple[int, ...] = ()) -> Part:
    """Box with axes ``frame`` columns; constraint order +s, -s, +t, -t, +w, -w."""

    def function(points):
        q = _local(points - centre, frame)
        return np.concatenate([q - half, -q - half], axis=1)[:, [0, 3, 1, 4, 2, 5]]

    exposed = np.ones(6, dtype=bool)
    exposed[list(buried)] = False
    return Part(function, exposed, _frame_corners(centre, frame, -half, half))


@dataclass
class Structure:
    """One vertebra or disc: the union of its parts; ``f < 0`` inside (world mm).

    ``endplates`` are the endplate surfaces bounding it (a vertebra: upper, lower;
    a disc: the one above it, the one below it).
    """

    label: int
    parts: list[Part]
    endplates: tuple[Endplate, ...] = ()

    @property
    def name(self) -> str:
        return structure_name(self.label)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Conservative world bounding box (lower (3,), upper (3,)) in mm."""
        corners = np.concatenate([part.corners for part in self.parts])
        return corners.min(axis=0), corners.max(axis=0)

    def evaluate(self, points: np.ndarray, chunk: int = 300_000) -> np.ndarray:
        """Implicit function at world points (n, 3): (n,) approx. signed distance in mm."""
        points = np.asarray(points, dtype=np.float64)
        out = np.empty(len(points))
        for start in range(0, len(points), chunk):
            block = points[start : start + chunk]
            value = np.full(len(block), np.inf)
            for part in self.parts:
                np.minimum(value, part.value(block), out=value)
            out[start : start + chunk] = value
        return out

    def ridge_mask(self, points: np.ndarray, ridge_mm: float, shared_mm: float = 0.05) -> np.ndarray:
        """True where a surface point lies within ~``ridge_mm`` of a sharp edge of its part:
        two exposed constraints of the part nearest to zero there, and no other part's
        surface passes through the point (within ``shared_mm``: a seam, not an edge)."""
        part_values = [part.values(points) for part in self.parts]
        value = np.stack([_row_max(v) for v in part_values], axis=1)
        owner = np.argmin(value, axis=1)
        on_surface = (np.abs(value) < shared_mm).sum(axis=1)
        ridge = np.zeros(len(points), dtype=bool)
        for index, (part, values) in enumerate(zip(self.parts, part_values)):
            active = (np.abs(values) < ridge_mm) & part.exposed
            ridge |= (owner == index) & (active.sum(axis=1) >= 2)
        return ridge & (on_surface <= 1)


def _rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    angle = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _endplate(centre, normal, frame, sizes, dish) -> Endplate:
    axis_s = frame[:, 0] - (frame[:, 0] @ normal) * normal
    axis_s /= np.linalg.norm(axis_s)
    axis_t = np.cross(normal, axis_s)
    return Endplate(
        centre,
        normal,
        axis_s,
        axis_t,
        sizes["body_a"],
        sizes["body_b"],
        _POSTERIOR_DEPTH * sizes["body_b"],
        sizes["dish"],
        dish,
    )


def _osteophyte(
    endplate: Endplate, centre, frame, sizes, length: float, angle_deg: float, half_width_deg: float
) -> Part:
    """A sharp lip on the rim of ``endplate``: flush with the endplate plane, reaching
    ``length`` mm past the body wall over the sector ``angle_deg`` +- ``half_width_deg``
    (0 = right, 90 = anterior), tapering to a sharp edge (thickness 0.6 ``length`` at the
    wall)."""
    a0, b0 = sizes["body_a"], sizes["body_b"]
    thickness = 0.6 * length
    slope = np.hypot(1.0, thickness / length)
    side = -endplate.dish  # +1: the vertebra lies below this endplate (an upper endplate)
    directions = []
    for sign in (1.0, -1.0):
        edge = np.radians(angle_deg + sign * half_width_deg)
        # outward normal of the sector's side plane through the body axis
        directions.append(sign * np.array([-np.sin(edge), np.cos(edge)]))

    def function(p):
        q = _local(p - centre, frame)
        b = np.where(q[:, 1] >= 0.0, b0, _POSTERIOR_DEPTH * b0)
        radial = _ellipse_distance(q[:, 0], q[:, 1], a0, b)
        height = side * endplate.height(p)
        return np.stack(
            [
                height,
                radial - length,
                -radial - 1.5,
                (-height - thickness * (1.0 - radial / length)) / slope,
                q[:, 0] * directions[0][0] + q[:, 1] * directions[0][1],
                q[:, 0] * directions[1][0] + q[:, 1] * directions[1][1],
            ],
            axis=1,
        )

    reach = max(a0, b0) + length + 1.0
    level = (endplate.centre - centre) @ frame[:, 2]
    return Part(
        function,
        np.array([True, True, False, True, True, True]),
        _frame_corners(
            centre,
            frame,
            np.array([-reach, -reach, level - thickness - 3.0]),
            np.array([reach, reach, level + thickness + 3.0]),
        ),
    )


def _vertebra(
    label, centre, frame, sizes, upper: Endplate, lower: Endplate, osteophytes: tuple[dict, ...] = ()
) -> Structure:
    """Vertebral body between ``upper`` and ``lower`` endplates, plus posterior elements
    and optional rim osteophytes (keyword arguments of :func:`_osteophyte` plus
    ``endplate``: ``'upper'`` or ``'lower'``)."""
    a0, b0, height = sizes["body_a"], sizes["body_b"], sizes["body_h"]
    half = height / 2.0

    def body_function(p):
        q = _local(p - centre, frame)
        scale = 1.0 - _WAIST * (1.0 - np.clip((q[:, 2] / half) ** 2, 0.0, 1.5))
        b = np.where(q[:, 1] >= 0.0, b0, _POSTERIOR_DEPTH * b0) * scale
        wall = _ellipse_distance(q[:, 0], q[:, 1], a0 * scale, b)
        return np.stack([upper.height(p), -lower.height(p), wall], axis=1)

    slack = half + 0.15 * max(a0, b0) + sizes["dish"] + 1.0
    body = Part(
        body_function,
        np.ones(3, dtype=bool),
        _frame_corners(
            centre, frame, np.array([-a0, -_POSTERIOR_DEPTH * b0, -slack]), np.array([a0, b0, slack])
        ),
    )

    # Neural arch: an elliptic ring behind the body (pedicles + laminae), cut by a plane
    # buried in the body, between two planes in height.
    canal_w, canal_d, ped_w, lam_t = sizes["canal_w"], sizes["canal_d"], sizes["ped_w"], sizes["lam_t"]
    t_wall = -_POSTERIOR_DEPTH * b0
    t_ring = t_wall - canal_d / 2.0 + 1.0
    inner = (canal_w, canal_d / 2.0 + 1.0)
    outer = (canal_w + ped_w, canal_d / 2.0 + 1.0 + lam_t)
    w_low, w_high = -0.30 * height, 0.35 * height
    narrow = 1.0 - _WAIST
    reach = (outer[0] + 1.5) / (a0 * narrow)
    if reach < 1.0:
        t_cut = -_POSTERIOR_DEPTH * b0 * narrow * np.sqrt(1.0 - reach**2) + 2.5
    else:
        t_cut = t_wall + 1.0

    def arch_function(p):
        q = _local(p - centre, frame)
        return np.stack(
            [
                _ellipse_distance(q[:, 0], q[:, 1] - t_ring, *outer),
                -_ellipse_distance(q[:, 0], q[:, 1] - t_ring, *inner),
                q[:, 2] - w_high,
                w_low - q[:, 2],
                q[:, 1] - t_cut,
            ],
            axis=1,
        )

    arch = Part(
        arch_function,
        np.ones(5, dtype=bool),
        _frame_corners(
            centre,
            frame,
            np.array([-outer[0], t_ring - outer[1], w_low]),
            np.array([outer[0], max(t_cut, t_ring), w_high]),
        ),
    )

    w_mid = (w_low + w_high) / 2.0
    t_back = t_ring - outer[1]
    tilt = _rotation(frame[:, 0], sizes["sp_tilt"])
    sp_frame = tilt @ frame
    sp_half = np.array(
        [sizes["sp_t"] / 2.0, sizes["sp_len"] / 2.0 + 1.0, min(sizes["sp_h"], w_high - w_low - 3.0) / 2.0]
    )
    attach = centre + frame @ np.array([0.0, t_back + 2.0, w_mid])
    spinous = _box(attach - sp_frame[:, 1] * sp_half[1], sp_frame, sp_half, buried=(2,))

    tp_half = np.array(
        [
            sizes["tp_len"] / 2.0 + ped_w / 4.0,
            sizes["tp_t"] / 2.0,
            min(sizes["tp_h"], w_high - w_low - 3.0) / 2.0,
        ]
    )
    transverse = []
    for side in (1.0, -1.0):
        medial = outer[0] - ped_w / 2.0
        local_centre = np.array([side * (medial + tp_half[0]), t_ring, w_mid + 0.05 * height])
        transverse.append(
            _box(centre + frame @ local_centre, frame, tp_half, buried=(1,) if side > 0 else (0,))
        )
    spurs = [
        _osteophyte(
            upper if spec["endplate"] == "upper" else lower,
            centre,
            frame,
            sizes,
            spec["length"],
            spec["angle_deg"],
            spec["half_width_deg"],
        )
        for spec in osteophytes
    ]
    return Structure(label, [body, arch, spinous, *transverse, *spurs], (upper, lower))


def _disc(
    label,
    upper_vertebra: Endplate,
    lower_vertebra: Endplate,
    sizes_above,
    sizes_below,
    frame_above,
    frame_below,
) -> Structure:
    """Disc between the lower endplate of the vertebra above and the upper endplate below;
    its wall bulges slightly past both rims and tapers between their sizes."""
    top, bottom = upper_vertebra.centre, lower_vertebra.centre
    axis = top - bottom
    thickness = np.linalg.norm(axis)
    axis /= thickness
    axis_s = frame_above[:, 0] + frame_below[:, 0]
    axis_s -= (axis_s @ axis) * axis
    axis_s /= np.linalg.norm(axis_s)
    axis_t = np.cross(axis, axis_s)
    frame = np.stack([axis_s, axis_t, axis], axis=1)

    def grown(value):
        return 1.03 * value + 0.6

    def function(p):
        q = p - bottom
        s, t, along = _local(q, frame).T
        u = np.clip(along / thickness, 0.0, 1.0)
        a = grown((1 - u) * sizes_below["body_a"] + u * sizes_above["body_a"])
        b_front = grown((1 - u) * sizes_below["body_b"] + u * sizes_above["body_b"])
        b = np.where(t >= 0.0, b_front, _POSTERIOR_DEPTH * b_front)
        wall = _ellipse_distance(s, t, a, b)
        return np.stack([upper_vertebra.height(p), -lower_vertebra.height(p), wall], axis=1)

    a_max = grown(max(sizes_above["body_a"], sizes_below["body_a"]))
    b_max = grown(max(sizes_above["body_b"], sizes_below["body_b"]))
    slack = 0.15 * max(a_max, b_max) + max(sizes_above["dish"], sizes_below["dish"]) + 1.0
    part = Part(
        function,
        np.ones(3, dtype=bool),
        _frame_corners(
            bottom, frame, np.array([-a_max, -b_max, -slack]), np.array([a_max, b_max, thickness + slack])
        ),
    )
    return Structure(label, [part], (upper_vertebra, lower_vertebra))


def build_spine(
    levels=(20, 21, 22, 23, 24),
    seed: int = 0,
    lordosis_deg: float = 3.5,
    coronal_tilt_deg: float = 8.0,
    jitter_deg: float = 2.0,
    size_jitter: float = 0.04,
    osteophyte_mm: float = 0.0,
) -> dict[str, Structure]:
    """The implicit structures of a spine: ``{'vertebra-20': Structure, 'disc-120': ...}``.

    Parameters
    ----------
    levels : vertebra labels (SPINEPS numbering), cranial to caudal, consecutive in
        :data:`spineflow.io.labels.CRANIOCAUDAL_ORDER` except that T13 (28) and L6 (25) may be
        skipped (see :func:`spine_levels`). The disc between ``X`` and the next level is
        ``100 + X``.
    seed : random seed for the per-subject variation (sizes, tilts, endplate jitter).
    lordosis_deg : sagittal angle between consecutive vertebrae in the cervical and lumbar
        spine (lordosis); the thoracic spine bends the other way by 0.75 times this.
    coronal_tilt_deg : lean of the whole column in the coronal plane, so the endplates are
        tilted against every voxel axis (with lordosis and jitter: 5-15 degrees).
    jitter_deg : random tilt of each endplate against its body axis (uniform +-).
    size_jitter : relative random variation of the sizes (uniform +-).
    osteophyte_mm : if > 0, every endplate rim gets a sharp lip (osteophyte) reaching
        0.7-1 times this far past the body wall over an anterior or lateral sector.
    """
    levels = tuple(int(x) for x in levels)
    order = [x for x in CRANIOCAUDAL_ORDER]
    for above, below in zip(levels, levels[1:]):
        between = order[order.index(above) + 1 : order.index(below)]
        if order.index(below) <= order.index(above) or any(x not in (25, 28) for x in between):
            raise ValueError(f"levels must be consecutive cranial to caudal, got {above} then {below}")
    rng = np.random.default_rng(seed)
    spur_rng = np.random.default_rng([seed, 1])  # osteophytes leave the rest of the shape alone
    scale = 1.0 + rng.uniform(-size_jitter, size_jitter)
    sizes = []
    for label in levels:
        entry = level_sizes(label)
        for key in entry:
            if key != "sp_tilt":
                entry[key] *= scale * (1.0 + rng.uniform(-size_jitter, size_jitter) / 2.0)
        sizes.append(entry)

    steps = [lordosis_deg if above in _LUMBAR_OR_CERVICAL else -0.75 * lordosis_deg for above in levels[:-1]]
    theta = -np.concatenate([[0.0], np.cumsum(steps)])
    theta += rng.uniform(-2.0, 2.0) - theta.mean()
    coronal = _rotation([0.0, 1.0, 0.0], coronal_tilt_deg * rng.choice([-1.0, 1.0]) * rng.uniform(0.85, 1.15))
    frames = [coronal @ _rotation([1.0, 0.0, 0.0], angle) for angle in theta]

    def jittered(frame):
        axis = rng.normal(size=3)
        axis -= (axis @ frame[:, 2]) * frame[:, 2]
        return _rotation(axis, rng.uniform(-jitter_deg, jitter_deg)) @ frame[:, 2]

    structures: dict[str, Structure] = {}
    centre = np.zeros(3)
    previous = None
    for index, (label, size, frame) in enumerate(zip(levels, sizes, frames)):
        if previous is not None:
            prev_label, prev_size, prev_frame, prev_lower = previous
            axis = prev_frame[:, 2] + frame[:, 2]
            axis /= np.linalg.norm(axis)
            upper_centre = prev_lower.centre - prev_size["disc_h"] * axis
            centre = upper_centre - size["body_h"] / 2.0 * frame[:, 2]
        upper = _endplate(centre + size["body_h"] / 2.0 * frame[:, 2], jittered(frame), frame, size, -1.0)
        lower = _endplate(centre - size["body_h"] / 2.0 * frame[:, 2], jittered(frame), frame, size, 1.0)
        if previous is not None:
            disc = _disc(100 + prev_label, prev_lower, upper, prev_size, size, prev_frame, frame)
            structures[disc.name] = disc
        spurs = (
            tuple(
                {
                    "endplate": which,
                    "length": osteophyte_mm * spur_rng.uniform(0.7, 1.0),
                    "angle_deg": spur_rng.uniform(20.0, 160.0),
                    "half_width_deg": spur_rng.uniform(20.0, 40.0),
                }
                for which in ("upper", "lower")
            )
            if osteophyte_mm > 0
            else ()
        )
        vertebra = _vertebra(label, centre, frame, size, upper, lower, spurs)
        structures[vertebra.name] = vertebra
        previous = (label, size, frame, lower)
    return structures


# ---------------------------------------------------------------------- sampling grids


def orientation_affine(
    orientation: str, spacing_mm, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Affine (voxel -> world mm) and shape of a grid covering the world box [lower, upper].

    ``orientation`` is a three-letter code giving the world direction each voxel axis
    points to (``'PIR'``: i posterior, j inferior, k right). Voxel centres lie on the
    lattice ``lower + n * spacing`` of their world axis, so the same box sampled in two
    orientations with the same spacing per world axis has the same voxel centres.
    """
    orientation = orientation.upper()
    if len(orientation) != 3 or sorted(_AXIS_CODES[c][0] for c in orientation) != [0, 1, 2]:
        raise ValueError(f"not an orientation code: {orientation!r}")
    spacing = np.broadcast_to(np.asarray(spacing_mm, dtype=np.float64), (3,))
    affine = np.zeros((4, 4))
    affine[3, 3] = 1.0
    shape = []
    for axis, code in enumerate(orientation):
        world, sign = _AXIS_CODES[code]
        count = int(np.ceil((upper[world] - lower[world]) / spacing[axis] - 1e-9)) + 1
        affine[world, axis] = sign * spacing[axis]
        affine[world, 3] = lower[world] if sign > 0 else lower[world] + (count - 1) * spacing[axis]
        shape.append(count)
    return affine, tuple(shape)


def _grid_points(affine: np.ndarray, index: np.ndarray) -> np.ndarray:
    index = np.atleast_2d(index)
    return _local(index.astype(np.float64), affine[:3, :3].T) + affine[:3, 3]


def banded_field(
    function: Callable[[np.ndarray], np.ndarray],
    affine: np.ndarray,
    shape: tuple[int, int, int],
    lipschitz: float = 1.5,
    blocks: tuple[int, ...] = (16, 4, 2),
) -> np.ndarray:
    """Values of ``function`` on a grid, exact only near its zero level set.

    Blocks of grid points (sizes ``blocks``, coarse to fine) whose centre value exceeds
    ``lipschitz`` times their radius plus one grid step are far from the surface: all
    their points get the block's sign (+-1e3) instead of an exact value. No grid edge
    that changes sign touches such a point, so the signs and a marching-cubes surface of
    the result equal those of the exact field. Returns float32 of ``shape``.
    """
    shape = tuple(int(n) for n in shape)
    linear = affine[:3, :3]
    step = np.linalg.norm(linear, axis=0).max()
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    half_diagonal = 0.5 * np.linalg.norm(corners @ linear.T, axis=1).max()
    sizes = (*blocks, 1)
    counts = tuple(-(-n // sizes[0]) for n in shape)
    candidates = np.argwhere(np.ones(counts, dtype=bool))
    values = None
    for level, size in enumerate(sizes):
        counts = tuple(-(-n // size) for n in shape)
        if level:
            factor = sizes[level - 1] // size
            values = _upsample(values, factor, counts)
            offsets = np.argwhere(np.ones((factor,) * 3, dtype=bool))
            children = (candidates[:, None, :] * factor + offsets[None]).reshape(-1, 3)
            candidates = children[np.all(children < np.array(counts), axis=1)]
        lengths = np.minimum(size, np.array(shape) - candidates * size)
        exact = (
            function(_grid_points(affine, candidates * size + (lengths - 1) / 2.0))
            if len(candidates)
            else np.zeros(0)
        )
        if values is None:
            values = np.empty(counts, dtype=np.float32)
        values[tuple(candidates.T)] = np.where(exact > 0, 1e3, -1e3) if size > 1 else exact
        if size > 1:
            limit = lipschitz * (half_diagonal * (size - 1) + step) + 1e-6
            candidates = candidates[np.abs(exact) <= limit]
    return values


def _upsample(array: np.ndarray, factor: int, counts: tuple[int, int, int]) -> np.ndarray:
    """Each element of ``array`` repeated ``factor`` times along every axis, cropped to
    ``counts``."""
    n0, n1, n2 = array.shape
    out = np.empty((n0, factor, n1, factor, n2, factor), dtype=array.dtype)
    out[...] = array[:, None, :, None, :, None]
    out = out.reshape(n0 * factor, n1 * factor, n2 * factor)
    if out.shape != tuple(counts):
        out = out[: counts[0], : counts[1], : counts[2]]
    return out


def voxelise(
    structures: dict[str, Structure],
    spacing_mm,
    orientation: str = "PIR",
    margin_mm: float = 6.0,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Label map of ``structures``: each voxel centre gets the label of the structure it
    lies in (0 background). Returns (labels int16 (I, J, K), affine voxel -> world mm)."""
    if lower is None or upper is None:
        bounds = [s.bounds() for s in structures.values()]
        lower = np.min([b[0] for b in bounds], axis=0) - margin_mm
        upper = np.max([b[1] for b in bounds], axis=0) + margin_mm
    affine, shape = orientation_affine(orientation, spacing_mm, lower, upper)
    labels = np.zeros(shape, dtype=np.int16)
    inverse = np.linalg.inv(affine)
    for structure in structures.values():
        low, high = structure.bounds()
        corners = (
            np.array(
                [
                    [x, y, z, 1.0]
                    for x in (low[0], high[0])
                    for y in (low[1], high[1])
                    for z in (low[2], high[2])
                ]
            )
            @ inverse.T
        )
        start = np.clip(np.floor(corners[:, :3].min(axis=0)).astype(int) - 1, 0, shape)
        stop = np.clip(np.ceil(corners[:, :3].max(axis=0)).astype(int) + 2, 0, shape)
        if np.any(stop <= start):
            continue
        crop = affine.copy()
        crop[:3, 3] = _grid_points(affine, start.astype(float))[0]
        field_values = banded_field(structure.evaluate, crop, tuple(stop - start), blocks=(8, 2))
        region = tuple(slice(a, b) for a, b in zip(start, stop))
        inside = field_values < 0
        view = labels[region]
        if np.any(view[inside] != 0):
            raise RuntimeError(f"{structure.name} overlaps another structure of the phantom")
        view[inside] = structure.label
    return labels, affine


def ragged_borders(labels: np.ndarray, fraction: float, seed: int = 0) -> np.ndarray:
    """``labels`` (I, J, K) int with a segmentation network's ragged borders: ``fraction`` of
    the voxels that have a face neighbour of another label take the label of one random face
    neighbour (one direction drawn per voxel; a voxel whose drawn neighbour has its own label
    keeps it). Returns a new array of the same dtype; voxels at the array border see
    themselves beyond it."""
    rng = np.random.default_rng(seed)
    padded = np.pad(labels, 1, mode="edge")
    neighbours = []
    for axis in range(3):
        for step in (-1, 1):
            window = [slice(1, -1)] * 3
            window[axis] = slice(1 + step, padded.shape[axis] - 1 + step)
            neighbours.append(padded[tuple(window)])
    neighbours = np.stack(neighbours)
    on_border = (neighbours != labels).any(axis=0)
    direction = rng.integers(0, 6, size=labels.shape)
    chosen = np.take_along_axis(neighbours, direction[None], axis=0)[0]
    change = on_border & (rng.random(labels.shape) < fraction)
    return np.where(change, chosen, labels).astype(labels.dtype)


def truth_surface(structure: Structure, step_mm: float = 0.2) -> SurfaceMesh:
    """Marching cubes of ``structure``'s implicit function on the world lattice of
    ``step_mm``: closed, outward faces, world mm."""
    from skimage import measure

    low, high = structure.bounds()
    start = np.floor(low / step_mm).astype(int) - 3
    stop = np.ceil(high / step_mm).astype(int) + 4
    affine = np.diag([step_mm, step_mm, step_mm, 1.0])
    affine[:3, 3] = start * step_mm
    values = banded_field(structure.evaluate, affine, tuple(stop - start))
    values[values == 0] = 1e-9
    vertices, faces, _, _ = measure.marching_cubes(-values, level=0.0, method="lewiner")
    vertices = vertices.astype(np.float64) * step_mm + affine[:3, 3]
    return SurfaceMesh(vertices, faces[:, ::-1].astype(np.int64))


# ------------------------------------------------------------------------------ phantom


@dataclass
class SpinePhantom:
    """A voxelised synthetic spine and its ground truth.

    Attributes
    ----------
    labels : (I, J, K) int16, SPINEPS numbering (vertebra X = X, disc below X = 100 + X).
    affine : (4, 4) float64, voxel index -> world mm.
    structures : name -> implicit :class:`Structure` (world mm).
    truth_step_mm : lattice step of the true surfaces.
    ridge_mm : width of the sharp-edge truth region.
    """

    labels: np.ndarray
    affine: np.ndarray
    structures: dict[str, Structure]
    truth_step_mm: float = 0.2
    ridge_mm: float = 1.0
    _truth: dict[str, SurfaceMesh] = field(default_factory=dict, repr=False)

    @property
    def names(self) -> list[str]:
        """Structure names, vertebrae first."""
        return sorted(self.structures, key=lambda n: (n.startswith("disc"), self.structures[n].label))

    def label_map(self) -> LabelMap:
        """The labels as a :class:`spineflow.io.labels.LabelMap` (scheme ``'spineps'``)."""
        return LabelMap(self.labels, self.affine, "spineps", ["synthetic phantom"])

    def neighbours(self, name: str) -> list[str]:
        """Names of the structures that touch ``name`` (discs of a vertebra and vice versa)."""
        label = self.structures[name].label
        if label >= 100:
            above = label - 100
            below = [s.label for s in self.structures.values() if s.label < 100 and s.label != above]
            order = list(CRANIOCAUDAL_ORDER)
            nxt = min(
                (b for b in below if order.index(b) > order.index(above)), key=order.index, default=None
            )
            return [
                structure_name(x)
                for x in (above, nxt)
                if x is not None and structure_name(x) in self.structures
            ]
        discs = [n for n, s in self.structures.items() if s.label >= 100]
        return [d for d in discs if name in self.neighbours(d)]

    def truth_mesh(self, name: str) -> SurfaceMesh:
        """True surface of structure ``name`` with vertex property ``region`` (uint8:
        0 other wall, 1 endplate / contact, 2 within ``ridge_mm`` of a sharp edge).

        A disc's region 1 is its contact with the vertebrae, region 2 where it runs
        within ``ridge_mm`` of their rims."""
        if name not in self._truth:
            structure = self.structures[name]
            mesh = truth_surface(structure, self.truth_step_mm)
            region = np.zeros(len(mesh.vertices), dtype=np.uint8)
            for other in self.neighbours(name):
                region[self.structures[other].evaluate(mesh.vertices) < 0.02] = REGION_ENDPLATE
            vertebrae = (
                [structure]
                if structure.label < 100
                else [self.structures[other] for other in self.neighbours(name)]
            )
            for vertebra in vertebrae:
                region[vertebra.ridge_mask(mesh.vertices, self.ridge_mm)] = REGION_RIDGE
            self._truth[name] = SurfaceMesh(mesh.vertices, mesh.faces, {"region": region})
        return self._truth[name]

    def save(self, folder: str | os.PathLike, truth: bool = True) -> Path:
        """Write ``labels.nii.gz`` and (with ``truth``) ``truth/{name}.ply`` into ``folder``."""
        import nibabel as nib

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        image = nib.Nifti1Image(self.labels.astype(np.int16), self.affine)
        image.header.set_xyzt_units("mm")
        with atomic_file(folder / "labels.nii.gz", suffix=".nii.gz") as temporary:
            nib.save(image, str(temporary))
        if truth:
            for name in self.names:
                write_ply(folder / "truth" / f"{name}.ply", self.truth_mesh(name))
        return folder


def make_spine_phantom(
    levels=(20, 21, 22, 23, 24),
    spacing_mm=(1.0, 1.0, 3.3),
    orientation: str = "PIR",
    seed: int = 0,
    lordosis_deg: float = 3.5,
    coronal_tilt_deg: float = 8.0,
    jitter_deg: float = 2.0,
    size_jitter: float = 0.04,
    truth_step_mm: float = 0.2,
    ridge_mm: float = 1.0,
    margin_mm: float = 6.0,
    osteophyte_mm: float = 0.0,
) -> SpinePhantom:
    """A synthetic spine voxelised at ``spacing_mm`` (per voxel axis) in ``orientation``.

    See :func:`build_spine` for the shape parameters. The world geometry depends only on
    the shape parameters and ``seed``, not on spacing or orientation. True surfaces are
    computed on first use of :meth:`SpinePhantom.truth_mesh`.
    """
    structures = build_spine(
        levels, seed, lordosis_deg, coronal_tilt_deg, jitter_deg, size_jitter, osteophyte_mm
    )
    labels, affine = voxelise(structures, spacing_mm, orientation, margin_mm)
    return SpinePhantom(labels, affine, structures, truth_step_mm, ridge_mm)


def load_phantom_truth(folder: str | os.PathLike) -> tuple[LabelMap, dict[str, SurfaceMesh]]:
    """Read what :meth:`SpinePhantom.save` wrote: (label map, {name: true surface})."""
    from ..io.labels import read_nifti

    folder = Path(folder)
    labels, affine = read_nifti(folder / "labels.nii.gz")
    truth = {path.stem: read_ply(path) for path in sorted((folder / "truth").glob("*.ply"))}
    return LabelMap(labels, affine, "spineps", ["synthetic phantom"]), truth


DEMO_SUBJECTS = (
    {
        "subject": "synthetic-lumbar-pir",
        "levels": (20, 21, 22, 23, 24),
        "spacing_mm": (1.0, 1.0, 3.3),
        "orientation": "PIR",
        "seed": 1,
    },
    {
        "subject": "synthetic-lumbar-ras",
        "levels": (20, 21, 22, 23, 24),
        "spacing_mm": (1.5, 1.5, 1.5),
        "orientation": "RAS",
        "seed": 2,
    },
    {
        "subject": "synthetic-thoracolumbar-lps",
        "levels": tuple(range(16, 25)),
        "spacing_mm": (1.2, 1.2, 2.0),
        "orientation": "LPS",
        "seed": 3,
    },
)


def write_demo_phantoms(folder: str | os.PathLike, n: int = 2, truth: bool = False) -> list[tuple[str, Path]]:
    """Write ``n`` (<= 3) varied synthetic subjects to ``folder/{subject}/labels.nii.gz``
    (and their true surfaces with ``truth``). Returns [(subject, label map path)]."""
    if not 1 <= n <= len(DEMO_SUBJECTS):
        raise ValueError(f"n must be 1..{len(DEMO_SUBJECTS)}, got {n}")
    written = []
    for spec in DEMO_SUBJECTS[:n]:
        spec = dict(spec)
        subject = spec.pop("subject")
        phantom = make_spine_phantom(**spec)
        target = phantom.save(Path(folder) / subject, truth=truth)
        written.append((subject, target / "labels.nii.gz"))
    return written
