"""Batched pinhole cameras in the OpenGL convention (see :mod:`ssao_torch.conventions`)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ._checks import _proj_status, check_perspective, check_shape, check_tensor, compute_dtype, \
    perspective_rows
from .conventions import look_at_view, perspective

__all__ = ["Camera"]


def _vec3(x, name: str, dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x
    else:
        if x is None or isinstance(x, (str, bytes)):
            raise TypeError(f"{name}: expected a (3,) or (B, 3) sequence or tensor of floats, got {type(x).__name__}")
        try:
            t = torch.as_tensor(x, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError, OverflowError) as e:
            raise TypeError(f"{name}: expected a (3,) or (B, 3) sequence or tensor of floats, got "
                            f"{type(x).__name__} ({e})") from None
    if t.is_complex() or t.dtype == torch.bool:
        raise TypeError(f"{name}: expected real float values, got dtype {t.dtype}")
    t = t.to(dtype) if not isinstance(x, torch.Tensor) or not t.is_floating_point() else t
    if t.dim() == 1:
        check_shape(t, name, (3,))
        t = t[None]
    else:
        check_shape(t, name, ("B", 3))
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got {t.tolist()}")
    return t


def _mat4(x, name: str) -> torch.Tensor:
    """Shape and dtype of a ``(4, 4)``/``(B, 4, 4)`` float matrix → ``(B, 4, 4)`` (values: see
    :func:`_check_values`)."""
    check_tensor(x, name)
    if x.dim() == 2:
        check_shape(x, name, (4, 4), floating=True)
        x = x[None]
    else:
        check_shape(x, name, ("B", 4, 4), floating=True)
    return x


def _check_values(view: torch.Tensor, proj: torch.Tensor) -> None:
    """Finite ``view``/``proj`` and an invertible ``view`` (its 3×3 linear part: |det| above float32
    epsilon times the Hadamard bound, in float64; the whole matrix: det != 0), one host sync."""
    v = view.detach()
    fin_v, fin_p = torch.isfinite(v).all(), torch.isfinite(proj.detach()).all()
    vd = v.double() if v.device.type != "mps" else v.float()
    eps = torch.finfo(torch.float32).eps

    def singular(m):
        bound = m.norm(dim=-1).prod(dim=-1)
        return ~(torch.linalg.det(m).abs() > eps * bound) | ~(bound > 0)

    # the linear part relative to its scale (translations far from the origin are fine); the whole
    # matrix only exactly (for an affine view, last row (0, 0, 0, 1), the two determinants agree)
    bad_v = (singular(vd[:, :3, :3]) | ~(torch.linalg.det(vd) != 0)).any() if v.shape[0] \
        else torch.zeros((), dtype=torch.bool)
    flags = torch.stack((~fin_v, ~fin_p, bad_v.to(fin_v.device) & fin_v))
    if not bool(flags.any()):
        return
    f_v, f_p, s_v = flags.tolist()
    if f_v:
        raise ValueError("view: expected finite values")
    if f_p:
        raise ValueError("proj: expected finite values")
    raise ValueError("view: expected invertible world→view matrices (a rigid or affine transform), got a singular one")


def _check_size(v, name: str) -> int:
    """An image size: a Python ``int >= 1``."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
    if v < 1:
        raise ValueError(f"{name}: expected >= 1, got {v}")
    return v


def check_camera(camera, name: str = "camera") -> "Camera":
    """Raise ``TypeError`` (naming ``name``) unless ``camera`` is a :class:`Camera`; return it."""
    if not isinstance(camera, Camera):
        raise TypeError(f"{name}: expected a ssao_torch.Camera, got {type(camera).__name__}")
    return camera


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
        _check_values(view, proj)
        if view.shape[0] != proj.shape[0]:
            if view.shape[0] == 1:
                view = view.expand(proj.shape[0], 4, 4)
            elif proj.shape[0] == 1:
                proj = proj.expand(view.shape[0], 4, 4)
            else:
                raise ValueError(f"proj: batch {proj.shape[0]} does not match view batch {view.shape[0]}")
        for name in ("width", "height"):
            _check_size(getattr(self, name), name)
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
            dtype: a floating dtype. ``float16``/``bfloat16`` matrices are built in float32 and
                cast (see :attr:`eye` and :attr:`near_far` for their derived quantities).

        A ``far`` so large relative to ``near`` that ``proj[2, 2] = (far + near) / (near − far)``
        rounds to −1 in ``dtype`` gives the infinite-far projection (``near_far`` reports
        ``far = inf``). Raises ``ValueError`` naming ``near/far`` when the projection is not
        representable in ``dtype`` (e.g. ``near = 1e-30`` in float16: ``proj[2, 3]`` underflows to 0).
        """
        for name, v in (("width", width), ("height", height)):
            _check_size(v, name)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype: expected a floating torch.dtype, got {dtype!r}")
        for name, v in (("near", near), ("far", far)):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{name}: expected a float, got {type(v).__name__}")
        if not (0 < near < far < float("inf")):
            raise ValueError(f"near/far: expected 0 < near < far < inf, got near={near}, far={far}")
        cdt = compute_dtype(dtype)  # half matrices: built in float32, then cast
        eye, target, up = (_vec3(v, n, cdt) for v, n in ((eye, "eye"), (target, "target"), (up, "up")))
        B = max(eye.shape[0], target.shape[0], up.shape[0])
        for t, n in ((eye, "eye"), (target, "target"), (up, "up")):
            if t.shape[0] not in (1, B):
                raise ValueError(f"{n}: batch {t.shape[0]} does not match batch {B}")
        eye, target, up = (t.expand(B, 3).to(device=device, dtype=cdt) for t in (eye, target, up))
        if isinstance(fov_y, bool) or not isinstance(fov_y, (int, float, torch.Tensor)):
            raise TypeError(f"fov_y: expected a float or a (B,) tensor of degrees, got {type(fov_y).__name__}")
        if isinstance(fov_y, torch.Tensor) and (fov_y.is_complex() or fov_y.dtype == torch.bool):
            raise TypeError(f"fov_y: expected real degrees, got dtype {fov_y.dtype}")
        fov = (fov_y.to(device=device, dtype=cdt) if isinstance(fov_y, torch.Tensor)
               else torch.as_tensor(fov_y, dtype=cdt, device=device)).reshape(-1)
        if fov.shape[0] not in (1, B):
            raise ValueError(f"fov_y: expected a float or {B} values, got shape {tuple(torch.as_tensor(fov_y).shape)}")
        fov = fov.expand(B)
        if not bool(((fov > 0) & (fov < 180)).all()):  # NaN fails too
            raise ValueError(f"fov_y: expected degrees in (0, 180), got {fov.tolist()}")
        view = look_at_view(eye, target, up).to(dtype)
        proj = perspective(fov, width / height, near, far).to(dtype)
        if not bool(torch.isfinite(view).all()):
            raise ValueError(f"eye/target/up: the view matrix is not finite in {dtype} (|eye| too large)")
        finite, _, nonsing, _ = _proj_status(proj)
        if not bool((finite & nonsing).all()):
            raise ValueError(f"near/far: the projection of near={near}, far={far} (fov_y {fov.tolist()}) is not "
                             f"representable in {dtype} (an entry overflows, or proj[2, 3] = 2 far near / "
                             f"(near - far) underflows)")
        return cls(view=view, proj=proj, width=width, height=height)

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
        """``(B, 3)`` camera centres in world space (the camera's dtype; ``float32`` for a
        ``float16``/``bfloat16`` camera: computed in float32, as ``linalg.inv`` has no half kernel,
        and kept there, as a centre may lie beyond half's range)."""
        return torch.linalg.inv(self.view.to(compute_dtype(self.dtype)))[:, :3, 3]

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
        """``(B,)`` near and far distances recovered from ``proj``: ``near = P[2, 3] / (P[2, 2] − 1)``,
        ``far = P[2, 3] / (P[2, 2] + 1)``, computed in float64 (float32 on MPS).

        An infinite-far projection (``proj[2, 2] = −1`` exactly, e.g. ``look_at`` with a far
        plane beyond the dtype's resolution) has ``far = +inf``; that is the only non-finite
        value returned. ``ValueError`` naming ``proj`` for a matrix that is not an OpenGL
        perspective (see :func:`~ssao_torch._checks.check_perspective`) or whose near/far are not
        ``0 < near < far`` with a finite ``near`` (e.g. ``proj[2, 2] = 1``: near at infinity;
        ``proj[2, 2] > −1``: far behind the camera). Returned in the camera's dtype (``float32``
        for ``float16``/``bfloat16`` cameras: ``far`` may exceed half's range).
        """
        check_perspective(self.proj, "proj")
        wide = torch.float64 if self.device.type != "mps" else torch.float32
        a, b = self.proj[:, 2, 2].to(wide), self.proj[:, 2, 3].to(wide)
        inf_far = a == -1.0
        near = b / (a - 1.0)
        far = torch.where(inf_far, torch.full_like(b, float("inf")), b / torch.where(inf_far, torch.ones_like(a), a + 1.0))
        ok = torch.isfinite(near) & (near > 0) & (inf_far | (torch.isfinite(far) & (far > near)))
        if not bool(ok.all()):
            k = int((~ok).nonzero()[0, 0])
            raise ValueError(f"proj: expected a perspective with 0 < near < far (far = inf only for "
                             f"proj[2, 2] = -1), got near = {float(near[k]):.6g}, far = {float(far[k]):.6g} "
                             f"(matrix {k}: proj[2, 2] = {float(a[k]):.6g}, proj[2, 3] = {float(b[k]):.6g})")
        out = compute_dtype(self.dtype)
        return near.to(out), far.to(out)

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
