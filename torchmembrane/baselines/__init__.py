"""Reference methods to compare the box-spline membrane against (not used by the model).

    cotangent   discrete Willmore energy of a triangle mesh with the cotangent Laplacian
"""
from .cotangent import (
    BOUNDARY_MODES,
    VERTEX_AREAS,
    GridMesh,
    cotangent_laplacian,
    grid_mesh,
    grid_vertices,
    mean_curvature_normals,
    mesh_area,
    vertex_areas,
    willmore_density,
    willmore_energy,
)

__all__ = [
    "BOUNDARY_MODES",
    "VERTEX_AREAS",
    "GridMesh",
    "cotangent_laplacian",
    "grid_mesh",
    "grid_vertices",
    "mean_curvature_normals",
    "mesh_area",
    "vertex_areas",
    "willmore_density",
    "willmore_energy",
]
