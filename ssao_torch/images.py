"""Writing tensors as PNGs: the visualisations of G-buffers, AO and errors.

All functions take one view, ``(C, H, W)`` or ``(H, W)`` (row 0 = top), and return or write
8-bit images. Values are clamped to [0, 1] first; NaN is refused, not written.
:func:`write_reference_outputs` writes a (batched) reference AO result: PNGs, npz and JSON.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ._checks import check_shape
from ._io import atomic_write

__all__ = ["to_uint8", "save_png", "depth_to_rgb", "normal_to_rgb", "position_to_rgb", "heatmap", "hstack",
           "write_reference_outputs"]


def _as_chw(img: torch.Tensor, name: str) -> torch.Tensor:
    if not isinstance(img, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(img).__name__}")
    t = img.detach().cpu()
    t = t.float() / 255.0 if t.dtype == torch.uint8 else t.float()
    if t.dim() == 2:
        t = t[None]
    if t.dim() != 3 or t.shape[0] not in (1, 3, 4):
        raise ValueError(f"{name}: expected shape (H, W) or (C, H, W) with C in (1, 3, 4), got {tuple(img.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got {int((~torch.isfinite(t)).sum())} non-finite")
    return t


def to_uint8(img: torch.Tensor) -> np.ndarray:
    """``(C, H, W)``/``(H, W)`` float in [0, 1] (or uint8) → ``(H, W, C)``/``(H, W)`` uint8 (clamped, rounded)."""
    t = _as_chw(img, "img")
    a = (t.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy()
    return a[..., 0] if a.shape[2] == 1 else a


def save_png(img: torch.Tensor, path) -> Path:
    """Write one view ``img`` (``(C, H, W)`` or ``(H, W)``, C in 1/3/4, floats in [0, 1] already
    display-encoded, e.g. sRGB from :func:`ssao_torch.shading.render_shaded_frame`, or uint8) as an
    8-bit PNG; returns the path. NaN raises ``ValueError`` (before anything is written).

    The write is atomic (:func:`ssao_torch._io.atomic_write`): an interrupted run never leaves a
    truncated PNG, and an existing file is replaced only once the new one is complete."""
    from PIL import Image

    im = Image.fromarray(to_uint8(img))
    return atomic_write(Path(path), lambda tmp: im.save(tmp, format="PNG"))


def depth_to_rgb(depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``depth (1, H, W)``, ``mask (1, H, W)`` → ``(3, H, W)``: near bright, far dark, background black.

    Uses log depth normalised between the covered pixels' 1st and 99th percentiles.
    """
    if tuple(mask.shape) != tuple(depth.shape) or depth.dim() != 3 or depth.shape[0] != 1:
        raise ValueError(f"depth/mask: expected two (1, H, W) tensors, got {tuple(depth.shape)} and {tuple(mask.shape)}")
    d = _as_chw(torch.where(mask.bool(), depth, torch.zeros((), dtype=depth.dtype)), "depth")[0]
    m = mask[0].bool()
    out = torch.zeros(3, *d.shape)
    if m.any():
        ld = torch.log(d[m].clamp_min(1e-12))
        lo, hi = torch.quantile(ld, 0.01), torch.quantile(ld, 0.99)
        v = 1.0 - ((torch.log(d.clamp_min(1e-12)) - lo) / (hi - lo).clamp_min(1e-12)).clamp(0, 1)
        v = 0.1 + 0.9 * v
        out[:] = torch.where(m, v, torch.zeros_like(v))
    return out


def normal_to_rgb(normal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``normal (3, H, W)`` unit view-space → ``(3, H, W)`` as ``n·0.5 + 0.5``; background black."""
    return torch.where(mask.bool(), normal.detach().float() * 0.5 + 0.5, torch.zeros(()))


def position_to_rgb(position: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``position (3, H, W)`` view space → ``(3, H, W)``, each axis normalised over covered pixels."""
    p = position.detach().float()
    m = mask.bool()[0]
    out = torch.zeros_like(p)
    if m.any():
        for c in range(3):
            v = p[c][m]
            lo, hi = v.min(), v.max()
            out[c] = ((p[c] - lo) / (hi - lo).clamp_min(1e-12)).clamp(0, 1)
    return torch.where(m, out, torch.zeros(()))


def heatmap(value: torch.Tensor, vmax: float = 0.5, cmap: str = "magma") -> torch.Tensor:
    """``(H, W)`` or ``(1, H, W)`` non-negative values → ``(3, H, W)`` colour map (0 → dark, vmax → bright)."""
    import matplotlib

    v = _as_chw(value, "value")[0]
    if not vmax > 0:
        raise ValueError(f"vmax: expected > 0, got {vmax}")
    rgba = matplotlib.colormaps[cmap]((v / vmax).clamp(0, 1).numpy())
    return torch.from_numpy(rgba[..., :3]).permute(2, 0, 1).float()


def hstack(images: list[torch.Tensor], gap: int = 2) -> torch.Tensor:
    """Place ``(C, H, W)`` / ``(H, W)`` images of one height side by side (grey promoted to RGB)."""
    if not images:
        raise ValueError("images: expected at least one image, got an empty list")
    chw = [_as_chw(im, f"images[{i}]") for i, im in enumerate(images)]
    chw = [t.expand(3, -1, -1) if t.shape[0] == 1 else t[:3] for t in chw]
    H = chw[0].shape[1]
    for i, t in enumerate(chw):
        if t.shape[1] != H:
            raise ValueError(f"images[{i}]: expected height {H}, got {t.shape[1]}")
    parts = []
    for i, t in enumerate(chw):
        if i:
            parts.append(torch.ones(3, H, gap))
        parts.append(t)
    return torch.cat(parts, dim=2)


def write_reference_outputs(ao: torch.Tensor, stderr: torch.Tensor | None, out_dir, stem: str,
                            *, metadata: dict | None = None, view_ids=None) -> dict[str, list[Path] | Path]:
    """Write a reference AO result as 8-bit grey PNGs (one per view) and one npz (+ optional JSON).

    Args:
        ao: ``(B, 1, H, W)`` AO in [0, 1] (1 = white = unoccluded); written linearly, no gamma.
        stderr: ``(B, 1, H, W)`` standard errors or ``None``.
        out_dir: directory (created).
        stem: file-name stem: ``<stem>_view<v>.png`` per view (``v`` from ``view_ids``, default
            ``0..B−1``); ``<stem>.npz`` holds float32 ``ao`` (and ``stderr``), both ``(B, 1, H, W)``.
        metadata: JSON-serialisable dict written to ``<stem>.json``.
        view_ids: ``B`` ints naming the views in the PNG file names (e.g. the scene's camera indices).

    Returns:
        ``{"png": [paths], "npz": path}`` (and ``"json": path`` with metadata).
    """
    check_shape(ao, "ao", ("B", 1, "H", "W"), floating=True)
    if stderr is not None:
        check_shape(stderr, "stderr", tuple(ao.shape), floating=True)
    if not isinstance(stem, str) or not stem or "/" in stem or "\\" in stem:
        raise ValueError(f"stem: expected a non-empty file-name stem without path separators, got {stem!r}")
    a = ao.detach().cpu().float().numpy()
    if not np.isfinite(a).all():
        raise ValueError(f"ao: expected finite values, got {int((~np.isfinite(a)).sum())} non-finite")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    B = a.shape[0]
    ids = list(range(B)) if view_ids is None else [int(v) for v in view_ids]
    if len(ids) != B:
        raise ValueError(f"view_ids: expected {B} ids (one per view), got {len(ids)}")
    pngs = [save_png(ao[bi, 0], out_dir / f"{stem}_view{ids[bi]}.png") for bi in range(B)]
    arrays = {"ao": a}
    if stderr is not None:
        s = stderr.detach().cpu().float().numpy()
        if not np.isfinite(s).all():
            raise ValueError("stderr: expected finite values")
        arrays["stderr"] = s
    npz = out_dir / f"{stem}.npz"
    np.savez_compressed(npz, **arrays)
    out: dict = {"png": pngs, "npz": npz}
    if metadata is not None:
        jp = out_dir / f"{stem}.json"
        jp.write_text(json.dumps(metadata, indent=1, sort_keys=True, default=str))
        out["json"] = jp
    return out
