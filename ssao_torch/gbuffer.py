"""The G-buffer: what the rasterizer writes and every later stage reads."""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from .camera import Camera

__all__ = ["GBuffer"]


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
    """

    position: torch.Tensor
    normal: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    face_id: torch.Tensor
    bary: torch.Tensor
    albedo: torch.Tensor | None = None
    camera: "Camera | None" = None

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
        return GBuffer(**{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name)[idx])
                          for f in fields(self)})  # Camera supports the same indexing

    @staticmethod
    def cat(buffers: "list[GBuffer]") -> "GBuffer":
        """Concatenate G-buffers of the same size along the batch dimension."""
        if not buffers:
            raise ValueError("buffers: expected a non-empty list")
        out = {}
        for f in fields(GBuffer):
            vals = [getattr(b, f.name) for b in buffers]
            if any(v is None for v in vals):
                out[f.name] = None
            else:
                out[f.name] = Camera.cat(vals) if f.name == "camera" else torch.cat(vals)
        return GBuffer(**out)

    def to(self, device=None, dtype=None) -> "GBuffer":
        """A copy on ``device``; ``dtype`` (if given) casts the float fields and the camera."""
        def f(t):
            if t is None:
                return None
            if isinstance(t, Camera):
                return t.to(device=device, dtype=dtype)
            return t.to(device=device, dtype=dtype) if t.is_floating_point() else t.to(device=device)

        return GBuffer(**{fl.name: f(getattr(self, fl.name)) for fl in fields(self)})
