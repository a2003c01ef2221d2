"""Meshes with their vertex attributes: the run's PLY writer and the export of a run folder.

A run writes ``meshes/step_XXXXXX.ply`` (:func:`write_ply` of ``Membrane.to_trimesh()``):
binary little-endian PLY whose vertex element holds, besides the positions x, y, z in nm,
one scalar property per vertex attribute of the mesh:

    mean_curvature      H (1/nm), > 0 where the membrane bulges out of the cell
    gaussian_curvature  K (1/nm^2)
    k1, k2              principal curvatures (1/nm)
    area_element        sqrt(det a), the area per unit parameter area
    s1, s2              parameter coordinates of the vertex (nm)

Positions and attributes are written in the dtype asked for (float64 by default, so a
float64 run loses nothing; trimesh's own PLY export always writes float32 positions).
Read them back with :func:`read_ply`, which returns a ``trimesh.Trimesh`` whose
``vertex_attributes`` hold the properties, or with trimesh alone::

    raw = trimesh.load(path, process=False).metadata["_ply_raw"]["vertex"]["data"]
    raw["mean_curvature"]          # (V,) numpy array, in vertex order

:func:`export_meshes` converts every mesh of a run folder (``torchmembrane export``).
"""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np

from .checkpoint import write_bytes_atomic

#: formats :func:`export_meshes` writes
FORMATS = ("ply", "obj", "stl")

#: numpy kinds and sizes -> PLY scalar type names
_PLY_TYPES = {
    ("f", 4): "float", ("f", 8): "double",
    ("i", 1): "char", ("i", 2): "short", ("i", 4): "int",
    ("u", 1): "uchar", ("u", 2): "ushort", ("u", 4): "uint",
}
#: vertex properties of the PLY standard that are not attributes (positions, normals, colours, uv)
_STANDARD = frozenset({"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha", "s", "t"})


def _numpy_dtype(dtype) -> np.dtype | None:
    """A numpy float dtype from a torch or numpy dtype (or a name); None stays None."""
    if dtype is None:
        return None
    name = str(dtype).removeprefix("torch.")
    out = np.dtype(name)
    if out not in (np.float32, np.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    return out


def write_ply(mesh, path: str | Path, *, dtype=None) -> Path:
    """Write ``mesh`` (a ``trimesh.Trimesh``) as binary PLY with its vertex attributes.

    Args:
        mesh: the mesh; every entry of ``mesh.vertex_attributes`` must be a numeric
            (V,) array and becomes a vertex property of the same name.
        path: where to write; the file is written atomically (temporary file and rename).
        dtype: of the positions and of the floating attributes (torch or numpy float32
            or float64); None keeps the mesh's (float64 positions: trimesh stores them so).
            Pass the membrane's dtype to write a float32 run in float32.

    Returns:
        The path.
    """
    path = Path(path)
    want = _numpy_dtype(dtype)
    vertices = np.asarray(mesh.vertices)  # (V, 3)
    faces = np.asarray(mesh.faces)  # (F, 3)
    position = want or vertices.dtype
    columns = [(axis, vertices[:, i].astype(position)) for i, axis in enumerate("xyz")]
    for name, values in getattr(mesh, "vertex_attributes", {}).items():
        values = np.asarray(values)
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name) or name in _STANDARD:
            raise ValueError(f"vertex attribute {name!r} cannot be a PLY property name")
        if values.shape != (len(vertices),):
            raise ValueError(f"vertex attribute {name!r} must have shape ({len(vertices)},), got {values.shape}")
        if values.dtype == np.bool_:
            values = values.astype(np.uint8)
        elif values.dtype.kind == "f" and want is not None:
            values = values.astype(want)
        elif values.dtype.kind == "i" and values.dtype.itemsize == 8:
            values = values.astype(np.int32)  # PLY has no 64-bit integers
        columns.append((name, values))
    header = ["ply", "format binary_little_endian 1.0", "comment torchmembrane", f"element vertex {len(vertices)}"]
    fields = []
    for name, values in columns:
        kind = _PLY_TYPES.get((values.dtype.kind, values.dtype.itemsize))
        if kind is None:
            raise ValueError(f"vertex attribute {name!r} has dtype {values.dtype}, which PLY cannot hold")
        header.append(f"property {kind} {name}")
        fields.append((name, values.dtype.newbyteorder("<")))
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    packed = np.empty(len(vertices), dtype=fields)
    for name, values in columns:
        packed[name] = values
    face_data = np.empty(len(faces), dtype=[("count", "u1"), ("index", "<i4", (3,))])
    face_data["count"] = 3
    face_data["index"] = faces
    data = ("\n".join(header) + "\n").encode("ascii") + packed.tobytes() + face_data.tobytes()
    write_bytes_atomic(path, data, f".{path.name}.")
    return path


def read_ply(path: str | Path):
    """A ``trimesh.Trimesh`` from a PLY file, with its vertex attributes in ``vertex_attributes``.

    Positions keep the file's precision (float64 if written so); vertex order and faces
    are as in the file (``process=False``).  Every vertex property other than the PLY
    standard ones (x, y, z, normals, colours, uv) becomes an attribute.
    """
    import trimesh

    mesh = trimesh.load(Path(path), process=False, force="mesh")
    raw = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is not None and raw.dtype.names:
        for name in raw.dtype.names:
            if name not in _STANDARD and raw[name].ndim == 1:
                mesh.vertex_attributes[name] = np.array(raw[name])
    return mesh


def export_meshes(folder: str | Path, fmt: str, target: str | Path | None = None) -> list[Path]:
    """Convert every ``meshes/step_*.ply`` of a run folder to ``fmt``, in step order.

    ``ply`` keeps everything: the files are copied as written, vertex attributes and
    precision included (see the module docstring for reading them).  ``obj`` and ``stl``
    cannot hold per-vertex scalars, so each ``step_XXXXXX.obj``/``.stl`` gets a
    ``step_XXXXXX.npz`` beside it (``numpy.load``) with ``vertices`` (V, 3), ``faces``
    (F, 3) and one (V,) array per attribute (``mean_curvature``, ``k1``, ...), indexed
    like the vertices.  The OBJ keeps that vertex order; an STL stores triangles only,
    and its i-th triangle is ``faces[i]`` of the npz.

    Args:
        folder: the run folder.
        fmt: ``"ply"``, ``"obj"`` or ``"stl"``.
        target: the output folder (created if missing); default ``folder/export``.
            Files of the same name there are replaced.

    Returns:
        The mesh files written (without the npz files), in step order.

    Raises:
        ValueError: for an unknown format, or a target that is the run's meshes folder.
        FileNotFoundError: if the folder does not exist or holds no meshes.
    """
    folder = Path(folder)
    if fmt not in FORMATS:
        raise ValueError(f"cannot export the meshes of {folder} as {fmt!r}: the format must be one of {FORMATS}")
    if not folder.is_dir():
        raise FileNotFoundError(f"cannot export the meshes of {folder}: no such run folder")
    source = folder / "meshes"
    meshes = sorted(source.glob("step_*.ply"))
    if not meshes:
        raise FileNotFoundError(f"cannot export the meshes of {folder}: {source} holds no step_*.ply meshes")
    target = folder / "export" if target is None else Path(target)
    if target.resolve() == source.resolve():
        raise ValueError(f"the export target {target} is the run's own meshes folder; choose another")
    target.mkdir(parents=True, exist_ok=True)
    written = []
    for path in meshes:
        out = target / f"{path.stem}.{fmt}"
        if fmt == "ply":
            shutil.copyfile(path, out)
        else:
            mesh = read_ply(path)
            attributes = dict(mesh.vertex_attributes)
            clash = {"vertices", "faces"} & attributes.keys()
            if clash:
                raise ValueError(f"{path} has vertex attributes named {sorted(clash)}, which the npz uses itself")
            mesh.export(out, file_type=fmt)
            np.savez(target / f"{path.stem}.npz", vertices=np.asarray(mesh.vertices),
                     faces=np.asarray(mesh.faces), **attributes)
        written.append(out)
    return written
