"""Blurs for an ambient-occlusion image: ``(B, 1, H, W) → (B, 1, H, W)``, all differentiable.

Four filters, each a function plus a thin :class:`torch.nn.Module` that only stores settings
(kornia style), and each with a slow per-pixel loop (``*_loop``: the fast path's signature and
return type, not exported) that the tests compare the fast path against:

* :func:`blur_4tap` — the report's 4-tap: the mean of the 2×2 block of texels nearest to the
  half-texel-shifted fragment (one bilinear tap), the version :func:`ssao_torch.shading.shade`
  fuses into shading (``ao_blur="4tap"``).
* :func:`box_blur_4x4` — LearnOpenGL's 16-tap 4×4 box blur, reproduced exactly (offsets −2..1 in
  GL texel units, half-texel shift and ``CLAMP_TO_EDGE`` included).
* :func:`bilateral_blur` — depth- and normal-aware cross-bilateral blur built on
  :func:`kornia.filters.joint_bilateral_blur`; a depth edge survives it.
* :func:`temporal_accumulate` — exponential moving average over frames, reprojected through the
  previous frame's view-projection with disocclusion rejection (Frictional Games' "SSAO and
  temporal blur", GTAO).

Conventions are :mod:`ssao_torch.conventions`'s: NCHW, row 0 = top, OpenGL view space (−Z forward).

Robustness rules shared by the four:

* **Background never leaks**: with a mask, uncovered pixels are returned unchanged and their
  values (NaN included) never reach a covered output or its gradient. A NaN/inf on a *covered*
  ``ao`` pixel is not searched for by the 4-tap and box blurs (that would cost a host sync per
  call in the training loop): it propagates to the outputs whose window contains it. The bilateral
  and temporal filters refuse non-finite covered ``ao``/guides (``ValueError``), folded into the
  host sync they already had.
* **Dtypes**: ``float16``/``bfloat16`` inputs of :func:`bilateral_blur` and
  :func:`temporal_accumulate` are computed in float32 (exponentials of guide distances, the
  inverse view matrix) and the result is cast back; the 4-tap and box blurs are plain means of
  at most 16 taps and run in the input dtype.
* **Size**: each function estimates its working memory first and raises ``ValueError`` (naming
  ``ao``) beyond :func:`ssao_torch._checks.memory_limit` (``$SSAO_TORCH_MAX_BYTES``), e.g. for a
  stride-0 expanded input whose real size is tiny.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.filters import joint_bilateral_blur
from torch import nn

from ._checks import (as_batch_param, check_alloc, check_choice, check_finite, check_finite_many, check_mask,
                      check_positive, check_same_device_dtype, check_shape, check_tensor, compute_dtype)
from .camera import Camera
from .conventions import ndc_to_grid

__all__ = [
    "blur_4tap",
    "Blur4Tap",
    "box_blur_4x4",
    "BoxBlur4x4",
    "bilateral_blur",
    "BilateralBlur",
    "reproject",
    "temporal_accumulate",
    "TemporalAccumulation",
    "BLUR_NAMES",
    "BILATERAL",
    "apply_named_blur",
]

#: the blurs a pipeline names (``[ssao] blur`` of a fit config, an export's second pass)
BLUR_NAMES = ("none", "box4x4", "4tap", "bilateral")
#: :func:`bilateral_blur`'s parameters where a pipeline names ``"bilateral"`` (its defaults; the
#: export bakes exactly these into the GLSL pass)
BILATERAL = {"kernel_size": 7, "sigma_space": 2.0, "sigma_depth": 0.05, "sigma_normal": 0.4}


def apply_named_blur(ao: torch.Tensor, name: str, gbuffer) -> torch.Tensor:
    """The blur a pipeline names: ``"none"`` (``ao`` itself), ``"box4x4"`` (:func:`box_blur_4x4`,
    exactly LearnOpenGL's, background included as the shader does), ``"4tap"`` (:func:`blur_4tap`)
    or ``"bilateral"`` (:func:`bilateral_blur` with :data:`BILATERAL`, guided by ``gbuffer``'s
    depth and normals, covered pixels only — ``gbuffer.mask``). ``ao``: ``(B, 1, H, W)`` → same;
    ``gbuffer``: a :class:`~ssao_torch.gbuffer.GBuffer` of the same views (read for the bilateral
    only). This is what the fitter renders and what an export's blur pass must reproduce."""
    check_choice(name, "blur", BLUR_NAMES)
    if name == "none":
        return ao
    if name == "box4x4":
        return box_blur_4x4(ao)
    if name == "4tap":
        return blur_4tap(ao)
    if not all(isinstance(getattr(gbuffer, k, None), torch.Tensor) for k in ("depth", "normal", "mask")):
        raise TypeError(f"gbuffer: expected a GBuffer (depth, normal, mask) to guide the bilateral blur, "
                        f"got {type(gbuffer).__name__}")
    return bilateral_blur(ao, gbuffer.depth.to(ao.dtype), gbuffer.normal.to(ao.dtype), mask=gbuffer.mask, **BILATERAL)


# ----------------------------------------------------------------------------------------- helpers
def _check_ao(ao, name: str = "ao") -> tuple[int, int, int]:
    d = check_shape(ao, name, ("B", 1, "H", "W"), floating=True)
    if min(d["B"], d["H"], d["W"]) < 1:
        raise ValueError(f"{name}: expected B, H, W >= 1, got shape {tuple(ao.shape)}")
    return d["B"], d["H"], d["W"]


def _check_mask(mask, B: int, H: int, W: int, like: torch.Tensor, name: str = "mask") -> torch.Tensor | None:
    return None if mask is None else check_mask(mask, (B, H, W), like, name)


def _masked_window_mean(ao: torch.Tensor, mask: torch.Tensor | None, pads: tuple[int, int, int, int],
                        k: int) -> torch.Tensor:
    """Mean over a k×k window after replicate padding ``pads`` = (left, right, top, bottom).

    With ``mask`` the mean runs over covered taps only and uncovered pixels keep their input value
    (every window used here contains its own centre, so a covered pixel has at least one tap).
    """
    B, _, H, W = ao.shape
    check_alloc(B * H * W * ao.dtype.itemsize * 8, f"ao ({B} view(s) of {W} x {H} pixels)", device=ao.device)
    if mask is None:
        return F.avg_pool2d(F.pad(ao, pads, mode="replicate"), k, stride=1)
    m = mask.to(ao.dtype)
    # where, not ao · m: a NaN/inf on a background pixel must not turn into NaN (NaN · 0)
    num = F.avg_pool2d(F.pad(torch.where(mask, ao, torch.zeros((), dtype=ao.dtype, device=ao.device)), pads,
                             mode="replicate"), k, stride=1)
    den = F.avg_pool2d(F.pad(m, pads, mode="replicate"), k, stride=1)
    out = num / den.clamp_min(torch.finfo(ao.dtype).tiny)
    return torch.where(mask & (den > 0), out, ao)


# ------------------------------------------------------------------------------------------- 4-tap
def blur_4tap(ao: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    r"""The report's 4-tap blur: the mean of the 2×2 block of texels nearest to a half-texel shift.

    Definition (rows counted from the top, ``clamp`` = ``CLAMP_TO_EDGE``)::

        out[i, j] = ¼ · Σ_{di∈{0,1}} Σ_{dj∈{0,1}} ao[clamp(i + di, 0, H−1), clamp(j + dj, 0, W−1)]

    i.e. one bilinear texture tap at the fragment's centre shifted by +½ texel right and +½ texel
    down (continuous pixel coordinate ``(j + 1, i + 1)``, the corner shared by the 2×2 block),
    which a GPU answers with the average of the 4 closest fragments in a single fetch.

    Args:
        ao: ``(B, 1, H, W)`` ambient-occlusion (or any) image, floating point.
        mask: optional ``(B, 1, H, W)`` bool coverage; when given only covered taps are averaged
            (weights renormalised) and uncovered pixels are returned unchanged.

    Returns:
        ``(B, 1, H, W)`` blurred image, same dtype/device as ``ao``; differentiable.

    >>> ao = torch.tensor([[[[0., 1.], [1., 0.]]]])
    >>> blur_4tap(ao)
    tensor([[[[0.5000, 0.5000],
              [0.5000, 0.0000]]]])
    """
    B, H, W = _check_ao(ao)
    mask = _check_mask(mask, B, H, W, ao)
    return _masked_window_mean(ao, mask, (0, 1, 0, 1), 2)


def blur_4tap_loop(ao: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-pixel loop of :func:`blur_4tap`'s definition (slow; for tests)."""
    B, H, W = _check_ao(ao)
    mask = _check_mask(mask, B, H, W, ao)
    out = ao.clone()
    for b in range(B):
        for i in range(H):
            for j in range(W):
                if mask is not None and not mask[b, 0, i, j]:
                    continue
                s, n = ao.new_zeros(()), 0
                for di in (0, 1):
                    for dj in (0, 1):
                        ii, jj = min(i + di, H - 1), min(j + dj, W - 1)
                        if mask is None or mask[b, 0, ii, jj]:
                            s = s + ao[b, 0, ii, jj]
                            n += 1
                out[b, 0, i, j] = s / n
    return out


class Blur4Tap(nn.Module):
    """Module form of :func:`blur_4tap` (no settings): ``forward(ao (B,1,H,W), mask=None)``."""

    def forward(self, ao: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return blur_4tap(ao, mask)


# ------------------------------------------------------------------------------- LearnOpenGL 4×4 box
def box_blur_4x4(ao: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    r"""LearnOpenGL's SSAO blur, reproduced exactly: a 4×4 box of 16 texel taps.

    The shader (``ssao_blur.fs``) is::

        vec2 texelSize = 1.0 / vec2(textureSize(ssaoInput, 0));
        for (int x = -2; x < 2; ++x) for (int y = -2; y < 2; ++y)
            result += texture(ssaoInput, TexCoords + vec2(float(x), float(y)) * texelSize).r;
        FragColor = result / 16.0;

    ``TexCoords`` is a pixel centre, so every tap lands exactly on a texel centre and is that texel
    (``CLAMP_TO_EDGE`` off the image). GL's texel ``y`` counts from the bottom; with row 0 at the
    top a GL offset ``y`` is a row offset ``−y``, so the window is rows ``i−1 … i+2`` and columns
    ``j−2 … j+1``::

        out[i, j] = (1/16) · Σ_{dj=−2..1} Σ_{di=−1..2} ao[clamp(i + di), clamp(j + dj)]

    (the half-texel shift of an even-sized box: the window's centre is at ``(i + ½, j − ½)``).

    Args:
        ao: ``(B, 1, H, W)`` floating image.
        mask: optional ``(B, 1, H, W)`` bool; when given only covered taps are averaged (an
            extension, not in LearnOpenGL) and uncovered pixels are returned unchanged.

    Returns:
        ``(B, 1, H, W)``, same dtype/device; differentiable.

    >>> ao = torch.zeros(1, 1, 6, 6); ao[0, 0, 3, 3] = 16.
    >>> out = box_blur_4x4(ao)
    >>> out[0, 0].nonzero().tolist()[0], out[0, 0].nonzero().tolist()[-1], float(out.sum())
    ([1, 2], [4, 5], 16.0)
    """
    B, H, W = _check_ao(ao)
    mask = _check_mask(mask, B, H, W, ao)
    # pad = (left, right, top, bottom): the window of output (i, j) is rows i-1..i+2, cols j-2..j+1.
    return _masked_window_mean(ao, mask, (2, 1, 1, 2), 4)


def box_blur_4x4_loop(ao: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-pixel loop written from the GLSL (GL ``y`` up, ``CLAMP_TO_EDGE``); slow, for tests."""
    B, H, W = _check_ao(ao)
    mask = _check_mask(mask, B, H, W, ao)
    out = ao.clone()
    for b in range(B):
        for i in range(H):
            for j in range(W):
                if mask is not None and not mask[b, 0, i, j]:
                    continue
                ty = H - 1 - i  # this fragment's GL texel row (counted from the bottom)
                s, n = ao.new_zeros(()), 0
                for x in range(-2, 2):
                    for y in range(-2, 2):
                        tx_ = min(max(j + x, 0), W - 1)
                        ty_ = min(max(ty + y, 0), H - 1)
                        ii = H - 1 - ty_
                        if mask is None or mask[b, 0, ii, tx_]:
                            s = s + ao[b, 0, ii, tx_]
                            n += 1
                out[b, 0, i, j] = s / n
    return out


class BoxBlur4x4(nn.Module):
    """Module form of :func:`box_blur_4x4` (no settings): ``forward(ao (B,1,H,W), mask=None)``."""

    def forward(self, ao: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return box_blur_4x4(ao, mask)


# ----------------------------------------------------------------------------------- cross-bilateral
_BG_LOG_DEPTH = -1.0e3  # background guide value: log-depth of e^-1000, "infinitely" far from any surface


def _bilateral_guide(depth: torch.Tensor, normal: torch.Tensor | None, mask: torch.Tensor,
                     sigma_depth: float, sigma_normal: float, dtype) -> torch.Tensor:
    """Guide whose squared L2 distance is ``Δlog(depth)²/σd² + |Δn|²/σn²`` (background far from all)."""
    tiny = torch.finfo(dtype).tiny
    logd = torch.where(mask, torch.log(depth.to(dtype).clamp_min(tiny)), torch.full_like(depth, _BG_LOG_DEPTH, dtype=dtype))
    parts = [logd / sigma_depth]
    if normal is not None:
        parts.append(torch.where(mask, normal.to(dtype), torch.zeros((), dtype=dtype, device=normal.device)) / sigma_normal)
    return torch.cat(parts, dim=1)


def _check_bilateral(ao, depth, normal, mask, kernel_size, sigma_space, sigma_depth, sigma_normal):
    B, H, W = _check_ao(ao)
    check_shape(depth, "depth", (B, 1, H, W), floating=True)
    if normal is not None:
        check_shape(normal, "normal", (B, 3, H, W), floating=True)
    check_same_device_dtype(ao, "ao", depth=depth, normal=normal)
    mask = _check_mask(mask, B, H, W, ao)
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size: expected a positive odd int, got {kernel_size!r}")
    c_guide = 1 + (3 if normal is not None else 0)
    # kornia unfolds every k×k window of the image and the guide: (C_guide + 5) · k² values per pixel
    check_alloc(B * H * W * compute_dtype(ao.dtype).itemsize * ((c_guide + 5) * kernel_size ** 2 + 16),
                f"ao/kernel_size ({B} view(s) of {W} x {H} pixels, {kernel_size}x{kernel_size} window)",
                device=ao.device)
    if mask is None:
        mask = depth > 0
    for v, n in ((sigma_space, "sigma_space"), (sigma_depth, "sigma_depth"), (sigma_normal, "sigma_normal")):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{n}: expected a float, got {type(v).__name__}")
        check_positive(v, n)
    check_finite_many({"ao": ao, "depth": depth, "normal": normal}, where=mask)
    return B, H, W, mask


def bilateral_blur(ao: torch.Tensor, depth: torch.Tensor, normal: torch.Tensor | None = None, *,
                   kernel_size: int = 7, sigma_space: float = 2.0, sigma_depth: float = 0.05,
                   sigma_normal: float = 0.4, mask: torch.Tensor | None = None) -> torch.Tensor:
    r"""Depth- and normal-aware cross-bilateral blur, on :func:`kornia.filters.joint_bilateral_blur`.

    Each output pixel is a normalised weighted mean over a ``kernel_size²`` window (replicate
    border) with weights::

        w = exp(−(Δrow² + Δcol²) / (2 σ_space²))                     # spatial, pixels
          · exp(−½ · (Δlog depth)² / σ_depth²)                       # relative depth
          · exp(−½ · |Δnormal|² / σ_normal²)                         # if ``normal`` is given

    ``Δlog depth ≈ Δdepth / depth``, so ``sigma_depth`` is a *relative* depth tolerance (0.05 =
    5 %): two sides of a depth edge get negligible weight and the edge survives. Background pixels
    (``mask`` False, default ``depth > 0``) neither receive nor give weight: they are returned
    unchanged and their guide is placed "infinitely" far from every surface.

    Args:
        ao: ``(B, 1, H, W)`` floating image to blur.
        depth: ``(B, 1, H, W)`` linear view depth ``−z`` (> 0 on covered pixels), the guide.
        normal: optional ``(B, 3, H, W)`` unit view-space normals, a second guide.
        kernel_size: odd window size in pixels.
        sigma_space: spatial standard deviation in pixels (> 0).
        sigma_depth: relative depth tolerance (> 0).
        sigma_normal: normal-difference tolerance (> 0; |Δn| ∈ [0, 2]).
        mask: optional ``(B, 1, H, W)`` bool coverage (default ``depth > 0``).

    Returns:
        ``(B, 1, H, W)``, same dtype/device as ``ao`` (half dtypes computed in float32);
        differentiable w.r.t. ``ao`` (and the guides). ``ValueError`` for NaN/inf in ``ao``,
        ``depth`` or ``normal`` on covered pixels.

    >>> ao = torch.rand(1, 1, 8, 8); depth = torch.ones(1, 1, 8, 8); depth[..., 4:] = 3.0
    >>> out = bilateral_blur(ao, depth)
    >>> out.shape
    torch.Size([1, 1, 8, 8])
    """
    B, H, W, mask = _check_bilateral(ao, depth, normal, mask, kernel_size, sigma_space, sigma_depth, sigma_normal)
    cdt = compute_dtype(ao.dtype)
    a = ao.to(cdt)
    guide = _bilateral_guide(depth, normal, mask, sigma_depth, sigma_normal, cdt)
    # background taps get zero weight; zeroing their values keeps a NaN there from becoming 0 · NaN
    a_in = torch.where(mask, a, torch.zeros((), dtype=cdt, device=a.device))
    out = joint_bilateral_blur(a_in, guide, (kernel_size, kernel_size), 1.0, (float(sigma_space), float(sigma_space)),
                               border_type="replicate", color_distance_type="l2")
    return torch.where(mask, out.to(ao.dtype), ao)


def bilateral_blur_loop(ao, depth, normal=None, *, kernel_size: int = 7, sigma_space: float = 2.0,
                        sigma_depth: float = 0.05, sigma_normal: float = 0.4, mask=None) -> torch.Tensor:
    """Per-pixel loop of :func:`bilateral_blur`'s weight formula, written without kornia (slow)."""
    B, H, W, mask = _check_bilateral(ao, depth, normal, mask, kernel_size, sigma_space, sigma_depth, sigma_normal)
    r = kernel_size // 2
    out = ao.clone()
    for b in range(B):
        for i in range(H):
            for j in range(W):
                if not mask[b, 0, i, j]:
                    continue
                num, den = ao.new_zeros(()), ao.new_zeros(())
                for di in range(-r, r + 1):
                    for dj in range(-r, r + 1):
                        ii, jj = min(max(i + di, 0), H - 1), min(max(j + dj, 0), W - 1)
                        if not mask[b, 0, ii, jj]:
                            continue
                        e = (di * di + dj * dj) / (2 * sigma_space ** 2)
                        e = e + 0.5 * (torch.log(depth[b, 0, ii, jj]) - torch.log(depth[b, 0, i, j])) ** 2 / sigma_depth ** 2
                        if normal is not None:
                            e = e + 0.5 * ((normal[b, :, ii, jj] - normal[b, :, i, j]) ** 2).sum() / sigma_normal ** 2
                        w = torch.exp(-e)
                        num, den = num + w * ao[b, 0, ii, jj], den + w
                out[b, 0, i, j] = num / den
    return out


class BilateralBlur(nn.Module):
    """Module form of :func:`bilateral_blur`; stores the settings.

    ``forward(ao (B,1,H,W), depth (B,1,H,W), normal=None (B,3,H,W), mask=None)``.
    """

    def __init__(self, kernel_size: int = 7, sigma_space: float = 2.0, sigma_depth: float = 0.05,
                 sigma_normal: float = 0.4):
        super().__init__()
        self.kernel_size, self.sigma_space = kernel_size, sigma_space
        self.sigma_depth, self.sigma_normal = sigma_depth, sigma_normal

    def forward(self, ao, depth, normal=None, mask=None):
        return bilateral_blur(ao, depth, normal, kernel_size=self.kernel_size, sigma_space=self.sigma_space,
                              sigma_depth=self.sigma_depth, sigma_normal=self.sigma_normal, mask=mask)

    def extra_repr(self) -> str:
        return (f"kernel_size={self.kernel_size}, sigma_space={self.sigma_space}, "
                f"sigma_depth={self.sigma_depth}, sigma_normal={self.sigma_normal}")


# -------------------------------------------------------------------------------------- temporal
def _batch_matrices(m, name: str, B: int, like: torch.Tensor) -> torch.Tensor:
    """A finite ``(4, 4)`` or ``(1 or B, 4, 4)`` float matrix on ``like``'s device → ``(B, 4, 4)`` in
    ``like``'s dtype (expanded, not copied)."""
    check_tensor(m, name)
    if m.dim() == 2:
        check_shape(m, name, (4, 4), floating=True)
        m = m[None]
    check_shape(m, name, (None, 4, 4), floating=True)
    if m.shape[0] not in (1, B):
        raise ValueError(f"{name}: expected batch 1 or {B}, got {m.shape[0]}")
    if m.device != like.device:
        raise ValueError(f"{name}: expected device {like.device}, got {m.device}")
    check_finite(m, name)
    return m.to(like.dtype).expand(B, 4, 4)


def _prev_view_proj(prev, B: int, like: torch.Tensor) -> torch.Tensor:
    m = prev.proj @ prev.view if isinstance(prev, Camera) else prev
    return _batch_matrices(m, "prev_view_proj", B, like)


def _current_view(gbuffer, view, B: int, like: torch.Tensor) -> torch.Tensor:
    if view is None:
        if gbuffer.camera is None:
            raise ValueError("view: expected a (B, 4, 4) world→view matrix when gbuffer.camera is None, got None")
        view = gbuffer.camera.view
    return _batch_matrices(view, "view", B, like)


#: ``history_mode`` of :func:`temporal_accumulate`: how the history is read at the reprojected point
HISTORY_MODES = ("bilinear", "nearest")


def _check_history_mode(history_mode) -> str:
    return check_choice(history_mode, "history_mode", HISTORY_MODES)


def _check_temporal(ao, history, gbuffer, prev_view_proj, prev_depth, alpha, depth_tolerance, view):
    B, H, W = _check_ao(ao)
    for n in ("position", "mask"):
        if not hasattr(gbuffer, n):
            raise TypeError(f"gbuffer: expected a GBuffer, got {type(gbuffer).__name__}")
    check_shape(gbuffer.position, "gbuffer.position", (B, 3, H, W), floating=True)
    check_shape(gbuffer.mask, "gbuffer.mask", (B, 1, H, W))
    check_same_device_dtype(ao, "ao", **{"gbuffer.position": gbuffer.position})
    if history is not None:
        hd = check_shape(history, "history", (B, 1, "Hp", "Wp"), floating=True)
        check_shape(prev_depth, "prev_depth", (B, 1, hd["Hp"], hd["Wp"]), floating=True)
        check_same_device_dtype(ao, "ao", history=history, prev_depth=prev_depth)
    a = as_batch_param(alpha, "alpha", B, like=ao)
    if not bool(((a.detach() > 0) & (a.detach() <= 1)).all()):
        raise ValueError(f"alpha: expected values in (0, 1], got {a.detach().tolist()}")
    if isinstance(depth_tolerance, bool) or not isinstance(depth_tolerance, (int, float)):
        raise TypeError(f"depth_tolerance: expected a float, got {type(depth_tolerance).__name__}")
    check_positive(depth_tolerance, "depth_tolerance")
    # reprojection (clip coordinates, grids, lookups, blend: ~40 values per pixel) + half-dtype copies
    hist_px = 0 if history is None else B * history.shape[2] * history.shape[3]
    check_alloc((B * H * W * 40 + hist_px * 2) * compute_dtype(ao.dtype).itemsize,
                f"ao/history ({B} view(s) of {W} x {H} pixels)", device=ao.device)
    m = gbuffer.mask.bool()
    flags = [(~torch.isfinite(gbuffer.position.detach()) & m).any(), (~torch.isfinite(ao.detach()) & m).any()]
    if history is not None:
        flags += [~torch.isfinite(history.detach()).all(), ~torch.isfinite(prev_depth.detach()).all()]
    if bool(torch.stack(flags).any()):  # one host sync for all four
        check_finite(gbuffer.position, "gbuffer.position", m)
        check_finite(ao, "ao", m)
        check_finite(history, "history")
        check_finite(prev_depth, "prev_depth")
    return B, H, W, a


def reproject(position: torch.Tensor, view: torch.Tensor, prev_view_proj: torch.Tensor):
    """Current view-space points → previous frame's NDC ``xy`` and linear depth.

    Args:
        position: ``(B, 3, H, W)`` current view-space positions.
        view: ``(B, 4, 4)`` current world→view.
        prev_view_proj: ``(B, 4, 4)`` previous ``proj @ view`` (OpenGL perspective).

    Returns:
        ``ndc (B, H, W, 2)`` (finite: 0 where the point is behind the previous camera) and
        ``w (B, H, W)`` = previous clip ``w`` = the previous linear depth ``−z_prev`` for a
        perspective ``proj``.
    """
    inv, info = torch.linalg.inv_ex(view)
    if bool((info != 0).any()):
        raise ValueError(f"view: expected invertible world→view matrices, got {int((info != 0).sum())} singular")
    M = prev_view_proj @ inv  # current view → previous clip
    p = position.permute(0, 2, 3, 1)  # (B, H, W, 3)
    clip = torch.einsum("bij,bhwj->bhwi", M[:, :, :3], p) + M[:, None, None, :, 3]
    w = clip[..., 3]
    front = w > 1e-6
    w_safe = torch.where(front, w, torch.ones_like(w))
    ndc = torch.where(front[..., None], clip[..., :2] / w_safe[..., None], torch.zeros_like(clip[..., :2]))
    return ndc, w


def temporal_accumulate(ao: torch.Tensor, history: torch.Tensor | None, gbuffer, prev_view_proj,
                        prev_depth: torch.Tensor | None, *, alpha=0.1, depth_tolerance: float = 0.05,
                        view: torch.Tensor | None = None, history_mode: str = "bilinear"):
    r"""Temporal accumulation of SSAO: a reprojected exponential moving average with disocclusion rejection.

    Each frame the caller renders ``ao`` with a new noise rotation (``ssao(..., seed=frame)``); this
    blends it into the history (Frictional Games, "SSAO and temporal blur"; GTAO's temporal filter)::

        p_prev   = prev_view_proj · view⁻¹ · [position; 1]        # current view → previous clip
        valid    = mask ∧ w_prev > 0 ∧ |ndc_prev.xy| < 1
                   ∧ prev_depth(ndc_prev) > 0 ∧ |w_prev − prev_depth(ndc_prev)| ≤ depth_tolerance · w_prev
        new      = valid ? (1 − alpha) · history(ndc_prev) + alpha · ao : ao

    ``w_prev`` (the previous clip ``w``) is the point's linear depth in the previous frame; the
    previous depth buffer is read with the nearest texel, the history bilinearly (``history_mode``).
    A pixel whose surface was hidden (or off-screen) in the previous frame fails the test and
    restarts from the current frame. With ``alpha = 1/(k+1)`` at frame ``k`` on a static camera the
    history is exactly the running mean over the rotations.

    Args:
        ao: ``(B, 1, H, W)`` this frame's AO.
        history: ``(B, 1, Hp, Wp)`` previous accumulated AO, or None on the first frame (then
            ``(ao, all-False)`` is returned).
        gbuffer: the current :class:`~ssao_torch.gbuffer.GBuffer` (``position`` view space, ``mask``).
        prev_view_proj: previous frame's ``proj @ view`` ``(B, 4, 4)``/``(4, 4)``, or its
            :class:`~ssao_torch.camera.Camera`.
        prev_depth: ``(B, 1, Hp, Wp)`` previous linear depth ``−z`` (0 = background).
        alpha: blend weight of the current frame in (0, 1]: float, 0-d or ``(B,)`` tensor.
        depth_tolerance: relative depth tolerance (> 0) of the disocclusion test.
        view: ``(B, 4, 4)`` current world→view; default ``gbuffer.camera.view``.
        history_mode: ``"bilinear"`` or ``"nearest"`` history lookup.

    Returns:
        ``(new_history (B, 1, H, W), valid (B, 1, H, W) bool)``; differentiable w.r.t. ``ao`` and
        ``history``; ``ao``'s dtype (half dtypes are computed in float32). ``ValueError`` for
        NaN/inf in ``gbuffer.position``/``ao`` on covered pixels or anywhere in ``history`` and
        ``prev_depth`` (one host sync for the four).
    """
    _check_history_mode(history_mode)
    B, H, W, a = _check_temporal(ao, history, gbuffer, prev_view_proj, prev_depth, alpha, depth_tolerance, view)
    mask = gbuffer.mask.bool()
    if history is None:
        return ao, torch.zeros_like(mask)
    out_dtype, cdt = ao.dtype, compute_dtype(ao.dtype)
    ao_c, history, prev_depth, a = ao.to(cdt), history.to(cdt), prev_depth.to(cdt), a.to(cdt)
    V = _current_view(gbuffer, view, B, ao_c)
    PV = _prev_view_proj(prev_view_proj, B, ao_c)
    ndc, w = reproject(gbuffer.position.to(cdt), V, PV)
    inside = (w > 1e-6) & (ndc.abs() < 1).all(-1)
    grid = ndc_to_grid(torch.where(inside[..., None], ndc, torch.zeros_like(ndc)))
    d_prev = F.grid_sample(prev_depth, grid, mode="nearest", padding_mode="border", align_corners=False)[:, 0]
    h_prev = F.grid_sample(history, grid, mode=history_mode, padding_mode="border", align_corners=False)
    valid = inside & (d_prev > 0) & ((w - d_prev).abs() <= depth_tolerance * w)
    valid = valid[:, None] & mask
    a = a.view(B, 1, 1, 1)
    blended = (1 - a) * h_prev + a * ao_c
    return torch.where(valid, blended.to(out_dtype), ao), valid


def temporal_accumulate_loop(ao, history, gbuffer, prev_view_proj, prev_depth, *, alpha=0.1,
                             depth_tolerance: float = 0.05, view=None, history_mode: str = "bilinear"):
    """Per-pixel loop of :func:`temporal_accumulate` (slow, for tests): the same signature and
    return type.

    Reprojects each pixel with explicit matrix products and picks the previous depth's texel with
    the GL rule (``floor(uv·size)``), independently of ``grid_sample``; the history is read the same
    way (``history_mode="nearest"``) or bilinearly between the four texel centres around the point
    (``"bilinear"``, clamped to the edge texels).
    """
    _check_history_mode(history_mode)
    B, H, W, a = _check_temporal(ao, history, gbuffer, prev_view_proj, prev_depth, alpha, depth_tolerance, view)
    mask = gbuffer.mask.bool()
    valid = torch.zeros_like(mask)
    if history is None:
        return ao, valid
    V = _current_view(gbuffer, view, B, ao)
    PV = _prev_view_proj(prev_view_proj, B, ao)
    Hp, Wp = history.shape[-2:]
    out = ao.clone()

    def bilinear(img, x, y):
        """``img (Hp, Wp)`` at NDC ``(x, y)``: texel centres at ``(col + ½, row + ½)`` (row 0 on top)."""
        fx = min(max((x * 0.5 + 0.5) * Wp - 0.5, 0.0), Wp - 1.0)
        fy = min(max((0.5 - y * 0.5) * Hp - 0.5, 0.0), Hp - 1.0)
        x0, y0 = int(math.floor(fx)), int(math.floor(fy))
        tx, ty = fx - x0, fy - y0
        v = img.new_zeros(())
        for yy, wy in ((y0, 1.0 - ty), (y0 + 1, ty)):
            for xx, wx in ((x0, 1.0 - tx), (x0 + 1, tx)):
                if yy < Hp and xx < Wp and wy * wx != 0.0:
                    v = v + wy * wx * img[yy, xx]
        return v

    for b in range(B):
        inv = torch.linalg.inv(V[b])
        for i in range(H):
            for j in range(W):
                if not mask[b, 0, i, j]:
                    continue
                pw = inv @ torch.cat([gbuffer.position[b, :, i, j], ao.new_ones(1)])
                c = PV[b] @ pw
                if not c[3] > 1e-6:
                    continue
                x, y = c[0] / c[3], c[1] / c[3]
                if not (abs(x) < 1 and abs(y) < 1):
                    continue
                tx = min(int(math.floor((x * 0.5 + 0.5) * Wp)), Wp - 1)
                ty = min(int(math.floor((y * 0.5 + 0.5) * Hp)), Hp - 1)
                row = Hp - 1 - ty
                d = prev_depth[b, 0, row, tx]
                if not (d > 0 and abs(c[3] - d) <= depth_tolerance * c[3]):
                    continue
                valid[b, 0, i, j] = True
                h = history[b, 0, row, tx] if history_mode == "nearest" else bilinear(history[b, 0], float(x), float(y))
                out[b, 0, i, j] = (1 - a[b]) * h + a[b] * ao[b, 0, i, j]
    return out, valid


class TemporalAccumulation(nn.Module):
    """Module form of :func:`temporal_accumulate`; stores ``alpha``, ``depth_tolerance``, ``history_mode``.

    ``forward(ao, history, gbuffer, prev_view_proj, prev_depth, view=None) -> (new_history, valid)``.
    It keeps no state: the caller owns the history (and the previous depth / view-projection).
    """

    def __init__(self, alpha: float = 0.1, depth_tolerance: float = 0.05, history_mode: str = "bilinear"):
        super().__init__()
        self.alpha, self.depth_tolerance, self.history_mode = alpha, depth_tolerance, history_mode

    def forward(self, ao, history, gbuffer, prev_view_proj, prev_depth, view=None):
        return temporal_accumulate(ao, history, gbuffer, prev_view_proj, prev_depth, alpha=self.alpha,
                                   depth_tolerance=self.depth_tolerance, view=view, history_mode=self.history_mode)

    def extra_repr(self) -> str:
        return f"alpha={self.alpha}, depth_tolerance={self.depth_tolerance}, history_mode={self.history_mode!r}"
