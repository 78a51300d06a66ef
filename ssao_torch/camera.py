"""Batched pinhole cameras in the OpenGL convention (see :mod:`ssao_torch.conventions`)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ._checks import check_perspective, check_shape, check_tensor, perspective_rows
from .conventions import look_at_view, perspective

__all__ = ["Camera"]


def _vec3(x, name: str, dtype) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=dtype)
    if not t.is_floating_point():
        t = t.to(dtype)
    if t.dim() == 1:
        check_shape(t, name, (3,))
        t = t[None]
    else:
        check_shape(t, name, ("B", 3))
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got {t.tolist()}")
    return t


def _mat4(x, name: str) -> torch.Tensor:
    check_tensor(x, name)
    if x.dim() == 2:
        check_shape(x, name, (4, 4), floating=True)
        x = x[None]
    else:
        check_shape(x, name, ("B", 4, 4), floating=True)
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: expected finite values")
    return x


@dataclass(frozen=True, eq=False)
class Camera:
    """B pinhole cameras sharing one image size.

    Attributes:
        view: ``(B, 4, 4)`` world→view matrices (view space looks down −Z).
        proj: ``(B, 4, 4)`` OpenGL projection matrices (NDC z ∈ [−1, 1]).
        width, height: image size in pixels (W, H).

    Build from explicit matrices, ``Camera(view=V, proj=P, width=W, height=H)`` (``(4, 4)`` or
    ``(B, 4, 4)``; a single matrix is broadcast against a batch of the other), or with
    :meth:`look_at`.

    >>> cam = Camera.look_at(eye=(0., 0., 3.), target=(0., 0., 0.), up=(0., 1., 0.), fov_y=60., width=8, height=6)
    >>> cam.view.shape, cam.proj.shape, cam.batch_size
    (torch.Size([1, 4, 4]), torch.Size([1, 4, 4]), 1)
    """

    view: torch.Tensor
    proj: torch.Tensor
    width: int
    height: int

    def __post_init__(self):
        view = _mat4(self.view, "view")
        proj = _mat4(self.proj, "proj")
        if view.device != proj.device or view.dtype != proj.dtype:
            raise ValueError(f"proj: expected device/dtype {view.device}/{view.dtype} (as view), got {proj.device}/{proj.dtype}")
        if view.shape[0] != proj.shape[0]:
            if view.shape[0] == 1:
                view = view.expand(proj.shape[0], 4, 4)
            elif proj.shape[0] == 1:
                proj = proj.expand(view.shape[0], 4, 4)
            else:
                raise ValueError(f"proj: batch {proj.shape[0]} does not match view batch {view.shape[0]}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
            if v < 1:
                raise ValueError(f"{name}: expected >= 1, got {v}")
        object.__setattr__(self, "view", view.contiguous())
        object.__setattr__(self, "proj", proj.contiguous())

    @classmethod
    def look_at(cls, eye, target, up, fov_y, width: int, height: int, near: float = 0.05, far: float = 100.0,
                *, dtype=torch.float32, device=None) -> "Camera":
        """Cameras from eye/target/up and a vertical field of view.

        Args:
            eye, target, up: ``(3,)`` or ``(B, 3)`` world-space points / direction.
            fov_y: vertical field of view in degrees, in (0, 180); a float or ``(B,)``.
            width, height: image size in pixels.
            near, far: clip distances in world units, ``0 < near < far``.
        """
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
            if v < 1:
                raise ValueError(f"{name}: expected >= 1, got {v}")
        if not (0 < near < far):
            raise ValueError(f"near/far: expected 0 < near < far, got near={near}, far={far}")
        eye, target, up = (_vec3(v, n, dtype) for v, n in ((eye, "eye"), (target, "target"), (up, "up")))
        B = max(eye.shape[0], target.shape[0], up.shape[0])
        for t, n in ((eye, "eye"), (target, "target"), (up, "up")):
            if t.shape[0] not in (1, B):
                raise ValueError(f"{n}: batch {t.shape[0]} does not match batch {B}")
        eye, target, up = (t.expand(B, 3).to(device=device, dtype=dtype) for t in (eye, target, up))
        fov = torch.as_tensor(fov_y, dtype=dtype, device=device).reshape(-1).expand(B)
        if bool(((fov <= 0) | (fov >= 180)).any()):
            raise ValueError(f"fov_y: expected degrees in (0, 180), got {fov.tolist()}")
        return cls(view=look_at_view(eye, target, up), proj=perspective(fov, width / height, near, far),
                   width=width, height=height)

    @property
    def batch_size(self) -> int:
        return self.view.shape[0]

    @property
    def device(self) -> torch.device:
        return self.view.device

    @property
    def dtype(self) -> torch.dtype:
        return self.view.dtype

    @property
    def eye(self) -> torch.Tensor:
        """``(B, 3)`` camera centres in world space."""
        return torch.linalg.inv(self.view)[:, :3, 3]

    @property
    def is_perspective(self) -> bool:
        """True when every ``proj`` has the OpenGL perspective's last row ``(0, 0, −1, 0)`` (w = −z).

        The rasterizer, SSAO, the reference and :attr:`near_far` need it (and a non-singular matrix:
        :func:`ssao_torch._checks.check_perspective`, the one rule); an orthographic ``proj`` is
        refused there.
        """
        return bool(perspective_rows(self.proj).all())

    @property
    def near_far(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B,)`` near and far distances recovered from ``proj`` (OpenGL perspective only:
        ``ValueError`` naming ``proj`` otherwise, see :func:`~ssao_torch._checks.check_perspective`)."""
        check_perspective(self.proj, "proj")
        a, b = self.proj[:, 2, 2], self.proj[:, 2, 3]
        return b / (a - 1.0), b / (a + 1.0)

    def to(self, device=None, dtype=None) -> "Camera":
        return Camera(view=self.view.to(device=device, dtype=dtype), proj=self.proj.to(device=device, dtype=dtype),
                      width=self.width, height=self.height)

    def __getitem__(self, idx) -> "Camera":
        """A sub-batch: ``cam[1]`` or ``cam[0:2]`` (always keeps the batch dimension)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        return Camera(view=self.view[idx], proj=self.proj[idx], width=self.width, height=self.height)

    def __len__(self) -> int:
        return self.batch_size

    @staticmethod
    def cat(cameras: "list[Camera]") -> "Camera":
        """Concatenate cameras of the same image size into one batch."""
        if not cameras:
            raise ValueError("cameras: expected a non-empty list")
        w, h = cameras[0].width, cameras[0].height
        for c in cameras:
            if (c.width, c.height) != (w, h):
                raise ValueError(f"cameras: expected one image size {w}x{h}, got {c.width}x{c.height}")
        return Camera(view=torch.cat([c.view for c in cameras]), proj=torch.cat([c.proj for c in cameras]),
                      width=w, height=h)
