"""The coordinate conventions of ssao_torch, written once.

The helpers here are the definitions; the hot paths of the rasterizer, SSAO's nearest lookup and
the blurs inline the same formulas for speed and are tested against slow references that follow
these conventions literally.

* **View space** is OpenGL's: right-handed, the camera sits at the origin and looks down −Z,
  +Y is up, +X is right. Visible points have ``z < 0``; *linear depth* is ``−z`` (positive).
* **Matrices** are column-vector 4×4: ``p_view = view @ p_world``, ``clip = proj @ p_view``.
  ``proj`` is the OpenGL perspective (``gluPerspective``), so NDC z ∈ [−1, 1] maps near→−1, far→+1.
* **Images** are ``(B, C, H, W)`` tensors (NCHW). Row 0 is the **top** of the image.
* **Pixel centres**: pixel (i, j) (row i, column j) has its centre at
  NDC ``x = 2(j + 0.5)/W − 1``, ``y = 1 − 2(i + 0.5)/H``.
* **Texture coordinates** (as in a shader): ``uv = ndc.xy · 0.5 + 0.5``; ``uv.y = 1`` at the top
  edge, ``uv = (0, 0)`` the bottom-left corner. ``GL_NEAREST`` picks texel
  ``(floor(uv.x·W), floor(uv.y·H))`` counted from the bottom row.
* **grid_sample grids** (``align_corners=False``): ``gx = ndc.x``, ``gy = −ndc.y``, so that
  ``gy = −1`` is the top edge of row 0. :func:`ndc_to_grid` is that one conversion.
"""
from __future__ import annotations

import torch

from ._checks import check_shape

__all__ = [
    "pixel_centers_ndc",
    "ndc_to_grid",
    "ndc_to_pixel",
    "uv_to_texel",
    "perspective",
    "look_at_view",
]


def pixel_centers_ndc(height: int, width: int, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """NDC coordinates of every pixel centre.

    Returns:
        ``(H, W, 2)`` tensor with ``[..., 0] = x_ndc`` and ``[..., 1] = y_ndc``
        (``y`` decreasing down the rows, row 0 at the top).
    """
    j = torch.arange(width, device=device, dtype=dtype)
    i = torch.arange(height, device=device, dtype=dtype)
    x = 2.0 * (j + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (i + 0.5) / height
    return torch.stack(torch.meshgrid(x, y, indexing="xy"), dim=-1)


def ndc_to_grid(xy_ndc: torch.Tensor) -> torch.Tensor:
    """NDC ``(..., 2)`` → ``torch.nn.functional.grid_sample`` grid ``(..., 2)`` (align_corners=False)."""
    _check_xy(xy_ndc, "xy_ndc")
    return torch.stack((xy_ndc[..., 0], -xy_ndc[..., 1]), dim=-1)


def ndc_to_pixel(xy_ndc: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """NDC ``(..., 2)`` → continuous pixel coordinates ``(..., 2)`` as ``(col, row)``.

    Pixel (i, j)'s centre maps to ``(j + 0.5, i + 0.5)``; the top-left image corner to ``(0, 0)``.
    """
    _check_xy(xy_ndc, "xy_ndc")
    col = (xy_ndc[..., 0] + 1.0) * 0.5 * width
    row = (1.0 - xy_ndc[..., 1]) * 0.5 * height
    return torch.stack((col, row), dim=-1)


def uv_to_texel(uv: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Shader ``uv (..., 2)`` → ``GL_NEAREST`` + ``CLAMP_TO_EDGE`` texel as (row, col) int64 indices.

    The texel is ``(floor(uv.x·W), floor(uv.y·H))`` counted from the bottom row, clamped to the
    image, then converted to a top-row-0 row index.
    """
    _check_xy(uv, "uv")
    tx = torch.floor(uv[..., 0] * width).clamp(0, width - 1).long()
    ty = torch.floor(uv[..., 1] * height).clamp(0, height - 1).long()
    return (height - 1 - ty), tx


def perspective(fov_y_deg: torch.Tensor, aspect: float, near: float, far: float) -> torch.Tensor:
    """OpenGL perspective matrix (``gluPerspective``).

    Args:
        fov_y_deg: ``(B,)`` vertical field of view in degrees, in (0, 180).
        aspect: width / height.
        near, far: clip distances, ``0 < near < far``.

    Returns:
        ``(B, 4, 4)`` matrix; NDC z = −1 at the near plane and +1 at the far plane.
    """
    check_shape(fov_y_deg, "fov_y_deg", ("B",), floating=True)
    if not bool(((fov_y_deg > 0) & (fov_y_deg < 180)).all()):
        raise ValueError(f"fov_y_deg: expected degrees in (0, 180), got {fov_y_deg.tolist()}")
    if not (aspect > 0 and 0 < near < far):
        raise ValueError(f"aspect/near/far: expected aspect > 0 and 0 < near < far, got {aspect}, {near}, {far}")
    f = 1.0 / torch.tan(torch.deg2rad(fov_y_deg) * 0.5)
    B = fov_y_deg.shape[0]
    P = torch.zeros(B, 4, 4, dtype=fov_y_deg.dtype, device=fov_y_deg.device)
    P[:, 0, 0] = f / aspect
    P[:, 1, 1] = f
    P[:, 2, 2] = (far + near) / (near - far)
    P[:, 2, 3] = 2.0 * far * near / (near - far)
    P[:, 3, 2] = -1.0
    return P


def look_at_view(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """World→view matrices (``gluLookAt``): ``(B, 3)`` eye/target/up → ``(B, 4, 4)``.

    Raises ``ValueError`` if ``eye == target`` or ``up`` is parallel to ``target − eye``.
    """
    for t, n in ((eye, "eye"), (target, "target"), (up, "up")):
        check_shape(t, n, ("B", 3), floating=True)
    # f and up divided by a power of two near their largest |component| (exact: the results are
    # bit-identical) so that the norms and cross products neither overflow (|f| ~ 1e20 in float32)
    # nor underflow
    f = _pow2_normalised(target - eye)
    up = _pow2_normalised(up)
    if bool((f.norm(dim=-1) == 0).any()):
        raise ValueError("target: expected a point different from eye, got eye == target")
    if bool((torch.linalg.cross(f, up).norm(dim=-1) <= 1e-12 * f.norm(dim=-1) * up.norm(dim=-1)).any()):
        raise ValueError("up: expected a direction not parallel to target - eye")
    f = f / f.norm(dim=-1, keepdim=True)
    s = torch.linalg.cross(f, up)
    s = s / s.norm(dim=-1, keepdim=True)
    u = torch.linalg.cross(s, f)
    B = eye.shape[0]
    V = torch.zeros(B, 4, 4, dtype=eye.dtype, device=eye.device)
    V[:, 0, :3] = s
    V[:, 1, :3] = u
    V[:, 2, :3] = -f
    V[:, 0, 3] = -(s * eye).sum(-1)
    V[:, 1, 3] = -(u * eye).sum(-1)
    V[:, 2, 3] = (f * eye).sum(-1)
    V[:, 3, 3] = 1.0
    return V


def _pow2_normalised(v: torch.Tensor) -> torch.Tensor:
    """``v / 2**e`` per row, ``2**e`` the power of two of the row's largest ``|component|`` (exact)."""
    m = v.detach().abs().amax(dim=-1, keepdim=True)
    _, e = torch.frexp(torch.where(torch.isfinite(m) & (m > 0), m, torch.ones_like(m)))
    return v * torch.ldexp(torch.ones_like(m), -e)


def _check_xy(xy: torch.Tensor, name: str) -> None:
    if not isinstance(xy, torch.Tensor) or xy.dim() < 1 or xy.shape[-1] != 2:
        got = tuple(xy.shape) if isinstance(xy, torch.Tensor) else type(xy).__name__
        raise ValueError(f"{name}: expected shape (..., 2), got {got}")
