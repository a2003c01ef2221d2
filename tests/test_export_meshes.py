"""The run's PLY writer (float64, with the vertex attributes) and the export of a run folder."""
import numpy as np
import pytest
import torch
import trimesh

from torchmembrane.io.export import export_meshes, read_ply, write_ply
from torchmembrane.testing import perturbed_membrane

ATTRIBUTES = ("mean_curvature", "gaussian_curvature", "k1", "k2", "area_element", "s1", "s2")


def _header(path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header")].decode("ascii").splitlines()


@pytest.fixture
def mesh():
    mem = perturbed_membrane(5, 5, amplitude=3.7, q=2, dtype=torch.float64)
    return mem.to_trimesh()


@pytest.fixture
def run_folder(tmp_path, mesh):
    folder = tmp_path / "run"
    (folder / "meshes").mkdir(parents=True)
    for step in (4, 0):
        write_ply(mesh, folder / "meshes" / f"step_{step:06d}.ply")
    return folder


def test_float64_mesh_loads_back_with_trimesh_bit_for_bit_with_its_attributes(tmp_path, mesh):
    # the positions are not float32 numbers, so a float32 PLY could not give them back
    assert not np.array_equal(mesh.vertices.astype(np.float32).astype(np.float64), mesh.vertices)
    path = write_ply(mesh, tmp_path / "m.ply")
    assert "property double x" in _header(path)
    back = trimesh.load(path, process=False)
    np.testing.assert_array_equal(back.vertices, mesh.vertices)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    raw = back.metadata["_ply_raw"]["vertex"]["data"]
    for name in ATTRIBUTES:
        np.testing.assert_array_equal(raw[name], mesh.vertex_attributes[name])
    again = read_ply(path)
    assert sorted(again.vertex_attributes) == sorted(ATTRIBUTES)
    for name in ATTRIBUTES:
        np.testing.assert_array_equal(again.vertex_attributes[name], mesh.vertex_attributes[name])


def test_write_ply_in_float32_when_asked(tmp_path, mesh):
    path = write_ply(mesh, tmp_path / "m.ply", dtype=torch.float32)
    header = _header(path)
    assert "property float x" in header and "property float mean_curvature" in header
    back = read_ply(path)
    np.testing.assert_array_equal(back.vertices, mesh.vertices.astype(np.float32))
    np.testing.assert_array_equal(back.vertex_attributes["k1"], mesh.vertex_attributes["k1"].astype(np.float32))


def test_write_ply_refuses_attributes_it_cannot_write(tmp_path, mesh):
    mesh.vertex_attributes["pair"] = np.zeros((len(mesh.vertices), 2))
    with pytest.raises(ValueError, match=r"'pair' must have shape \(81,\)"):
        write_ply(mesh, tmp_path / "m.ply")
    del mesh.vertex_attributes["pair"]
    with pytest.raises(ValueError, match="dtype must be float32 or float64"):
        write_ply(mesh, tmp_path / "m.ply", dtype=torch.float16)


def test_export_ply_keeps_the_attributes_and_goes_where_asked(run_folder, mesh, tmp_path):
    written = export_meshes(run_folder, "ply")
    assert written == [run_folder / "export" / "step_000000.ply", run_folder / "export" / "step_000004.ply"]
    elsewhere = export_meshes(run_folder, "ply", tmp_path / "out" / "ply")
    assert [p.parent for p in elsewhere] == [tmp_path / "out" / "ply"] * 2
    for path in written + elsewhere:
        back = read_ply(path)
        np.testing.assert_array_equal(back.vertices, mesh.vertices)
        for name in ATTRIBUTES:
            np.testing.assert_array_equal(back.vertex_attributes[name], mesh.vertex_attributes[name])


@pytest.mark.parametrize("fmt", ["obj", "stl"])
def test_export_obj_and_stl_put_the_attributes_beside(run_folder, mesh, fmt):
    written = export_meshes(run_folder, fmt)
    assert [p.name for p in written] == [f"step_000000.{fmt}", f"step_000004.{fmt}"]
    for path in written:
        back = trimesh.load(path, process=False, force="mesh")
        assert len(back.faces) == len(mesh.faces)
        beside = np.load(path.with_suffix(".npz"))
        assert set(beside.files) == set(ATTRIBUTES) | {"vertices", "faces"}
        np.testing.assert_array_equal(beside["vertices"], mesh.vertices)
        np.testing.assert_array_equal(beside["faces"], mesh.faces)
        for name in ATTRIBUTES:
            np.testing.assert_array_equal(beside[name], mesh.vertex_attributes[name])
        # the i-th triangle of the file is faces[i] of the npz
        np.testing.assert_allclose(back.triangles, beside["vertices"][beside["faces"]], rtol=1e-6, atol=1e-6)


def test_export_names_the_folder_when_it_cannot(tmp_path, run_folder):
    with pytest.raises(ValueError, match=r"cannot export the meshes of .*run as 'vtk'.*\('ply', 'obj', 'stl'\)"):
        export_meshes(run_folder, "vtk")
    with pytest.raises(FileNotFoundError, match="nowhere: no such run folder"):
        export_meshes(tmp_path / "nowhere", "ply")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty.meshes holds no step_\*.ply meshes"):
        export_meshes(empty, "ply")
    with pytest.raises(ValueError, match="the run's own meshes folder"):
        export_meshes(run_folder, "ply", run_folder / "meshes")
