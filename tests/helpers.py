"""Shared synthetic inputs of the tests: analytic G-buffers and the float dtypes to run in.

Analytic G-buffers (:func:`planes_gbuffer`): every pixel centre's ray is intersected with a set
of planes (nearest positive hit among the planes facing the camera, optionally bounded to a
square), computed in float64 and cast at the end, so the expected geometry is exact.
"""
from __future__ import annotations

import math

import pytest
import torch

from ssao_torch.camera import Camera
from ssao_torch.conventions import perspective, pixel_centers_ndc
from ssao_torch.gbuffer import GBuffer

F64 = torch.float64

#: ``@pytest.mark.parametrize("dtype", DTYPES)``: the float dtypes a numerically relevant test runs in
DTYPES = [pytest.param(torch.float32, id="float32"), pytest.param(torch.float64, id="float64")]


def view_camera(H: int, W: int, fov: float = 60.0, *, near: float = 0.1, far: float = 50.0, dtype=F64) -> Camera:
    """A camera whose world space is its view space (identity view), ``gluPerspective(fov, W/H)``."""
    P = perspective(torch.tensor([fov], dtype=F64), W / H, near, far)
    return Camera(view=torch.eye(4, dtype=F64)[None], proj=P, width=W, height=H).to(dtype=dtype)


def planes_gbuffer(camera: Camera, planes, *, jitter: float = 0.0, seed: int = 0, dtype=None,
                   device=None) -> GBuffer:
    """The G-buffer of ``camera`` looking at ``planes`` (world space).

    Args:
        camera: any :class:`~ssao_torch.camera.Camera` (B views); e.g. :func:`view_camera`.
        planes: ``(normal, point)`` or ``(normal, point, half)`` per plane: the plane through
            ``point`` with ``normal`` (normalised here), bounded to ``|hit − point|_∞ < half`` when
            ``half`` is given. A ray sees the nearest positive hit among the planes whose normal
            faces it (``ray · n < 0``); rays that hit nothing are background.
        jitter: standard deviation of Gaussian noise added to the view-space normals of covered
            pixels (drawn from ``torch.Generator().manual_seed(seed)``, ``(B, H, W, 3)`` in order).
        dtype, device: of the result (default: the camera's dtype, the CPU).

    Returns:
        a :class:`~ssao_torch.gbuffer.GBuffer`: view-space ``position``/``normal`` (background 0),
        ``depth = −z`` (background 0), ``mask``, ``face_id`` = the index of the plane hit (−1),
        ``bary`` 0 and ``camera``.
    """
    dtype = camera.dtype if dtype is None else dtype
    cam = camera.to(dtype=F64)
    B, H, W = cam.batch_size, cam.height, cam.width
    ndc = pixel_centers_ndc(H, W, dtype=F64)
    inv = torch.linalg.inv(cam.view)
    g = torch.Generator().manual_seed(seed) if jitter else None
    pos, nrm, msk, fid = [], [], [], []
    for b in range(B):
        P, R, o = cam.proj[b], inv[b, :3, :3], inv[b, :3, 3]
        d_view = torch.stack((ndc[..., 0] / P[0, 0], ndc[..., 1] / P[1, 1], -torch.ones(H, W, dtype=F64)), -1)
        d = d_view @ R.T                                                  # (H, W, 3) world-space rays
        best_t = torch.full((H, W), math.inf, dtype=F64)
        best_k = torch.full((H, W), -1, dtype=torch.int64)
        n_world = torch.zeros(H, W, 3, dtype=F64)
        for k, plane in enumerate(planes):
            n, q = torch.tensor(plane[0], dtype=F64), torch.tensor(plane[1], dtype=F64)
            half = plane[2] if len(plane) > 2 else None
            n = n / n.norm()
            dn = d @ n
            t = ((q - o) @ n) / dn
            ok = (dn < 0) & (t > 0) & (t < best_t)
            if half is not None:
                hit = o + t[..., None] * d
                ok = ok & ((hit - q).abs() < half).all(-1)
            best_t = torch.where(ok, t, best_t)
            best_k = torch.where(ok, k, best_k)
            n_world = torch.where(ok[..., None], n.expand(H, W, 3), n_world)
        m = torch.isfinite(best_t)
        hit = o + torch.where(m, best_t, torch.zeros_like(best_t))[..., None] * d
        p_view = hit @ cam.view[b, :3, :3].T + cam.view[b, :3, 3]
        n_view = n_world @ cam.view[b, :3, :3].T
        if jitter:
            n_view = n_view + jitter * torch.randn(H, W, 3, generator=g, dtype=F64) * m[..., None]
        pos.append(torch.where(m[..., None], p_view, 0.0).permute(2, 0, 1))
        nrm.append(torch.where(m[..., None], n_view, 0.0).permute(2, 0, 1))
        msk.append(m[None])
        fid.append(best_k[None])
    position, normal, mask = torch.stack(pos), torch.stack(nrm), torch.stack(msk)
    depth = torch.where(mask, -position[:, 2:3], 0.0)
    gb = GBuffer(position=position, normal=normal, depth=depth, mask=mask, face_id=torch.stack(fid),
                 bary=torch.zeros_like(position), camera=cam)
    return gb.to(device=device, dtype=dtype)


def tol(dtype) -> dict:
    """``assert_close`` tolerances for comparing a fast path with its float64 loop in ``dtype``."""
    return dict(rtol=0, atol=1e-12) if dtype == F64 else dict(rtol=0, atol=2e-5)


def numba_values_atol(x: torch.Tensor) -> float:
    """Absolute tolerance between the AO of a forward whose sums come from the fused Numba kernels
    where they may run (the no-grad forward, ``_ViewOcclusion``'s and ``_ViewRecompute``'s: one
    kernel, the same bits) and a forward of the torch loop (the checkpoint backward, ``torch.func``'s
    graph) for inputs like ``x``: 0 where the torch loop computes both (CUDA,
    ``SSAO_TORCH_NUMBA=0``, ATen's scalar CPU kernels); else equal to rounding (the sums in another
    order, the kernel's exponential; AO in [0, 1]: a few ulps)."""
    from ssao_torch import _ssao_numba

    if not _ssao_numba.usable(x):
        return 0.0
    return 1e-13 if x.dtype == F64 else 1e-6
