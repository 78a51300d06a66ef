"""Bundled real scenes and scene files (mesh + ground + suggested cameras).

A scene file is TOML::

    name = "sponza"                # optional, default the file's stem; a file-name stem (no "/", "..")
    mesh = "sponza_dabrovic.ply"   # relative to the scene file, or absolute
    kind = "interior"              # or "object"
    scale = 16.56                  # length that reference distances are quoted against
    near = 0.05                    # camera clip distances (world units)
    far = 100.0
    [ground]                       # optional: a plane under a single object
    axis = "y"
    height = 0.0334
    extent = 4.0
    [material]                     # optional: per-face albedo (linear RGB) -> GBuffer.albedo
    albedo = [0.8, 0.8, 0.8]       # default for faces no group names
    ground_albedo = 0.5            # the ground plane's faces
    [[material.groups]]            # faces start:stop (merged meshes keep their face order)
    faces = [0, 100]
    albedo = [0.7, 0.2, 0.2]
    [[cameras]]                    # one table per view
    eye = [x, y, z]
    target = [x, y, z]
    up = [x, y, z]
    fov_y = 60.0                   # degrees, vertical

The bundled scenes live in ``ssao_torch/data/scenes`` (see ``ATTRIBUTION.md`` there):
``sponza``, ``bunny``, ``cornell_box``, ``living_room``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from ._io import check_stem, read_toml
from .camera import Camera
from .mesh import Mesh, ground_plane, load_mesh, merge_meshes

__all__ = ["Scene", "CameraSpec", "load_scene", "bundled_scenes", "material_face_colors", "SCENE_DIR"]

SCENE_DIR = Path(__file__).parent / "data" / "scenes"

_TOP_KEYS = {"name", "mesh", "kind", "scale", "near", "far", "ground", "cameras", "material"}
_MATERIAL_KEYS = {"albedo", "ground_albedo", "groups"}
_CAM_KEYS = {"eye", "target", "up", "fov_y"}
_GROUND_KEYS = {"axis", "height", "extent"}


@dataclass(frozen=True)
class CameraSpec:
    """One view: eye/target/up in world space, vertical fov in degrees."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov_y: float


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene: the (merged) mesh, its views and its reference length ``scale``."""

    name: str
    mesh: Mesh
    cameras: tuple[CameraSpec, ...]
    scale: float
    near: float
    far: float
    kind: str
    path: Path

    def camera(self, width: int, height: int, views=None, *, dtype=torch.float32, device=None) -> Camera:
        """A batched :class:`Camera` of the selected views (indices; default all)."""
        idx = range(len(self.cameras)) if views is None else views
        specs = []
        for i in idx:
            if not (0 <= i < len(self.cameras)):
                raise ValueError(f"views: index {i} out of range for scene {self.name!r} with {len(self.cameras)} cameras")
            specs.append(self.cameras[i])
        if not specs:
            raise ValueError("views: expected at least one view")
        t = lambda k: torch.tensor([getattr(s, k) for s in specs], dtype=torch.float64)
        return Camera.look_at(t("eye"), t("target"), t("up"), t("fov_y"), width, height,
                              near=self.near, far=self.far, dtype=dtype, device=device)


def bundled_scenes() -> list[str]:
    """Names of the scenes shipped with the package."""
    return sorted(p.stem for p in SCENE_DIR.glob("*.toml"))


def _resolve(name_or_path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.is_file():
        return p
    name = str(name_or_path)
    # a bundled name is a bare stem: "../x" or "/abs/x" never reach outside SCENE_DIR
    if name in bundled_scenes():
        return SCENE_DIR / f"{name}.toml"
    raise FileNotFoundError(f"scene: {str(name_or_path)!r} is neither a scene file nor a bundled scene "
                            f"(bundled: {bundled_scenes()})")


def _float_list(v, key: str, n: int = 3) -> tuple[float, ...]:
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         and math.isfinite(x) for x in v)):
        raise ValueError(f"{key}: expected a list of {n} finite numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _number(v, key: str, *, positive: bool = True, below: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{key}: expected a number, got {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"{key}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise ValueError(f"{key}: expected > 0, got {v!r}")
    if below is not None and not v < below:
        raise ValueError(f"{key}: expected < {below}, got {v!r}")
    return float(v)


def material_face_colors(num_faces: int, default=0.8, groups=None, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Per-face albedo ``(F, 3)`` from a scene config's materials (for ``Mesh.face_colors``).

    Args:
        num_faces: ``F``, the mesh's face count.
        default: linear RGB in [0, 1] (float or 3 numbers) of faces no group names.
        groups: optional sequence of ``(start, stop, rgb)`` (or dicts ``{"faces": [start, stop],
            "albedo": [r, g, b]}``, the TOML form): faces ``start:stop`` get ``rgb``; later groups win.
            Merged meshes keep their faces in order, so an object's faces are one such range.

    Returns:
        ``(F, 3)`` linear RGB; the rasterizer turns it into ``GBuffer.albedo``.

    >>> material_face_colors(4, 0.5, [(1, 3, (1.0, 0.0, 0.0))]).tolist()
    [[0.5, 0.5, 0.5], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 0.5, 0.5]]
    """
    if isinstance(num_faces, bool) or not isinstance(num_faces, int) or num_faces < 1:
        raise ValueError(f"num_faces: expected an int >= 1, got {num_faces!r}")

    def rgb(v, name):
        t = torch.as_tensor(v, dtype=torch.float64)
        if t.dim() == 0:
            t = t.expand(3)
        if tuple(t.shape) != (3,) or not bool(torch.isfinite(t).all()) or bool(((t < 0) | (t > 1)).any()):
            raise ValueError(f"{name}: expected linear RGB in [0, 1] (a float or 3 numbers), got {t.tolist()}")
        return t

    out = rgb(default, "default").expand(num_faces, 3).clone()
    for k, g in enumerate(groups or ()):
        if isinstance(g, dict):
            if set(g) != {"faces", "albedo"} or len(g["faces"]) != 2:
                raise ValueError(f"groups[{k}]: expected keys 'faces' = [start, stop] and 'albedo', got {g!r}")
            start, stop, c = g["faces"][0], g["faces"][1], g["albedo"]
        else:
            start, stop, c = g
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in (start, stop)) or not (
                0 <= start < stop <= num_faces):
            raise ValueError(f"groups[{k}]: expected face range 0 <= start < stop <= {num_faces}, got {start}:{stop}")
        out[start:stop] = rgb(c, f"groups[{k}].albedo")
    return out.to(dtype=dtype, device=device)


# ----------------------------------------------------------------------------------------- shading


_CACHE: dict[tuple[str, int, str], Scene] = {}


def load_scene(name_or_path, *, device=None) -> Scene:
    """Load a bundled scene by name (``"sponza"``) or a scene TOML file by path.

    Raises ``FileNotFoundError`` for an unknown scene and ``ValueError`` naming the file and the
    key for an invalid file (unknown keys, non-finite numbers, a ``name`` that is not a file-name
    stem, see :func:`ssao_torch._io.check_stem`: it goes into output file names). Scenes are
    cached per process (and per file modification time).
    """
    path = _resolve(name_or_path).resolve()
    key = (str(path), path.stat().st_mtime_ns, str(device))  # an edited file is read again
    if key in _CACHE:
        return _CACHE[key]
    cfg = read_toml(path, f"scene file {path}")
    where = f"scene file {path}"
    # the name goes into output file names: a stem, refused here rather than at every writer
    name = cfg.get("name", path.stem)
    if not isinstance(name, str):
        raise ValueError(f"{where}: name: expected a string, got {name!r}")
    check_stem(name, f"{where}: name")
    unknown = set(cfg) - _TOP_KEYS
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {sorted(unknown)}; expected {sorted(_TOP_KEYS)}")
    for k in ("mesh", "scale", "cameras"):
        if k not in cfg:
            raise ValueError(f"{where}: missing key {k!r}")
    for k in ("ground", "material"):
        if k in cfg and not isinstance(cfg[k], dict):
            raise ValueError(f"{where}: {k}: expected a [{k}] table, got {cfg[k]!r}")
    # the cheap checks first: a typo is reported before the mesh is read
    kind = cfg.get("kind", "object")
    if kind not in ("object", "interior"):
        raise ValueError(f"{where}: kind: expected 'object' or 'interior', got {kind!r}")
    scale = _number(cfg["scale"], f"{where}: scale")
    near, far = _number(cfg.get("near", 0.05), f"{where}: near"), _number(cfg.get("far", 100.0), f"{where}: far")
    if not near < far:
        raise ValueError(f"{where}: near/far: expected near < far, got near={near}, far={far}")
    cams = []
    if not isinstance(cfg["cameras"], list) or not cfg["cameras"]:
        raise ValueError(f"{where}: cameras: expected at least one [[cameras]] table")
    for i, c in enumerate(cfg["cameras"]):
        at = f"{where}: cameras[{i}]"
        if not isinstance(c, dict):
            raise ValueError(f"{at}: expected a [[cameras]] table, got {c!r}")
        bad = set(c) - _CAM_KEYS
        missing = _CAM_KEYS - set(c)
        if bad or missing:
            raise ValueError(f"{at}: unknown {sorted(bad)} / missing {sorted(missing)} keys")
        cams.append(CameraSpec(_float_list(c["eye"], f"{at}.eye"), _float_list(c["target"], f"{at}.target"),
                               _float_list(c["up"], f"{at}.up"), _number(c["fov_y"], f"{at}.fov_y", below=180.0)))
    if not isinstance(cfg["mesh"], str) or not cfg["mesh"]:
        raise ValueError(f"{where}: mesh: expected a mesh file path, got {cfg['mesh']!r}")
    mesh_path = Path(cfg["mesh"])
    if not mesh_path.is_absolute():
        mesh_path = path.parent / mesh_path
    try:
        mesh = load_mesh(mesh_path, device=device)
    except (FileNotFoundError, ValueError) as e:
        raise type(e)(f"{where}: mesh: {e}") from e
    if "ground" in cfg:
        g = cfg["ground"]
        bad = set(g) - _GROUND_KEYS
        if bad:
            raise ValueError(f"{where}: unknown key(s) in [ground]: {sorted(bad)}; expected {sorted(_GROUND_KEYS)}")
        try:
            plane = ground_plane(mesh, _number(g.get("height"), "ground.height", positive=False),
                                 axis=g.get("axis", "y"), extent=_number(g.get("extent", 4.0), "ground.extent"))
        except ValueError as e:
            raise ValueError(f"{where}: {e if str(e).startswith('ground.') else f'ground.{e}'}") from e
        mesh = merge_meshes([mesh, plane])
    if "material" in cfg:
        mat = cfg["material"]
        bad = set(mat) - _MATERIAL_KEYS
        if bad:
            raise ValueError(f"{where}: unknown key(s) in [material]: {sorted(bad)}; expected {sorted(_MATERIAL_KEYS)}")
        groups = mat.get("groups", [])
        if not isinstance(groups, list):
            raise ValueError(f"{where}: material.groups: expected a list of [[material.groups]] tables, got {groups!r}")
        groups = list(groups)
        if "ground" in cfg:  # the ground plane's two faces come last (merge order)
            groups.append((mesh.num_faces - 2, mesh.num_faces, mat.get("ground_albedo", mat.get("albedo", 0.8))))
        try:
            fc = material_face_colors(mesh.num_faces, mat.get("albedo", 0.8), groups,
                                      dtype=mesh.vertices.dtype, device=mesh.device)
        except (ValueError, TypeError) as e:
            raise ValueError(f"{where}: material.{e}") from e
        mesh = Mesh(mesh.vertices, mesh.faces, mesh.vertex_normals, mesh.vertex_colors, fc)
    scene = Scene(name=name, mesh=mesh, cameras=tuple(cams), scale=scale, near=near, far=far, kind=kind, path=path)
    _CACHE[key] = scene
    return scene
