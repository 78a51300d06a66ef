"""Guard band for screen-space estimators: render a wider field of view, run AO on it, crop.

Screen-space AO cannot see geometry outside the frame; a guard band renders ``margin`` extra
pixels on every side with the **same pixel grid** for the inner view (the projection's focal
terms are scaled by ``W/W'`` and ``H/H'``, so pixel ``(i, j)`` of the inner view is pixel
``(i + top, j + left)`` of the wide one, on the same ray), runs any estimator on the wide
G-buffer and crops back. Works with every estimator (:func:`~ssao_torch.ssao.ssao`,
:func:`~ssao_torch.gtao.gtao`, :func:`~ssao_torch.raymarch.raymarch_ao`, ...).

Margins: an ``int`` is pixels per side (both axes); a ``float`` in ``[0, 4]`` is a fraction of
each dimension per side, rounded up (``0.25`` on 256×192: 64 and 48 pixels, a 1.5× wider and taller
view). A ``(top_bottom, left_right)`` pair of ints sets the axes separately.

Conventions: OpenGL projection (column vectors), row 0 = top, NCHW (:mod:`ssao_torch.conventions`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .camera import Camera
from .gbuffer import GBuffer

__all__ = ["GuardBand", "guard_band", "crop", "crop_gbuffer", "rasterize_guarded", "with_guard_band"]


@dataclass(frozen=True)
class GuardBand:
    """Where the inner view lies in the wide one: rows ``top .. top + height``, columns
    ``left .. left + width`` of a ``full_height × full_width`` image."""

    top: int
    left: int
    height: int
    width: int
    full_height: int
    full_width: int


def _margins(margin, H: int, W: int) -> tuple[int, int]:
    """``margin`` → pixels per side ``(my, mx)``."""
    if isinstance(margin, tuple):
        if len(margin) != 2 or not all(isinstance(m, int) and not isinstance(m, bool) and m >= 0 for m in margin):
            raise ValueError(f"margin: expected a (top_bottom, left_right) pair of ints >= 0, got {margin!r}")
        return margin
    if isinstance(margin, bool) or not isinstance(margin, (int, float)):
        raise TypeError(f"margin: expected pixels (int >= 0), a fraction (float in [0, 4]) or a pair of ints, got "
                        f"{type(margin).__name__}")
    if isinstance(margin, int):
        if margin < 0:
            raise ValueError(f"margin: expected pixels >= 0, got {margin}")
        return margin, margin
    if not (math.isfinite(margin) and 0.0 <= margin <= 4.0):
        raise ValueError(f"margin: expected a fraction in [0, 4] per side, got {margin}")
    return math.ceil(margin * H - 1e-9), math.ceil(margin * W - 1e-9)


def guard_band(camera: Camera, margin) -> tuple[Camera, GuardBand]:
    """The wide camera of a guard band and where the inner view sits in it.

    Args:
        camera: :class:`~ssao_torch.camera.Camera`, B views of ``H × W`` (OpenGL perspective).
        margin: pixels per side (int), a fraction per side (float), or ``(rows, cols)`` ints.

    Returns:
        ``(wide, band)``: ``wide`` has the same view matrices and ``proj`` with ``P00, P02``
        scaled by ``W / W'`` and ``P11, P12`` by ``H / H'`` (computed in float64, then cast), size
        ``W' = W + 2·mx``, ``H' = H + 2·my``; :class:`GuardBand` locates the inner view.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a Camera, got {type(camera).__name__}")
    H, W = camera.height, camera.width
    my, mx = _margins(margin, H, W)
    H2, W2 = H + 2 * my, W + 2 * mx
    P = camera.proj.to(torch.float64).clone()
    sx, sy = W / W2, H / H2
    P[:, 0, 0] *= sx
    P[:, 0, 2] *= sx
    P[:, 1, 1] *= sy
    P[:, 1, 2] *= sy
    wide = Camera(view=camera.view, proj=P.to(camera.proj.dtype), width=W2, height=H2)
    return wide, GuardBand(top=my, left=mx, height=H, width=W, full_height=H2, full_width=W2)


def crop(image: torch.Tensor, band: GuardBand) -> torch.Tensor:
    """``image (B, C, H', W')`` → the inner view ``(B, C, H, W)`` (a view, not a copy)."""
    if not isinstance(image, torch.Tensor) or image.dim() != 4:
        raise ValueError(f"image: expected a (B, C, H', W') tensor, got "
                         f"{tuple(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__}")
    if tuple(image.shape[2:]) != (band.full_height, band.full_width):
        raise ValueError(f"image: expected H' x W' = {band.full_height} x {band.full_width} (the guard band's), got "
                         f"{tuple(image.shape[2:])}")
    return image[:, :, band.top:band.top + band.height, band.left:band.left + band.width]


def crop_gbuffer(gb: GBuffer, band: GuardBand, camera: Camera | None = None) -> GBuffer:
    """The inner view of a wide G-buffer, every image field cropped: ``(B, C, H', W')`` →
    ``(B, C, band.height, band.width)`` (rows ``band.top …``, columns ``band.left …``); ``camera``
    (the inner one) replaces the wide camera (default: ``None``)."""
    def c(t):
        return None if t is None else crop(t, band)
    return GBuffer(position=c(gb.position), normal=c(gb.normal), depth=c(gb.depth), mask=c(gb.mask),
                   face_id=c(gb.face_id), bary=c(gb.bary), albedo=c(gb.albedo), camera=camera,
                   mesh_fingerprint=gb.mesh_fingerprint)


def rasterize_guarded(mesh, camera: Camera, margin, **raster_kw) -> tuple[GBuffer, GuardBand]:
    """:func:`~ssao_torch.raster.rasterize` of the guard band's wide camera: ``(wide G-buffer, band)``;
    the G-buffer's images are ``(B, C, band.full_height, band.full_width)``, the inner ``H × W`` view
    at rows ``band.top …`` and columns ``band.left …`` (same pixel centres as ``camera``'s)."""
    from .raster import rasterize

    wide, band = guard_band(camera, margin)
    return rasterize(mesh, wide, **raster_kw), band


def with_guard_band(estimator, mesh, camera: Camera, margin, **raster_kw) -> tuple[torch.Tensor, GBuffer]:
    """``estimator(wide G-buffer) → (B, 1, H', W')``, cropped to the inner view.

    Args:
        estimator: a callable of one :class:`~ssao_torch.gbuffer.GBuffer` (with its camera), e.g.
            ``lambda g: gtao(g, settings)``.
        mesh, camera: as for :func:`~ssao_torch.raster.rasterize` (``camera``: the inner view).
        margin: see the module docstring.

    Returns:
        ``(ao (B, 1, H, W), inner G-buffer)`` (the inner G-buffer carries ``camera``).
    """
    gb_wide, band = rasterize_guarded(mesh, camera, margin, **raster_kw)
    ao = estimator(gb_wide)
    return crop(ao, band), crop_gbuffer(gb_wide, band, camera)
