"""Triangle meshes: loading through trimesh, a ground-plane helper, merging."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from ._checks import check_shape, check_tensor

__all__ = ["Mesh", "load_mesh", "ground_plane", "merge_meshes"]


@dataclass(frozen=True, eq=False)
class Mesh:
    """An indexed triangle mesh in world space.

    Attributes:
        vertices: ``(V, 3)`` float positions (world units).
        faces: ``(F, 3)`` int64 vertex indices (winding is not relied on: normals are two-sided).
        vertex_normals: optional ``(V, 3)`` float unit normals (shading normals).
        vertex_colors: optional ``(V, 3)`` float linear RGB in [0, 1].
        face_colors: optional ``(F, 3)`` float linear RGB in [0, 1] (wins over vertex colours).
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    vertex_normals: torch.Tensor | None = None
    vertex_colors: torch.Tensor | None = None
    face_colors: torch.Tensor | None = None

    def __post_init__(self):
        V = check_shape(self.vertices, "vertices", ("V", 3), floating=True)["V"]
        F = check_shape(self.faces, "faces", ("F", 3), floating=False)["F"]
        if self.faces.dtype != torch.int64:
            object.__setattr__(self, "faces", self.faces.long())
        if V == 0 or F == 0:
            raise ValueError(f"vertices/faces: expected a non-empty mesh, got V={V}, F={F}")
        if int(self.faces.min()) < 0 or int(self.faces.max()) >= V:
            raise ValueError(f"faces: expected indices in [0, {V}), got range [{int(self.faces.min())}, {int(self.faces.max())}]")
        if not bool(torch.isfinite(self.vertices).all()):
            raise ValueError("vertices: expected finite positions")
        for name, n in (("vertex_normals", V), ("vertex_colors", V), ("face_colors", F)):
            t = getattr(self, name)
            if t is not None:
                check_shape(t, name, (n, 3), floating=True)

    @property
    def num_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    @property
    def has_colors(self) -> bool:
        return self.vertex_colors is not None or self.face_colors is not None

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def bounds(self) -> torch.Tensor:
        """``(2, 3)`` axis-aligned bounding box: row 0 min, row 1 max."""
        return torch.stack((self.vertices.amin(0), self.vertices.amax(0)))

    def diagonal(self) -> float:
        """Length of the bounding-box diagonal (world units)."""
        b = self.bounds()
        return float((b[1] - b[0]).norm())

    def to(self, device=None, dtype=None) -> "Mesh":
        f = lambda t: None if t is None else t.to(device=device, dtype=dtype)
        return Mesh(self.vertices.to(device=device, dtype=dtype), self.faces.to(device=device),
                    f(self.vertex_normals), f(self.vertex_colors), f(self.face_colors))

    def face_normals(self) -> torch.Tensor:
        """``(F, 3)`` unit geometric normals by the stored winding (zero for degenerate faces)."""
        v = self.vertices[self.faces]
        n = torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-30)

    def to_trimesh(self):
        import trimesh
        return trimesh.Trimesh(self.vertices.detach().cpu().double().numpy(), self.faces.cpu().numpy(), process=False)

    def content_hash(self) -> str:
        """A SHA-256 of vertices and faces (used as a cache key by the reference)."""
        import hashlib
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.vertices.detach().cpu().to(torch.float64).numpy()).tobytes())
        h.update(np.ascontiguousarray(self.faces.cpu().numpy()).tobytes())
        return h.hexdigest()


def check_mesh(mesh, name: str = "mesh") -> Mesh:
    """Raise ``TypeError`` (naming ``name``) unless ``mesh`` is a :class:`Mesh`; return it."""
    if not isinstance(mesh, Mesh):
        raise TypeError(f"{name}: expected a ssao_torch.Mesh, got {type(mesh).__name__}")
    return mesh


def load_mesh(path, *, vertex_normals: bool = False, dtype=torch.float32, device=None) -> Mesh:
    """Load a mesh file through trimesh (OBJ, PLY, STL, GLB/GLTF, ...).

    A file holding a scene of many objects is flattened with each node's transform applied.
    Faces are kept as stored (no merging, no re-ordering).

    Args:
        path: file path.
        vertex_normals: also return trimesh's area-weighted vertex normals (for shading normals).
        dtype, device: of the returned tensors.

    Raises:
        FileNotFoundError: the path does not exist.
        ValueError: the file could not be read as a mesh, or holds no triangles.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path: mesh file not found: {path!r}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types
        raise ValueError(f"path: could not read a mesh from {path!r}: {type(e).__name__}: {e}") from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if loaded.geometry else []
        if not geoms:
            raise ValueError(f"path: {path!r} holds no triangle geometry")
        tm = trimesh.util.concatenate(geoms)
    elif isinstance(loaded, trimesh.Trimesh):
        tm = loaded
    else:
        raise ValueError(f"path: {path!r} holds no triangle mesh (got {type(loaded).__name__})")
    if len(tm.faces) == 0 or len(tm.vertices) == 0:
        raise ValueError(f"path: {path!r} holds an empty mesh (V={len(tm.vertices)}, F={len(tm.faces)})")
    verts = torch.as_tensor(np.asarray(tm.vertices), dtype=dtype, device=device)
    faces = torch.as_tensor(np.asarray(tm.faces), dtype=torch.int64, device=device)
    vn = None
    if vertex_normals:
        vn = torch.as_tensor(np.array(tm.vertex_normals), dtype=dtype, device=device)
    vc = None
    if getattr(tm.visual, "kind", None) == "vertex":
        c = np.asarray(tm.visual.vertex_colors)[:, :3] / 255.0
        vc = torch.as_tensor(c, dtype=dtype, device=device)
    return Mesh(verts, faces, vertex_normals=vn, vertex_colors=vc)


def ground_plane(mesh: Mesh, height: float, *, axis: str = "y", extent: float = 4.0) -> Mesh:
    """A two-triangle ground plane under a single object, as its own :class:`Mesh`.

    Args:
        mesh: the object; the plane is centred under its bounding box.
        height: the plane's coordinate along ``axis`` (the object's lowest point, as listed in
            the scenes README).
        axis: the up axis, ``"x"``, ``"y"`` or ``"z"``.
        extent: half-size of the square plane as a multiple of the bounding-box diagonal.
    """
    if axis not in ("x", "y", "z"):
        raise ValueError(f"axis: expected 'x', 'y' or 'z', got {axis!r}")
    if not extent > 0:
        raise ValueError(f"extent: expected > 0, got {extent}")
    up = "xyz".index(axis)
    a, b = [k for k in range(3) if k != up]
    bb = mesh.bounds()
    c = 0.5 * (bb[0] + bb[1])
    r = extent * mesh.diagonal()
    v = torch.zeros(4, 3, dtype=mesh.vertices.dtype, device=mesh.device)
    v[:, up] = height
    v[:, a] = c[a] + torch.tensor([-r, r, r, -r], dtype=v.dtype, device=v.device)
    v[:, b] = c[b] + torch.tensor([-r, -r, r, r], dtype=v.dtype, device=v.device)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]], dtype=torch.int64, device=mesh.device)
    return Mesh(v, f)


def merge_meshes(meshes: list[Mesh]) -> Mesh:
    """Concatenate meshes into one (indices offset; optional attributes kept only if all have them)."""
    if not meshes:
        raise ValueError("meshes: expected a non-empty list")
    for i, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise TypeError(f"meshes[{i}]: expected a Mesh, got {type(m).__name__}")
    offs, o = [], 0
    for m in meshes:
        offs.append(o)
        o += m.num_vertices
    verts = torch.cat([m.vertices for m in meshes])
    faces = torch.cat([m.faces + off for m, off in zip(meshes, offs)])

    def cat_opt(name):
        ts = [getattr(m, name) for m in meshes]
        return torch.cat(ts) if all(t is not None for t in ts) else None

    return Mesh(verts, faces, cat_opt("vertex_normals"), cat_opt("vertex_colors"), cat_opt("face_colors"))
