"""A brute-force screen-space yardstick: many cosine-weighted rays marched through the depth buffer.

Not a product path: it measures the best a single-layer depth buffer allows. Per covered pixel
with view-space position ``p`` and normal ``n`` (OpenGL view space, looking down −Z):

* ``rays`` cosine-weighted directions about ``n``: ``u₁ = (k + ½)/rays``, ``u₂ = frac(k·φ⁻¹ + ξ)``
  (``φ`` the golden ratio, ``ξ`` the pixel's R2 noise of the 4×4 tile, see
  :func:`ssao_torch.gtao.gtao_noise`), direction ``(√u₁ cos 2πu₂, √u₁ sin 2πu₂, √(1 − u₁))`` in the
  frame ``(t, b, n)`` with ``t = normalize(a − n(a·n))``, ``a = e_x`` if ``|n_x| < 0.9`` else ``e_y``;
* ``steps`` points per ray at distances ``radius · (i + η)/steps`` (``η`` the pixel's second noise
  value: stratified jitter), ``q = p + bias_n · n + t · dir`` (``bias_n = bias``: the start is
  lifted off the surface by the bias along the normal);
* each point is projected with ``proj`` (pixel centres at +0.5, row 0 top); off-screen points and
  points at or behind the eye plane see nothing; the depth buffer's ``d_s`` (linear depth ``−z``;
  ``"nearest"`` = GL_NEAREST, ``"bilinear"`` = ``grid_sample``; background reads as far) occludes
  the point when ``d_s < d_q < d_s + thickness`` (``d_q = −q.z``: the point lies behind the stored
  surface, by less than the assumed thickness);
* a ray is occluded when any of its points is; ``ao = 1 − (occluded rays)/rays``; background 1.

``tau > 0`` relaxes both comparisons by sigmoids of temperature ``tau · radius`` and the "any" by
``1 − Π(1 − occ)`` (exact at ``tau = 0``): gradients to ``radius``, ``thickness``, ``bias`` and
the G-buffer. Rays are processed in chunks (memory ``O(chunk · steps · H · W)``).
:func:`raymarch_ao_loop` is the slow per-pixel loop.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ._checks import (as_batch_param, check_choice, check_finite, check_mask, check_proj, check_same_device_dtype,
                      check_shape, compute_dtype)
from ._math import finite_grid
from .gtao import gtao_noise

__all__ = ["RaymarchSettings", "raymarch_ao", "LOOKUPS"]

LOOKUPS = ("nearest", "bilinear")
_GOLDEN = 0.6180339887498949
_W_EPS = 1e-6
_POINTS = 2 ** 20


def _chk(value, name: str, rule: str):
    if isinstance(value, torch.Tensor):
        if value.dim() > 1 or not value.is_floating_point():
            raise ValueError(f"{name}: expected a float or a floating tensor of shape () or (B,), got "
                             f"{value.dtype} {tuple(value.shape)}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}: expected a float, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v) or (rule == "> 0" and v <= 0) or (rule == ">= 0" and v < 0):
        raise ValueError(f"{name}: expected a finite float {rule}, got {v}")
    return v


@dataclass(frozen=True, eq=False)
class RaymarchSettings:
    """Settings of :func:`raymarch_ao`.

    Attributes:
        radius: ray length, world units, ``> 0`` (the reference's ``max_distance``). Default 0.5.
        thickness: assumed thickness behind each depth-buffer surface, world units, ``> 0``.
            Default 0.1 (0.2 radius).
        bias: start offset along the normal, world units, ``>= 0``. Default 0.005.
        rays: directions per pixel, 1–4096. Default 128.
        steps: points per ray, 1–256. Default 16.
        lookup: ``"nearest"`` or ``"bilinear"``. Default ``"bilinear"`` (interpolated depth: far less
            false self-occlusion on slanted surfaces at low resolution than the nearest texel).
        tau: relaxation temperature relative to ``radius``, ``>= 0`` (0 = exact). Default 0.
    """

    radius: float | torch.Tensor = 0.5
    thickness: float | torch.Tensor = 0.1
    bias: float | torch.Tensor = 0.005
    rays: int = 128
    steps: int = 16
    lookup: str = "bilinear"
    tau: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "radius", _chk(self.radius, "radius", "> 0"))
        object.__setattr__(self, "thickness", _chk(self.thickness, "thickness", "> 0"))
        object.__setattr__(self, "bias", _chk(self.bias, "bias", ">= 0"))
        for name, hi in (("rays", 4096), ("steps", 256)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int in [1, {hi}], got {type(v).__name__}")
            if not 1 <= v <= hi:
                raise ValueError(f"{name}: expected an int in [1, {hi}], got {v}")
        check_choice(self.lookup, "lookup", LOOKUPS)
        t = self.tau
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (math.isfinite(t) and t >= 0):
            raise ValueError(f"tau: expected a finite float >= 0, got {t!r}")
        object.__setattr__(self, "tau", float(t))

    def replace(self, **changes) -> "RaymarchSettings":
        return dataclasses.replace(self, **changes)

    @classmethod
    def scaled(cls, distance: float, **changes) -> "RaymarchSettings":
        """``radius = distance``, ``thickness = 0.2·distance``, ``bias = 0.01·distance``, the rest as given."""
        d = _chk(distance, "distance", "> 0")
        return cls(**{"radius": d, "thickness": 0.2 * d, "bias": 0.01 * d, **changes})


def _directions(rays: int, dtype, device) -> torch.Tensor:
    """``(rays, 2)``: ``(u₁, u₂₀)`` before the per-pixel rotation."""
    k = torch.arange(rays, dtype=torch.float64)
    u1 = (k + 0.5) / rays
    u2 = torch.frac(k * _GOLDEN)
    return torch.stack((u1, u2), dim=1).to(dtype=dtype, device=device)


def _frame(n: torch.Tensor):
    """``(t, b)`` of unit normals ``n (B, 3, H, W)``."""
    ex = n.new_tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
    ey = n.new_tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1)
    a = torch.where(n[:, 0:1].abs() < 0.9, ex, ey)
    t = a - n * (a * n).sum(1, keepdim=True)
    t = t / t.norm(dim=1, keepdim=True)
    b = torch.linalg.cross(n, t, dim=1)
    return t, b


def _prepare(position, normal, proj, settings, mask):
    from .gbuffer import GBuffer, unpack_gbuffer

    if not isinstance(settings, RaymarchSettings):
        raise TypeError(f"settings: expected a RaymarchSettings, got {type(settings).__name__}")
    if isinstance(position, GBuffer):
        position, normal, proj, mask = unpack_gbuffer(position, normal, proj, mask)
    dims = check_shape(position, "position", ("B", 3, "H", "W"), floating=True)
    B, H, W = dims["B"], dims["H"], dims["W"]
    check_shape(normal, "normal", (B, 3, H, W), floating=True)
    check_same_device_dtype(position, "position", normal=normal)
    proj = check_proj(proj, B, position, perspective=True)
    covered = position[:, 2:3] < 0 if mask is None else check_mask(mask, (B, H, W), position)
    check_finite(position, "position", where=covered)
    check_finite(normal, "normal", where=covered)
    cdt = compute_dtype(position.dtype)
    n2 = (normal.detach().to(cdt) ** 2).sum(1, keepdim=True)
    if bool((covered & ~(n2 > 0)).any()):
        raise ValueError("normal: expected non-zero normals on covered pixels")
    pos, nrm, proj = position.to(cdt), normal.to(cdt), proj.to(cdt)
    prm = {}
    for name, rule in (("radius", "> 0"), ("thickness", "> 0"), ("bias", ">= 0")):
        t = as_batch_param(getattr(settings, name), name, B, like=pos)
        td = t.detach()
        if not bool(torch.isfinite(td).all()) or (rule == "> 0" and bool((td <= 0).any())) or \
                (rule == ">= 0" and bool((td < 0).any())):
            raise ValueError(f"{name}: expected finite values {rule}, got {td.tolist()}")
        prm[name] = t
    return pos, nrm, proj, covered, prm, position.dtype


def raymarch_ao(position, settings: RaymarchSettings | None = None, normal=None, proj=None, *, mask=None,
                chunk: int | None = None) -> torch.Tensor:
    """Ray-marched screen-space AO (see the module docstring).

    Args:
        position: a :class:`~ssao_torch.gbuffer.GBuffer` or ``(B, 3, H, W)`` view-space positions.
        settings: :class:`RaymarchSettings` (default ``RaymarchSettings()``).
        normal: ``(B, 3, H, W)`` view-space normals (normalised here).
        proj: ``(4, 4)``/``(B, 4, 4)`` OpenGL perspective.
        mask: ``(B, 1, H, W)`` bool coverage (default: the GBuffer's, else ``z < 0``).
        chunk: rays per chunk (default: about ``2^20`` points per chunk).

    Returns:
        ``(B, 1, H, W)`` in ``[0, 1]``, 1 = unoccluded, background 1, in the input's dtype.
    """
    settings = RaymarchSettings() if settings is None else settings
    pos, nrm, proj, covered, prm, out_dtype = _prepare(position, normal, proj, settings, mask)
    B, _, H, W = pos.shape
    R, M, tau = settings.rays, settings.steps, settings.tau
    if chunk is None:
        chunk = max(1, min(R, _POINTS // max(1, B * H * W * M)))
    elif isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected an int >= 1 or None, got {chunk!r}")
    one = torch.ones((), dtype=pos.dtype)
    ez = pos.new_tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    n = torch.where(covered, nrm, ez)
    n = n / n.norm(dim=1, keepdim=True)
    p = torch.where(covered, pos, pos.new_tensor([0.0, 0.0, -1.0]).view(1, 3, 1, 1))
    t, b = _frame(n)
    depth = -p[:, 2:3]
    far = torch.exp2(torch.ceil(torch.log2(depth.detach().amax().clamp_min(1.0) + 2 * prm["radius"].detach().amax()
                                          + prm["thickness"].detach().amax() + 1.0)))
    tex = torch.where(covered, depth, far)                         # (B, 1, H, W)
    noise = gtao_noise(H, W, "tile4", dtype=pos.dtype, device=pos.device)
    rot, jit = noise[..., 0], noise[..., 1]                        # (H, W)
    dirs = _directions(R, pos.dtype, pos.device)
    rad, thick, bias = (prm[k].view(B, 1, 1, 1, 1) for k in ("radius", "thickness", "bias"))
    start = p + n * prm["bias"].view(B, 1, 1, 1)                   # (B, 3, H, W)
    steps_t = ((torch.arange(M, dtype=pos.dtype, device=pos.device).view(M, 1, 1) + jit) / M)   # (M, H, W)
    occ_sum = torch.zeros(B, H, W, dtype=pos.dtype, device=pos.device)
    for r0 in range(0, R, chunk):
        d = dirs[r0:r0 + chunk]                                     # (C, 2)
        C = d.shape[0]
        u1 = d[:, 0].view(C, 1, 1)
        u2 = d[:, 1].view(C, 1, 1) + rot                            # (C, H, W)
        u2 = u2 - torch.floor(u2)
        rr, th = torch.sqrt(u1), 2 * math.pi * u2
        lx, ly, lz = rr * torch.cos(th), rr * torch.sin(th), torch.sqrt(1 - u1).expand_as(th)
        # view-space direction (B, C, 3, H, W)
        dv = (lx[None, :, None] * t[:, None] + ly[None, :, None] * b[:, None] + lz[None, :, None] * n[:, None])
        # points (B, C, M, 3, H, W)
        q = start[:, None, None] + dv[:, :, None] * (steps_t[None, None, :, None] * rad.view(B, 1, 1, 1, 1, 1))
        qx, qy, qz = q[:, :, :, 0], q[:, :, :, 1], q[:, :, :, 2]    # (B, C, M, H, W)
        Pm = proj.view(B, 1, 1, 4, 4, 1, 1)
        cx = Pm[..., 0, 0, :, :] * qx + Pm[..., 0, 1, :, :] * qy + Pm[..., 0, 2, :, :] * qz + Pm[..., 0, 3, :, :]
        cy = Pm[..., 1, 0, :, :] * qx + Pm[..., 1, 1, :, :] * qy + Pm[..., 1, 2, :, :] * qz + Pm[..., 1, 3, :, :]
        w = -qz
        front = w > _W_EPS
        wc = w.clamp_min(_W_EPS)
        gx, gy = cx / wc, -cy / wc
        inside = front & (gx.abs() <= 1) & (gy.abs() <= 1)
        grid = torch.stack((gx.clamp(-1, 1), gy.clamp(-1, 1)), dim=-1).reshape(B, C * M * H, W, 2)
        if settings.lookup == "nearest":
            # GL_NEAREST: texel floor(uv · size), clamped (uv = ndc/2 + 1/2), as the SSAO shader does
            with torch.no_grad():
                tx = ((gx * 0.5 + 0.5) * W).floor().clamp(0, W - 1)
                ty = ((gy * 0.5 + 0.5) * H).floor().clamp(0, H - 1)     # gy top-down: row index directly
                idx = (ty * W + tx).long().reshape(B, -1)
            ds = torch.gather(tex.reshape(B, -1), 1, idx).reshape(B, C, M, H, W)
        else:
            ds = F.grid_sample(tex, finite_grid(grid) if torch.is_grad_enabled() else grid, mode="bilinear",
                               padding_mode="border", align_corners=False).reshape(B, C, M, H, W)
        dq = w
        if tau == 0.0:
            o = ((dq > ds) & (dq < ds + thick) & inside).to(pos.dtype)
            ray = o.amax(dim=2)
        else:
            T = tau * rad
            o = torch.sigmoid((dq - ds) / T) * torch.sigmoid((ds + thick - dq) / T) * inside.to(pos.dtype)
            ray = 1.0 - torch.prod(1.0 - o, dim=2)
        occ_sum = occ_sum + ray.sum(dim=1)
    ao = 1.0 - occ_sum[:, None] / R
    return torch.where(covered, ao, one).to(out_dtype)


def raymarch_ao_loop(position, settings: RaymarchSettings | None = None, normal=None, proj=None, *, mask=None,
                     chunk=None) -> torch.Tensor:
    """:func:`raymarch_ao` as a per-pixel, per-ray, per-step Python loop (float64; slow, for tests)."""
    settings = RaymarchSettings() if settings is None else settings
    pos, nrm, proj, covered, prm, out_dtype = _prepare(position, normal, proj, settings, mask)
    B, _, H, W = pos.shape
    dev = pos.device
    P = proj.detach().double().cpu().tolist()
    pp, nn_, cov = pos.detach().double().cpu(), nrm.detach().double().cpu(), covered.cpu()
    depth = (-pp[:, 2]).tolist()
    prmf = {k: v.detach().double().cpu().tolist() for k, v in prm.items()}
    far = 2.0 ** math.ceil(math.log2(max((-pp[:, 2])[cov[:, 0]].max().item() if cov.any() else 0.0, 1.0)
                                     + 2 * max(prmf["radius"]) + max(prmf["thickness"]) + 1.0))
    noise = gtao_noise(H, W, "tile4", dtype=torch.float64).tolist()
    dirs = _directions(settings.rays, torch.float64, "cpu").tolist()
    R, M, tau = settings.rays, settings.steps, settings.tau
    sig = lambda x: 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))
    out = torch.ones(B, 1, H, W, dtype=torch.float64)
    for bi in range(B):
        rad, thick, bias = prmf["radius"][bi], prmf["thickness"][bi], prmf["bias"][bi]

        def surf(gx, gy):
            if settings.lookup == "nearest":
                tx = min(max(math.floor((gx * 0.5 + 0.5) * W), 0), W - 1)
                ty = min(max(math.floor((gy * 0.5 + 0.5) * H), 0), H - 1)
                return depth[bi][ty][tx] if cov[bi, 0, ty, tx] else far
            ix = min(max(((gx + 1) * W - 1) / 2, 0.0), W - 1.0)
            iy = min(max(((gy + 1) * H - 1) / 2, 0.0), H - 1.0)
            x0, y0 = math.floor(ix), math.floor(iy)
            fx, fy = ix - x0, iy - y0
            acc = 0.0
            for yy, wy in ((y0, 1 - fy), (y0 + 1, fy)):
                for xx, wx in ((x0, 1 - fx), (x0 + 1, fx)):
                    if 0 <= yy < H and 0 <= xx < W:
                        acc += wy * wx * (depth[bi][yy][xx] if cov[bi, 0, yy, xx] else far)
            return acc

        for i in range(H):
            for j in range(W):
                if not cov[bi, 0, i, j]:
                    continue
                p = pp[bi, :, i, j].tolist()
                n = nn_[bi, :, i, j].tolist()
                ln = math.sqrt(sum(c * c for c in n))
                n = [c / ln for c in n]
                a = [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0]
                an = sum(x * y for x, y in zip(a, n))
                t = [a[k] - n[k] * an for k in range(3)]
                lt = math.sqrt(sum(c * c for c in t))
                t = [c / lt for c in t]
                b = [n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2], n[0] * t[1] - n[1] * t[0]]
                rot, jit = noise[i][j]
                occ = 0.0
                for u1, u20 in dirs:
                    u2 = u20 + rot
                    u2 -= math.floor(u2)
                    rr, th = math.sqrt(u1), 2 * math.pi * u2
                    loc = (rr * math.cos(th), rr * math.sin(th), math.sqrt(1 - u1))
                    dv = [loc[0] * t[k] + loc[1] * b[k] + loc[2] * n[k] for k in range(3)]
                    free = 1.0
                    hit = False
                    for m in range(M):
                        dist = rad * ((m + jit) / M)
                        q = [p[k] + n[k] * bias + dv[k] * dist for k in range(3)]
                        c = [sum(P[bi][r][k] * q[k] for k in range(3)) + P[bi][r][3] for r in range(4)]
                        w = -q[2]
                        front = w > _W_EPS
                        wc = max(w, _W_EPS)
                        gx, gy = c[0] / wc, -c[1] / wc
                        inside = front and abs(gx) <= 1 and abs(gy) <= 1
                        ds = surf(min(max(gx, -1.0), 1.0), min(max(gy, -1.0), 1.0))
                        if tau == 0.0:
                            hit = hit or (inside and ds < w < ds + thick)
                        else:
                            T = tau * rad
                            o = sig((w - ds) / T) * sig((ds + thick - w) / T) * (1.0 if inside else 0.0)
                            free *= 1.0 - o
                    occ += (1.0 if hit else 0.0) if tau == 0.0 else 1.0 - free
                out[bi, 0, i, j] = 1.0 - occ / R
    return out.to(dev, out_dtype)
