import numpy as np
import pytest

from spineflow.io.ply import SurfaceMesh, read_ply, write_ply


def _mesh():
    rng = np.random.default_rng(0)
    vertices = rng.normal(size=(50, 3)) * 30
    faces = rng.integers(0, 50, size=(80, 3))
    data = {
        "endplate": rng.random(50) > 0.5,
        "outside_label": rng.integers(0, 130, 50),
        "edge_axis": rng.integers(0, 4, 50).astype(np.uint8),
        "weight": rng.random(50).astype(np.float32),
        "distance": rng.random(50),
    }
    return SurfaceMesh(vertices, faces, data)


@pytest.mark.parametrize("vertex_dtype", ["f8", "f4"])
def test_ply_bytes_are_one_record_per_vertex_and_face(tmp_path, vertex_dtype):
    mesh = _mesh()
    write_ply(tmp_path / "m.ply", mesh, vertex_dtype)
    raw = (tmp_path / "m.ply").read_bytes()
    header, body = raw.split(b"end_header\n")
    ply_type = {"f8": "double", "f4": "float"}[vertex_dtype]
    assert header.decode().splitlines()[3:] == [
        "element vertex 50",
        f"property {ply_type} x",
        f"property {ply_type} y",
        f"property {ply_type} z",
        "property uchar endplate",
        "property int outside_label",
        "property uchar edge_axis",
        "property float weight",
        "property double distance",
        "element face 80",
        "property list uchar int vertex_indices",
    ]
    columns = [mesh.vertices[:, i].astype(vertex_dtype) for i in range(3)]
    columns += [
        mesh.vertex_data["endplate"].astype("u1"),
        mesh.vertex_data["outside_label"].astype("<i4"),
        mesh.vertex_data["edge_axis"],
        mesh.vertex_data["weight"],
        mesh.vertex_data["distance"],
    ]
    vertex_bytes = b"".join(b"".join(column[i].tobytes() for column in columns) for i in range(50))
    face_bytes = b"".join(b"\x03" + face.astype("<i4").tobytes() for face in mesh.faces)
    assert body == vertex_bytes + face_bytes


def test_ply_round_trip(tmp_path):
    mesh = _mesh()
    write_ply(tmp_path / "m.ply", mesh)
    back = read_ply(tmp_path / "m.ply")
    assert np.array_equal(back.vertices, mesh.vertices) and back.vertices.dtype == np.float64
    assert back.vertices.flags.c_contiguous and back.vertices.flags.writeable
    assert np.array_equal(back.faces, mesh.faces) and back.faces.dtype == np.int64
    assert np.array_equal(back.vertex_data["endplate"] != 0, mesh.vertex_data["endplate"])
    for name in ("outside_label", "edge_axis", "weight", "distance"):
        assert np.array_equal(back.vertex_data[name], mesh.vertex_data[name]), name
    assert back.vertex_data["outside_label"].dtype == np.int32
