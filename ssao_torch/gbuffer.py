"""The G-buffer: what the rasterizer writes and every later stage reads."""
from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np
import torch

from ._checks import check_shape
from .camera import Camera

__all__ = ["GBuffer", "mesh_fingerprint"]

_FP_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
# entries per checksum block: the block's temporaries (512 KiB) stay in cache and below glibc's
# mmap threshold (a million faces: ~55 ms on one core)
_FP_BLOCK = 1 << 16
_FP_IDX = np.arange(_FP_BLOCK, dtype=np.int64)
_FP_W1 = (_FP_IDX * 40503 + 17) % 1048573 + 1
_FP_W2 = (_FP_IDX * 65599 + 52) % 1048571 + 1


def _checksum(x: np.ndarray) -> tuple[int, int]:
    """Two exact sums over a 1-D uint32 array: each 16-bit half of a value times a 20-bit weight
    that depends on the position in its block, each block's sums times ``2k + 1`` (block ``k``).
    numpy integer dots (terms < 2³⁶, no overflow per block) and Python ints: exact, single
    threaded, and the same for a mesh on any device."""
    s1 = s2 = 0
    for k, lo in enumerate(range(0, x.size, _FP_BLOCK)):
        v = x[lo:lo + _FP_BLOCK].astype(np.int64)
        n = v.size
        lo16, hi16 = v & 0xFFFF, v >> 16
        a, b = _FP_W1[:n], _FP_W2[:n]
        s1 += (2 * k + 1) * (int(np.dot(lo16, a)) + int(np.dot(hi16, b)))
        s2 += (2 * k + 1) * (int(np.dot(lo16, b)) + int(np.dot(hi16, a)))
    return s1, s2


def mesh_fingerprint(mesh) -> str:
    """A cheap identity of a mesh's geometry: ``"V=<vertices>,F=<faces>,<16 hex digits>"``.

    The digits are exact integer checksums of every vertex coordinate (its float32 bit pattern,
    so a float64 mesh and its float32 copy agree) and every face index, weighted by position:
    any edited coordinate or index, or a reordering, changes them (up to hash collisions). It is
    computed on the CPU (a CUDA mesh is copied once), about 55 ms for a million faces, and cached
    per :class:`~ssao_torch.mesh.Mesh` object until its ``vertices``/``faces`` tensors are replaced
    or modified in place (their version counters). :func:`~ssao_torch.raster.rasterize` stores it
    in :attr:`GBuffer.mesh_fingerprint`; :func:`~ssao_torch.reference.reference_ao` compares it
    with the mesh it is given.
    """
    v, f = mesh.vertices, mesh.faces
    stamp = (v.data_ptr(), v._version, tuple(v.shape), v.dtype, f.data_ptr(), f._version, tuple(f.shape))
    try:
        hit = _FP_CACHE.get(mesh)
    except TypeError:  # not weak-referenceable
        hit = None
    if hit is not None and hit[0] == stamp:
        return hit[1]
    vb = v.detach().to(device="cpu", dtype=torch.float32).contiguous().numpy().view(np.uint32).reshape(-1)
    fb = f.detach().to(device="cpu", dtype=torch.int64).contiguous().numpy().view(np.uint32).reshape(-1)
    mix = 0
    for s_ in _checksum(vb) + _checksum(fb):
        mix = (mix * 0x100000001B3 + s_) % (1 << 64)
    fp = f"V={v.shape[0]},F={f.shape[0]},{mix:016x}"
    try:
        _FP_CACHE[mesh] = (stamp, fp)
    except TypeError:
        pass
    return fp


def check_visibility(face_id, bary, mask, prefix: str) -> tuple[int, int, int]:
    """Check the visibility fields shared by :class:`GBuffer` and :class:`~ssao_torch.raster.Fragments`.

    ``face_id`` ``(B, 1, H, W)`` integer (not bool), ``bary`` ``(B, 3, H, W)`` floating, ``mask``
    ``(B, 1, H, W)`` bool; errors name ``<prefix>.<field>``. Shapes and dtypes only (no host
    sync). Returns ``(B, H, W)``.
    """
    d = check_shape(face_id, f"{prefix}.face_id", ("B", 1, "H", "W"), floating=False)
    if face_id.dtype == torch.bool:
        raise TypeError(f"{prefix}.face_id: expected an integer tensor, got dtype {face_id.dtype}")
    B, H, W = d["B"], d["H"], d["W"]
    check_shape(bary, f"{prefix}.bary", (B, 3, H, W), floating=True)
    check_shape(mask, f"{prefix}.mask", (B, 1, H, W))
    if mask.dtype != torch.bool:
        raise TypeError(f"{prefix}.mask: expected a bool tensor, got dtype {mask.dtype}")
    return B, H, W


@dataclass(frozen=True, eq=False)
class GBuffer:
    """Per-pixel surface data for B views of H×W pixels (NCHW, row 0 = top).

    All float fields are in **view space** (OpenGL: camera at the origin looking down −Z).
    Background pixels hold the documented background value, never NaN.

    Attributes:
        position: ``(B, 3, H, W)`` view-space position of the nearest surface; background 0.
        normal: ``(B, 3, H, W)`` unit view-space normal, two-sided (flipped to face the camera:
            ``dot(normal, position) <= 0``); background 0.
        depth: ``(B, 1, H, W)`` linear view depth ``−position.z`` (> 0 on covered pixels); background 0.
        mask: ``(B, 1, H, W)`` bool, True where a triangle covers the pixel centre.
        face_id: ``(B, 1, H, W)`` int64 index into ``mesh.faces``; background −1.
        bary: ``(B, 3, H, W)`` perspective-correct barycentrics of the pixel centre w.r.t. the
            face's vertices (sum to 1); background 0.
        albedo: optional ``(B, 3, H, W)`` linear RGB in [0, 1]; background 0. Present when the mesh
            has colours.
        camera: optional :class:`~ssao_torch.camera.Camera` the buffer was rendered with (its
            ``view`` maps world → this view space; its ``proj`` is what SSAO projects with).
        mesh_fingerprint: optional ``str`` identity of the mesh the buffer was rasterized from
            (:func:`mesh_fingerprint`: vertex count, face count and a checksum), set by
            :func:`~ssao_torch.raster.rasterize` and
            :func:`~ssao_torch.reference.embree_gbuffer`; ``face_id``/``bary`` only make sense
            with that mesh, so :func:`~ssao_torch.reference.reference_ao` refuses another one.
            ``None`` (a buffer built by hand) is not checked. Kept by indexing and :meth:`to`;
            :meth:`cat` keeps it when all parts agree, else ``None``.
    """

    position: torch.Tensor
    normal: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    face_id: torch.Tensor
    bary: torch.Tensor
    albedo: torch.Tensor | None = None
    camera: "Camera | None" = None
    mesh_fingerprint: str | None = None

    def __post_init__(self):
        fp = self.mesh_fingerprint
        if fp is not None and not isinstance(fp, str):
            raise TypeError(f"mesh_fingerprint: expected a str (see ssao_torch.gbuffer.mesh_fingerprint) or None, "
                            f"got {type(fp).__name__}")

    @property
    def batch_size(self) -> int:
        return self.position.shape[0]

    @property
    def height(self) -> int:
        return self.position.shape[2]

    @property
    def width(self) -> int:
        return self.position.shape[3]

    def __getitem__(self, idx) -> "GBuffer":
        """A sub-batch of views (always keeps the batch dimension)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        return GBuffer(**{f.name: (getattr(self, f.name) if f.name in _NOT_BATCHED or getattr(self, f.name) is None
                                   else getattr(self, f.name)[idx])
                          for f in fields(self)})  # Camera supports the same indexing

    @staticmethod
    def cat(buffers: "list[GBuffer]") -> "GBuffer":
        """Concatenate G-buffers of the same size along the batch dimension."""
        if not buffers:
            raise ValueError("buffers: expected a non-empty list")
        out = {}
        for f in fields(GBuffer):
            vals = [getattr(b, f.name) for b in buffers]
            if f.name == "mesh_fingerprint":
                out[f.name] = vals[0] if all(v == vals[0] for v in vals) else None
            elif any(v is None for v in vals):
                out[f.name] = None
            else:
                out[f.name] = Camera.cat(vals) if f.name == "camera" else torch.cat(vals)
        return GBuffer(**out)

    def to(self, device=None, dtype=None) -> "GBuffer":
        """A copy on ``device``; ``dtype`` (if given) casts the float fields and the camera."""
        def f(t):
            if t is None or isinstance(t, str):
                return t
            if isinstance(t, Camera):
                return t.to(device=device, dtype=dtype)
            return t.to(device=device, dtype=dtype) if t.is_floating_point() else t.to(device=device)

        return GBuffer(**{fl.name: f(getattr(self, fl.name)) for fl in fields(self)})


_NOT_BATCHED = ("mesh_fingerprint",)


def unpack_gbuffer(gbuffer: GBuffer, normal, proj, mask):
    """The estimators' ``f(gbuffer, ...)`` form → ``(position, normal, proj, mask)``: the G-buffer's
    ``position (B, 3, H, W)`` and ``normal``, ``proj`` = the given one or the G-buffer camera's
    ``(B, 4, 4)``, ``mask`` = the given one or the G-buffer's. ``normal`` must be ``None`` (the
    G-buffer's is used); ValueError naming ``normal`` / ``proj`` otherwise."""
    if normal is not None:
        raise ValueError("normal: expected None when a GBuffer is given (its normal is used)")
    if proj is None:
        if gbuffer.camera is None:
            raise ValueError("proj: expected a projection matrix, got None and a GBuffer without a camera")
        proj = gbuffer.camera.proj
    return gbuffer.position, gbuffer.normal, proj, (gbuffer.mask if mask is None else mask)
