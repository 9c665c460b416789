"""Triangle surface meshes in world millimetres and their binary PLY files.

A mesh is two arrays: ``vertices`` float64 (n, 3), world coordinates in mm, and
``faces`` int64 (m, 3), counter-clockwise seen from outside (normals point out).
Per-vertex data (masks, labels) travel beside them as 1-D arrays of length n.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_file

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_NUMPY_TO_PLY = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}


@dataclass
class SurfaceMesh:
    """A triangle mesh in world mm with optional per-vertex properties.

    Attributes
    ----------
    vertices : (n, 3) float64, world mm.
    faces : (m, 3) int64, outward (counter-clockwise from outside).
    vertex_data : name -> (n,) array (bool, int or float), e.g. ``endplate``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_data: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (n, 3), got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be (m, 3), got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise ValueError("faces index vertices out of range")
        for name, values in self.vertex_data.items():
            if len(values) != len(self.vertices):
                raise ValueError(
                    f"vertex property {name!r} has {len(values)} values, "
                    f"mesh has {len(self.vertices)} vertices"
                )

    def with_vertices(self, vertices: np.ndarray, **vertex_data: np.ndarray) -> "SurfaceMesh":
        """Same faces, new vertex positions (world mm), extra/updated vertex properties."""
        data = dict(self.vertex_data)
        data.update(vertex_data)
        return SurfaceMesh(vertices, self.faces, data)


def write_ply(path: str | os.PathLike, mesh: SurfaceMesh, vertex_dtype: str = "f8") -> None:
    """Write ``mesh`` as binary little-endian PLY, atomically (temporary name, then rename).

    Vertices are written as ``double`` (default) or ``float`` (``vertex_dtype='f4'``);
    boolean vertex properties are written as ``uchar`` 0/1.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns: list[tuple[str, np.ndarray]] = []
    for name, values in mesh.vertex_data.items():
        values = np.asarray(values)
        if values.dtype == bool:
            values = values.view("u1")
        elif values.dtype.kind == "i" and values.dtype.itemsize > 4:
            values = values.astype("i4")
        elif values.dtype.kind == "u" and values.dtype.itemsize > 4:
            values = values.astype("u4")
        elif values.dtype.kind == "f" and values.dtype.itemsize > 8:
            values = values.astype("f8")
        columns.append((name, values))
    vertex_type = np.dtype(vertex_dtype).newbyteorder("<")
    # x, y, z as one (3,) field (a name no PLY property can have): the same bytes as three
    # scalar fields, one assignment
    vertex_record = np.dtype(
        [("x, y, z", vertex_type, (3,))]
        + [(name, values.dtype.newbyteorder("<")) for name, values in columns]
    )
    vertex_table = np.empty(len(mesh.vertices), dtype=vertex_record)
    vertex_table["x, y, z"] = mesh.vertices
    for name, values in columns:
        vertex_table[name] = values
    face_record = np.dtype([("n", "u1"), ("idx", "<i4", (3,))])
    face_table = np.empty(len(mesh.faces), dtype=face_record)
    face_table["n"] = 3
    face_table["idx"] = mesh.faces
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment units: world millimetres",
        f"element vertex {len(vertex_table)}",
    ]
    header += [f"property {_NUMPY_TO_PLY[vertex_type.str[1:]]} {axis}" for axis in "xyz"]
    header += [f"property {_NUMPY_TO_PLY[vertex_record[name].str[1:]]} {name}" for name, _ in columns]
    header += [f"element face {len(face_table)}", "property list uchar int vertex_indices", "end_header"]
    with atomic_file(path) as temporary, open(temporary, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(vertex_table.data)
        handle.write(face_table.data)


def read_ply(path: str | os.PathLike) -> SurfaceMesh:
    """Read a binary little-endian triangle PLY (as written by :func:`write_ply`).

    Vertex properties other than x, y, z come back in ``vertex_data``; ``uchar``
    properties named like masks stay integer (compare with ``!= 0`` for a mask).
    """
    path = Path(path)
    with open(path, "rb") as handle:
        if handle.readline().strip() != b"ply":
            raise ValueError(f"{path}: not a PLY file")
        elements: list[tuple[str, int, list[tuple[str, str]]]] = []
        fmt = None
        while True:
            line = handle.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property":
                if words[1] == "list":
                    elements[-1][2].append((words[4], f"list:{words[2]}:{words[3]}"))
                else:
                    elements[-1][2].append((words[2], words[1]))
            elif words[0] == "end_header":
                break
        if fmt != "binary_little_endian":
            raise ValueError(f"{path}: only binary_little_endian PLY is supported, got {fmt}")
        vertex_table = None
        faces = np.zeros((0, 3), dtype=np.int64)
        for name, count, properties in elements:
            if name == "vertex":
                record = np.dtype([(p, "<" + _PLY_TYPES[t]) for p, t in properties])
                vertex_table = np.frombuffer(handle.read(record.itemsize * count), dtype=record, count=count)
            elif name == "face":
                _, count_type, index_type = properties[0][1].split(":")
                record = np.dtype(
                    [("n", "<" + _PLY_TYPES[count_type]), ("idx", "<" + _PLY_TYPES[index_type], (3,))]
                )
                face_table = np.frombuffer(handle.read(record.itemsize * count), dtype=record, count=count)
                if count and np.any(face_table["n"] != 3):
                    raise ValueError(f"{path}: only triangle faces are supported")
                faces = face_table["idx"].astype(np.int64)
            else:
                raise ValueError(f"{path}: unexpected PLY element {name!r}")
    if vertex_table is None:
        raise ValueError(f"{path}: PLY has no vertex element")
    vertices = np.stack([vertex_table[a].astype(np.float64) for a in "xyz"], axis=1)
    data = {p: np.array(vertex_table[p]) for p in vertex_table.dtype.names if p not in ("x", "y", "z")}
    return SurfaceMesh(vertices, faces, data)
