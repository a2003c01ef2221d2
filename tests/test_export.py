"""Meshes exported with trimesh and loaded back."""
import numpy as np
import torch
import trimesh

from torchmembrane.surfaces import Hairpin
import torchmembrane as tm


def test_ply_round_trip_keeps_vertices_faces_and_curvature(tmp_path):
    hp = Hairpin()
    mem = tm.Membrane.fit(hp.fn, 5, 17, hp.L1, hp.L2, q=2)
    mesh = mem.to_trimesh()
    assert mesh.vertices.shape == ((4 * 2 + 1) * (16 * 2 + 1), 3)
    assert mesh.faces.shape == (2 * 8 * 32, 3)
    path = tmp_path / "hairpin.ply"
    mesh.export(path)
    back = trimesh.load(path, process=False)
    np.testing.assert_allclose(back.vertices, mesh.vertices, rtol=1e-6)  # PLY stores float32 vertices
    np.testing.assert_array_equal(back.faces, mesh.faces)
    h = back.metadata["_ply_raw"]["vertex"]["data"]["mean_curvature"]
    np.testing.assert_allclose(h.reshape(-1), mesh.vertex_attributes["mean_curvature"], rtol=1e-6, atol=1e-12)


def test_mesh_faces_point_out_of_the_cell_and_area_matches():
    hp = Hairpin()
    mem = tm.Membrane.fit(hp.fn, 9, 33, hp.L1, hp.L2, q=4)
    mesh = mem.to_trimesh()
    # face normals agree with the spline's outward normal at the face centroids
    attrs = mesh.vertex_attributes
    centroids = np.stack([attrs["s1"][mesh.faces].mean(1), attrs["s2"][mesh.faces].mean(1)], -1)
    geo = mem.evaluate(torch.as_tensor(centroids))
    cos = (mesh.face_normals * geo.normals.detach().numpy()).sum(-1)
    assert cos.min() > 0.99
    assert abs(mesh.area / hp.area - 1) < 1e-3
    # the seam is open: tiling in x by x_max closes it
    left = mesh.vertices[mesh.vertex_attributes["s1"] == 0.0]
    right = mesh.vertices[mesh.vertex_attributes["s1"] == hp.L1]
    np.testing.assert_allclose(right - left, np.tile([hp.L1, 0.0, 0.0], (len(left), 1)), atol=1e-9)
