"""Deferred shading: many Blinn–Phong point lights, ambient × AO, tone map, sRGB, 8-bit PNG.

Everything is in **view space** (OpenGL: camera at the origin looking down −Z; see
:mod:`ssao_torch.conventions`); images are NCHW with row 0 at the top. The pipeline is::

    hdr     = shade(position, normal, ao, lights, albedo=...)      # (B, 3, H, W) linear HDR
    display = linear_to_srgb(tone_map(hdr, "aces", exposure))       # (B, 3, H, W) in [0, 1]
    images.save_png(display[0], "frame.png")                      # 8-bit sRGB PNG

or in one call :func:`render_shaded_frame` (what ``ssao-torch shade`` uses). Everything up to the
8-bit quantisation is differentiable w.r.t. the AO image (hence the SSAO parameters that made it),
the albedo and the light parameters (positions, colours, intensities, radii).

Per light (position ``q``, colour ``c``, intensity ``I``, radius ``r``) and pixel (position ``p``,
unit normal ``n``, albedo ``ρ``), with ``d = |q − p|``, ``l = (q − p)/d``, ``v = −p/|p|``,
``h = (l + v)/|l + v|``::

    att(d)   = clamp(1 − (d/r)⁴, 0, 1)² / (d² + 1)          # UE4 windowed inverse square (Karis 2013);
                                                             # 0 at and beyond the radius, d in world units
    L_light  = I · c · att(d) · ( ρ · max(n·l, 0) + k_s · max(n·h, 0)^shininess · [n·l > 0] )
    hdr      = ambient · ρ · ao + Σ_lights L_light           # covered pixels; background elsewhere

The light sum runs in chunks of ``chunk_size`` lights (working memory ``O(B · chunk · H · W)``,
independent of the number of lights); when a gradient is recorded each chunk is checkpointed so
the backward's memory is bounded too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from ._checks import (check_alloc, check_choice, check_finite, check_finite_many, check_int, check_mask, check_positive,
                      check_same_device_dtype, check_shape, check_tensor, compute_dtype)
from ._math import to_compute
from .blur import blur_4tap
from .camera import Camera

__all__ = [
    "MAX_LIGHTS",
    "PointLights",
    "random_lights",
    "attenuation",
    "shade",
    "tone_map",
    "linear_to_srgb",
    "render_shaded_frame",
    "BlinnPhongShading",
]


#: The most lights :func:`random_lights` draws and :func:`shade` evaluates (2²⁴ ≈ 16.8 M): every
#: light is evaluated at every pixel, so beyond this the run time (not only memory) is absurd.
MAX_LIGHTS = 2 ** 24

# ----------------------------------------------------------------------------------------- lights
@dataclass(frozen=True, eq=False)
class PointLights:
    """L point lights (optionally with per-view positions).

    Attributes:
        position: ``(L, 3)`` or ``(B, L, 3)`` positions (view space for shading; world space for
            :func:`random_lights` output, see :meth:`to_view`), world units.
        color: ``(L, 3)`` linear RGB, ``>= 0``.
        intensity: ``(L,)`` scalar multipliers, ``>= 0``.
        radius: ``(L,)`` attenuation radii (world units, ``> 0``): a light contributes nothing at
            distance ``>= radius``.

    Tensors may require grad; validation looks at detached values. Bad input raises
    ``ValueError``/``TypeError`` naming the field.

    >>> lights = PointLights(torch.zeros(2, 3), torch.ones(2, 3), torch.ones(2), torch.full((2,), 5.))
    >>> len(lights)
    2
    """

    position: torch.Tensor
    color: torch.Tensor
    intensity: torch.Tensor
    radius: torch.Tensor

    def __post_init__(self):
        check_tensor(self.position, "position")
        if self.position.dim() == 2:
            L = check_shape(self.position, "position", ("L", 3), floating=True)["L"]
        else:
            L = check_shape(self.position, "position", (None, "L", 3), floating=True)["L"]
        for name, spec in (("color", (L, 3)), ("intensity", (L,)), ("radius", (L,))):
            t = getattr(self, name)
            check_tensor(t, name)
            if t.dim() != len(spec) or tuple(t.shape) != spec:
                raise ValueError(f"{name}: expected shape {spec} to match {L} lights in position "
                                 f"{tuple(self.position.shape)}, got {tuple(t.shape)}")
            if not t.is_floating_point():
                raise TypeError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
        check_same_device_dtype(self.position, "position", color=self.color, intensity=self.intensity,
                                radius=self.radius)
        if L == 0:
            raise ValueError("position: expected at least one light, got 0")
        check_finite(self.position, "position")
        check_finite(self.color, "color")
        if bool((self.color.detach() < 0).any()):
            raise ValueError(f"color: expected values >= 0, got min {float(self.color.detach().min())}")
        check_positive(self.intensity, "intensity", allow_zero=True)
        check_positive(self.radius, "radius")

    def __len__(self) -> int:
        return self.position.shape[-2]

    @property
    def num_lights(self) -> int:
        return len(self)

    @property
    def batched(self) -> bool:
        """True when ``position`` is ``(B, L, 3)``."""
        return self.position.dim() == 3

    def slice(self, start: int, stop: int) -> "PointLights":
        """Lights ``start:stop`` (keeps the batch dimension of ``position`` if any)."""
        return PointLights(self.position[..., start:stop, :], self.color[start:stop], self.intensity[start:stop],
                           self.radius[start:stop])

    def to(self, device=None, dtype=None) -> "PointLights":
        f = lambda t: t.to(device=device, dtype=dtype)
        return PointLights(f(self.position), f(self.color), f(self.intensity), f(self.radius))

    def to_view(self, view) -> "PointLights":
        """World-space lights → view space with a world→view matrix.

        Args:
            view: ``(B, 4, 4)``/``(4, 4)`` world→view matrices or a :class:`~ssao_torch.camera.Camera`.

        Returns:
            lights with ``position (B, L, 3)`` in view space (``p_view = view @ [p_world; 1]``); a
            rigid view keeps distances, so radii are unchanged.
        """
        if isinstance(view, Camera):
            view = view.view
        check_tensor(view, "view")
        if view.dim() == 2:
            view = view[None]
        check_shape(view, "view", (None, 4, 4), floating=True)
        if view.device != self.position.device:
            raise ValueError(f"view: expected device {self.position.device}, got {view.device}")
        if self.batched:
            raise ValueError("position: expected world-space (L, 3) positions to transform, got a batched "
                             f"{tuple(self.position.shape)} (already view space?)")
        V = view.to(self.position.dtype)
        p = torch.einsum("bij,lj->bli", V[:, :3, :3], self.position) + V[:, None, :3, 3]
        return PointLights(p, self.color, self.intensity, self.radius)


def _hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    k = torch.stack([(5 + h * 6) % 6, (3 + h * 6) % 6, (1 + h * 6) % 6], -1)
    return v[:, None] - v[:, None] * s[:, None] * torch.clamp(torch.minimum(k, 4 - k), 0, 1)


def random_lights(n: int, bounds, seed: int = 0, *, intensity: tuple[float, float] = (5.0, 12.0),
                  radius: tuple[float, float] | None = None, saturation: tuple[float, float] = (0.8, 1.0),
                  margin: float = 0.05, dtype=torch.float32, device=None) -> PointLights:
    """A seeded random light field in **world** space (the report's figure 6 frame).

    Positions are uniform in the box ``bounds`` shrunk by ``margin`` of its size on every side;
    colours have a uniform random hue, saturation uniform in ``saturation`` and value 1; intensity
    uniform in ``intensity``; radius uniform in ``radius`` (default: 2.5 %–7.5 % of the box
    diagonal, about 1–3 units in Sponza: 128 of them give distinct pools of light). The same ``seed`` gives the same lights on every device (drawn on the CPU).

    Args:
        n: number of lights, in ``[1, MAX_LIGHTS]``; the estimated memory (about 230 bytes per
            light) must also fit :func:`ssao_torch._checks.memory_limit` (``ValueError`` naming ``n``).
        bounds: ``(2, 3)`` box (row 0 min, row 1 max) as a tensor/nested sequence, or a
            :class:`~ssao_torch.mesh.Mesh` (its bounding box).
        seed: RNG seed.

    Returns:
        :class:`PointLights` with ``position (n, 3)`` in world space: call :meth:`PointLights.to_view`.

    >>> lights = random_lights(128, [[0., 0., 0.], [10., 5., 4.]], seed=1)
    >>> lights.position.shape, bool((lights.position[:, 0] <= 10).all())
    (torch.Size([128, 3]), True)
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1 or n > MAX_LIGHTS:
        raise ValueError(f"n: expected an int in [1, {MAX_LIGHTS}] (MAX_LIGHTS), got {n!r}")
    # float64 draws and colour temporaries (~200 B per light, measured 160) + the outputs
    check_alloc(n * (200 + 8 * getattr(dtype, "itemsize", 8)), f"n ({n} lights)", device=device)
    if hasattr(bounds, "bounds") and callable(bounds.bounds):
        bounds = bounds.bounds()
    try:
        b = torch.as_tensor(bounds.detach().cpu() if isinstance(bounds, torch.Tensor) else bounds, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as e:
        raise TypeError(f"bounds: expected a (2, 3) box (tensor or nested sequence) or a Mesh, got "
                        f"{type(bounds).__name__}") from e
    if tuple(b.shape) != (2, 3):
        raise ValueError(f"bounds: expected shape (2, 3) (min row, max row), got {tuple(b.shape)}")
    if not bool(torch.isfinite(b).all()) or not bool((b[1] >= b[0]).all()):
        raise ValueError(f"bounds: expected finite min <= max, got {b.tolist()}")
    for name, rng in (("intensity", intensity), ("saturation", saturation)) + ((("radius", radius),) if radius is not None else ()):
        if not isinstance(rng, (tuple, list)) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         for x in rng):
            raise TypeError(f"{name}: expected a range (lo, hi) of two floats, got {rng!r:.60}")
        if len(rng) != 2 or not (0 <= rng[0] <= rng[1]) or not all(math.isfinite(x) for x in rng):
            raise ValueError(f"{name}: expected a range (lo, hi) with 0 <= lo <= hi, got {rng!r}")
        if name == "saturation" and rng[1] > 1:
            raise ValueError(f"saturation: expected a range within [0, 1], got {rng!r}")
    if radius is not None and radius[0] <= 0:
        raise ValueError(f"radius: expected lo > 0, got {radius!r}")
    if isinstance(margin, bool) or not isinstance(margin, (int, float)):
        raise TypeError(f"margin: expected a float in [0, 0.5), got {type(margin).__name__}")
    if not (0 <= margin < 0.5):
        raise ValueError(f"margin: expected 0 <= margin < 0.5, got {margin!r}")
    g = torch.Generator().manual_seed(check_int(seed, "seed", minimum=-(2 ** 63), below=2 ** 64))
    size = b[1] - b[0]
    lo, hi = b[0] + margin * size, b[1] - margin * size
    u = torch.rand(n, 3, generator=g, dtype=torch.float64)
    pos = lo + u * (hi - lo)
    hue = torch.rand(n, generator=g, dtype=torch.float64)
    sat = saturation[0] + (saturation[1] - saturation[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    col = _hsv_to_rgb(hue, sat, torch.ones(n, dtype=torch.float64))
    inten = intensity[0] + (intensity[1] - intensity[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    if radius is None:
        diag = float(size.norm())
        radius = (0.025 * diag, 0.075 * diag) if diag > 0 else (1.0, 1.0)
    rad = radius[0] + (radius[1] - radius[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    f = lambda t: t.to(dtype=dtype, device=device)
    return PointLights(f(pos), f(col), f(inten), f(rad))


def attenuation(distance_sq: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """UE4 windowed inverse-square falloff ``clamp(1 − (d/r)⁴, 0, 1)² / (d² + 1)`` (Karis 2013).

    Args:
        distance_sq: squared distances ``d²`` (any shape, world units²).
        radius: radii ``r`` broadcastable against ``distance_sq``.

    Returns:
        attenuation of ``distance_sq``'s shape: 1 at ``d = 0``, 0 for ``d >= r``, smooth in between.

    >>> attenuation(torch.tensor([0., 4., 25.]), torch.tensor(5.))
    tensor([1.0000, 0.1899, 0.0000])
    """
    x = distance_sq / (radius * radius)
    window = torch.clamp(1.0 - x * x, 0.0, 1.0)
    return window * window / (distance_sq + 1.0)


_CHUNK_ELEMENTS = 1 << 22  # default working-set size of one (B, C, N) temporary, elements


def _light_chunk(M, pp, pn, pv, nv, lp, rad, inv_r2, specular: float, shininess: float):
    """Diffuse and specular radiance sums of one chunk of lights.

    Shapes: ``M (B, 3, 3N)`` = the position, normal and view-direction images side by side
    (``[P | N | V]``, each ``(B, 3, N)``); pp/pn/pv/nv ``(B, N)`` dot products ``p·p, p·n, p·v,
    n·v``; lp ``(B, C, 3)`` light positions; rad ``(B, C, 3)`` (colour × intensity); inv_r2
    ``(C,)`` = 1/radius². Returns ``(diffuse, spec)`` each ``(B, N, 3)``.

    Every per-light quantity is a dot product expanded with ``q − p``: ``(q − p)·x = q·x − p·x``,
    so the chunk needs one batched matmul and only ``(B, C, N)`` tensors, never ``(B, C, 3, N)``.
    The expansion ``d² = q·q − 2 q·p + p·p`` cancels: its float32 error is about
    ``1e-7 · (|p|² + |q|²)`` (≈ 1e-4 units² in Sponza's view space), which only matters for a light
    within ~0.01 units of a surface; float64 inputs are exact to 1e-12 (see the tests).
    """
    N = pp.shape[1]
    q = lp @ M  # (B, C, 3N): q·p | q·n | q·v
    qp, qn, qv = q[..., :N], q[..., N:2 * N], q[..., 2 * N:]
    qq = (lp * lp).sum(-1, keepdim=True)  # (B, C, 1)
    d2 = torch.add(qq + pp[:, None], qp, alpha=-2.0).clamp_min(0.0)  # |q − p|²
    inv_d = torch.rsqrt(d2.clamp_min(1e-12))
    ndotl = (qn - pn[:, None]) * inv_d
    ldotv = (qv - pv[:, None]) * inv_d if specular != 0.0 else None
    del q, qp, qn, qv, inv_d  # free (B, C, 3N) early: the working set stays a few (B, C, N) blocks
    # attenuation(d2, r), inlined: clamp(1 − (d²/r²)², 0, 1)² / (d² + 1)
    x = d2 * inv_r2[None, :, None]
    window = (1.0 - x * x).clamp(0.0, 1.0)
    del x
    att = window * window / (d2 + 1.0)
    del window, d2
    out_d = (ndotl.clamp_min(0.0) * att).transpose(1, 2) @ rad  # (B, N, 3)
    if ldotv is None:
        return out_d, torch.zeros_like(out_d)
    # n·h = (n·l + n·v) / |l + v|, |l + v|² = 2 + 2 l·v; gated on n·l > 0
    ndoth = (ndotl + nv[:, None]) * torch.rsqrt((2.0 + 2.0 * ldotv).clamp_min(1e-12))
    del ldotv
    ndoth = torch.where(ndotl > 0, ndoth.clamp(0.0, 1.0), torch.zeros((), dtype=ndoth.dtype, device=ndoth.device))
    del ndotl
    spec_w = ndoth.pow(shininess) * (att * specular)
    return out_d, spec_w.transpose(1, 2) @ rad


def _check_shade_inputs(position, normal, ao, lights, albedo, mask, ambient, size_check=None):
    d = check_shape(position, "position", ("B", 3, "H", "W"), floating=True)
    B, H, W = d["B"], d["H"], d["W"]
    check_shape(normal, "normal", (B, 3, H, W), floating=True)
    if ao is not None:
        check_shape(ao, "ao", (B, 1, H, W), floating=True)
    if albedo is not None:
        check_shape(albedo, "albedo", (B, 3, H, W), floating=True)
    if not isinstance(lights, PointLights):
        raise TypeError(f"lights: expected PointLights, got {type(lights).__name__}")
    if lights.batched and lights.position.shape[0] not in (1, B):
        raise ValueError(f"lights.position: expected batch 1 or {B}, got {tuple(lights.position.shape)}")
    check_same_device_dtype(position, "position", normal=normal, ao=ao, albedo=albedo, **{
        "lights.position": lights.position})
    if size_check is not None:  # before any value check reads (or materialises) the images
        size_check(B, H, W)
    if mask is None:
        mask = torch.ones(B, 1, H, W, dtype=torch.bool, device=position.device)
    else:
        check_mask(mask, (B, H, W), position)
    check_finite_many({"position": position, "normal": normal, "ao": ao, "albedo": albedo}, where=mask)
    cdt = compute_dtype(position.dtype)  # a float ambient is made in the compute dtype (float32 for half)
    if isinstance(ambient, bool) or not isinstance(ambient, (int, float, torch.Tensor, tuple, list)):
        raise TypeError(f"ambient: expected a float or a (3,) RGB tensor, got {type(ambient).__name__}")
    try:
        amb = ambient if isinstance(ambient, torch.Tensor) else torch.as_tensor(ambient, dtype=cdt)
    except (TypeError, ValueError) as e:
        raise TypeError(f"ambient: expected a float or a (3,) RGB tensor, got {ambient!r:.60}") from e
    amb = amb.to(device=position.device, dtype=cdt) if amb.device != position.device or amb.dtype != cdt else amb
    if amb.dim() == 0:
        amb = amb.expand(3)
    if tuple(amb.shape) != (3,):
        raise ValueError(f"ambient: expected a float or a (3,) RGB tensor, got shape {tuple(amb.shape)}")
    check_finite(amb, "ambient")
    if bool((amb.detach() < 0).any()):
        raise ValueError(f"ambient: expected values >= 0, got {amb.detach().tolist()}")
    return B, H, W, mask, amb


def _rgb_arg(value, name: str, like) -> torch.Tensor:
    """A float, a length-3 sequence or a ``()``/``(3,)`` tensor → a tensor on ``like`` (TypeError
    naming ``name`` for anything else: None, str, ...)."""
    ok = isinstance(value, (int, float, torch.Tensor)) and not isinstance(value, bool)
    ok = ok or (isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                        for v in value))
    if not ok:
        raise TypeError(f"{name}: expected a float or (3,) RGB, got {type(value).__name__}")
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _material(albedo, default_albedo, B, H, W, like) -> torch.Tensor:
    if albedo is not None:
        return albedo
    a = _rgb_arg(default_albedo, "default_albedo", like)
    if a.dim() == 0:
        a = a.expand(3)
    if tuple(a.shape) != (3,) or not bool(torch.isfinite(a).all()) or bool((a < 0).any()):
        raise ValueError(f"default_albedo: expected a float or (3,) RGB >= 0, got {a.tolist()}")
    return a.view(1, 3, 1, 1).expand(B, 3, H, W)


def _background(background, like) -> torch.Tensor:
    bg = _rgb_arg(background, "background", like)
    if bg.dim() == 0:
        bg = bg.expand(3)
    if tuple(bg.shape) != (3,) or not bool(torch.isfinite(bg).all()):
        raise ValueError(f"background: expected a finite float or (3,) RGB, got {bg.tolist()}")
    return bg.view(1, 3, 1, 1)


def shade(position: torch.Tensor, normal: torch.Tensor, ao: torch.Tensor | None, lights: PointLights, *,
          albedo: torch.Tensor | None = None, mask: torch.Tensor | None = None, ambient=0.15,
          specular: float = 0.5, shininess: float = 32.0, ao_blur: str = "none",
          default_albedo=0.8, background=0.0, chunk_size: int | None = None) -> torch.Tensor:
    """Deferred Blinn–Phong shading with point lights and ambient × AO, in linear HDR.

    See the module docstring for the formula (UE4 windowed inverse-square attenuation, Blinn–Phong
    with ``max(n·h, 0)^shininess`` gated on ``n·l > 0``).

    Args:
        position: ``(B, 3, H, W)`` view-space positions (world units).
        normal: ``(B, 3, H, W)`` unit view-space normals.
        ao: ``(B, 1, H, W)`` ambient occlusion in [0, 1] (1 = unoccluded), or None for 1.
        lights: :class:`PointLights` in **view** space (``position (L, 3)`` shared by the batch, or
            ``(B, L, 3)``; see :meth:`PointLights.to_view`).
        albedo: ``(B, 3, H, W)`` linear RGB in [0, 1], or None for ``default_albedo``.
        mask: ``(B, 1, H, W)`` bool coverage (default all covered); uncovered pixels get ``background``.
        ambient: ambient light, a float or ``(3,)`` linear RGB ``>= 0`` (may require grad).
        specular: specular strength ``k_s >= 0``.
        shininess: Blinn–Phong exponent ``> 0``.
        ao_blur: ``"none"`` or ``"4tap"`` — the report's 4-tap (:func:`~ssao_torch.blur.blur_4tap`,
            mask-aware) applied to ``ao`` inside the shading step.
        default_albedo: material colour (float or ``(3,)``) used when ``albedo`` is None.
        background: linear RGB (float or ``(3,)``) of uncovered pixels.
        chunk_size: lights per chunk (bounds working memory to ``O(B · chunk_size · H · W)``);
            default ``max(1, 2²² // (B · H · W))`` — about 16 MiB per float32 temporary (5 lights a
            chunk at 1024×768, the whole light list on small images).

    Returns:
        ``(B, 3, H, W)`` linear HDR radiance, ``position``'s dtype/device; differentiable w.r.t.
        ``ao``, ``albedo``, ``ambient`` and the light tensors. ``float16``/``bfloat16`` inputs are
        computed in float32 and the result cast back (in half the light sums' ``1e-12`` guards
        underflow and the light gradients turn NaN); float32/float64 are computed as given.

    Raises:
        TypeError / ValueError: naming the argument: shapes, dtypes, devices, NaN/inf on covered
        pixels of ``position``/``normal``/``ao``/``albedo`` (one host sync for the four; background
        values are never read), more than :data:`MAX_LIGHTS` lights, or an estimated peak memory
        (:func:`_shade_bytes`) above :func:`ssao_torch._checks.memory_limit`.

    >>> pos = torch.tensor([0., 0., -2.]).view(1, 3, 1, 1); nrm = torch.tensor([0., 0., 1.]).view(1, 3, 1, 1)
    >>> lights = PointLights(torch.tensor([[0., 0., 0.]]), torch.ones(1, 3), torch.ones(1), torch.tensor([10.]))
    >>> shade(pos, nrm, None, lights, ambient=0.0, specular=0.0, default_albedo=1.0).flatten()  # 1 · att(2)
    tensor([0.1994, 0.1994, 0.1994])
    """
    check_choice(ao_blur, "ao_blur", ("none", "4tap"))
    for v, n, zero in ((specular, "specular", True), (shininess, "shininess", False)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{n}: expected a float, got {type(v).__name__}")
        check_positive(v, n, allow_zero=zero)
    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"chunk_size: expected an int >= 1 or None, got {chunk_size!r}")
    if not isinstance(lights, PointLights):
        raise TypeError(f"lights: expected PointLights, got {type(lights).__name__}")
    L = len(lights)
    if L > MAX_LIGHTS:
        raise ValueError(f"lights: expected at most {MAX_LIGHTS} lights (MAX_LIGHTS: each is evaluated at every "
                         f"pixel), got {L}")
    lpos, lcol, lint, lrad = lights.position, lights.color, lights.intensity, lights.radius

    def recording() -> bool:
        return torch.is_grad_enabled() and any(t.requires_grad for t in (position, normal, lpos, lcol, lint, lrad))

    def size_check(B, H, W):  # called once the shapes are known, before the value checks
        c = min(L, max(1, _CHUNK_ELEMENTS // (B * H * W)) if chunk_size is None else chunk_size)
        check_alloc(_shade_bytes(B, H, W, L, c, compute_dtype(position.dtype).itemsize, recording()),
                    f"position/lights/chunk_size ({B} view(s) of {W} x {H} pixels, {L} lights, {c} per chunk)",
                    device=position.device)

    B, H, W, mask, amb = _check_shade_inputs(position, normal, ao, lights, albedo, mask, ambient, size_check)
    record = recording()
    out_dtype, cdt = position.dtype, compute_dtype(position.dtype)
    if chunk_size is None:
        chunk_size = max(1, _CHUNK_ELEMENTS // (B * H * W))
    if cdt != out_dtype:  # half inputs: computed in float32 (differentiable casts), returned as given
        f = lambda t: to_compute(t, cdt)  # gradients saturate at the half's range instead of ±inf
        position, normal, ao, albedo, amb = f(position), f(normal), f(ao), f(albedo), f(amb)
        lpos, lcol, lint, lrad = f(lpos), f(lcol), f(lint), f(lrad)
    zero = torch.zeros((), dtype=position.dtype, device=position.device)
    # background values (NaN included) must reach neither the output nor a gradient (0 · NaN):
    # every per-pixel input is zeroed there before it is used
    rho = torch.where(mask, _material(albedo, default_albedo, B, H, W, position), zero)
    if ao is None:
        ao_used = torch.ones(B, 1, H, W, dtype=position.dtype, device=position.device)
    else:
        ao_used = torch.where(mask, blur_4tap(ao, mask) if ao_blur == "4tap" else ao, zero)

    N = H * W
    m = mask.reshape(B, 1, N)
    P = torch.where(m, position.reshape(B, 3, N), zero)  # (B, 3, N)
    Nrm = torch.where(m, normal.reshape(B, 3, N), zero)
    Vd = -P / P.norm(dim=1, keepdim=True).clamp_min(1e-12)  # unit direction to the eye
    pp, pn = (P * P).sum(1), (P * Nrm).sum(1)  # (B, N)
    pv, nv = (P * Vd).sum(1), (Nrm * Vd).sum(1)
    M = torch.cat((P, Nrm, Vd), dim=2)  # (B, 3, 3N)

    lp_all = lpos if lights.batched else lpos[None]
    lp_all = lp_all.expand(B, -1, 3)
    rad_all = (lcol * lint[:, None])[None].expand(B, -1, 3)
    inv_r2 = 1.0 / (lrad * lrad)
    diff = torch.zeros(B, N, 3, dtype=position.dtype, device=position.device)
    spec = torch.zeros_like(diff)
    for s in range(0, L, chunk_size):
        e = min(s + chunk_size, L)
        args = (M, pp, pn, pv, nv, lp_all[:, s:e], rad_all[:, s:e], inv_r2[s:e])
        if record:
            d_c, s_c = checkpoint(_light_chunk, *args, float(specular), float(shininess), use_reentrant=False)
        else:
            d_c, s_c = _light_chunk(*args, float(specular), float(shininess))
        diff = diff + d_c
        spec = spec + s_c
    direct = diff.transpose(1, 2).reshape(B, 3, H, W)
    direct_spec = spec.transpose(1, 2).reshape(B, 3, H, W)
    hdr = rho * (amb.view(1, 3, 1, 1) * ao_used + direct) + direct_spec
    return torch.where(mask, hdr, _background(background, position).expand_as(hdr)).to(out_dtype)


def _shade_bytes(B: int, H: int, W: int, L: int, chunk: int, s: int, grad: bool) -> int:
    """Estimated peak bytes of :func:`shade` (inputs excluded; ``s`` = bytes of the compute dtype):
    per pixel ``24·s`` (the packed ``[P | N | V]`` images, dot products, sums, output) or ``48·s``
    with a graph, per light of a chunk and pixel ``8·s`` (``12·s`` with a graph: the checkpointed
    recomputation), per light ``8·s``. Measured (float32, 1024², 16 lights in chunks of 4): 158
    B/pixel without and 346 B/pixel with a graph (the estimate: 224 and 384)."""
    n = B * H * W
    return n * s * (48 if grad else 24) + chunk * n * s * (12 if grad else 8) + L * s * 8


def shade_loop(position, normal, ao, lights: PointLights, *, albedo=None, mask=None, ambient=0.15,
               specular: float = 0.5, shininess: float = 32.0, ao_blur: str = "none", default_albedo=0.8,
               background=0.0, chunk_size: int | None = None) -> torch.Tensor:
    """Per-pixel, per-light loop of :func:`shade` with explicit vectors (slow; for tests).

    :func:`shade`'s signature and return type (``chunk_size`` is accepted and ignored)."""
    B, H, W, mask, amb = _check_shade_inputs(position, normal, ao, lights, albedo, mask, ambient)
    rho = _material(albedo, default_albedo, B, H, W, position)
    bg = _background(background, position).view(3)
    if ao is not None and ao_blur == "4tap":
        from .blur import blur_4tap_loop
        ao = blur_4tap_loop(ao, mask)
    out = torch.zeros(B, 3, H, W, dtype=position.dtype, device=position.device)
    for b in range(B):
        lpos = lights.position[b if lights.position.shape[0] > 1 else 0] if lights.batched else lights.position
        for i in range(H):
            for j in range(W):
                if not mask[b, 0, i, j]:
                    out[b, :, i, j] = bg
                    continue
                p, n, a = position[b, :, i, j], normal[b, :, i, j], rho[b, :, i, j]
                o = ao[b, 0, i, j] if ao is not None else 1.0
                v = -p / p.norm()
                c = amb * a * o
                for k in range(len(lights)):
                    dv = lpos[k] - p
                    dist = dv.norm()
                    l = dv / dist
                    h = (l + v) / (l + v).norm()
                    att = torch.clamp(1 - (dist / lights.radius[k]) ** 4, 0, 1) ** 2 / (dist ** 2 + 1)
                    radiance = lights.color[k] * lights.intensity[k] * att
                    ndotl = torch.dot(n, l)
                    if ndotl > 0:
                        c = c + radiance * (a * ndotl + specular * torch.clamp(torch.dot(n, h), 0, 1) ** shininess)
                out[b, :, i, j] = c
    return out


# ------------------------------------------------------------------------------ display transform
def tone_map(hdr: torch.Tensor, method: str = "aces", exposure: float = 1.0) -> torch.Tensor:
    """HDR → [0, 1] linear display values.

    ``x = exposure · hdr`` (negative values clamped to 0), then

    * ``"aces"``: Narkowicz's ACES filmic fit ``x(2.51x + 0.03) / (x(2.43x + 0.59) + 0.14)``, clamped to [0, 1];
    * ``"reinhard"``: ``x / (1 + x)``;
    * ``"clamp"``: ``clamp(x, 0, 1)``.

    Args:
        hdr: ``(B, 3, H, W)`` (any shape works) linear radiance.
        method: one of the above.
        exposure: multiplier ``> 0``.

    >>> tone_map(torch.tensor([0., 1., 1e6]), "reinhard")
    tensor([0.0000, 0.5000, 1.0000])
    """
    check_tensor(hdr, "hdr")
    check_choice(method, "method", ("aces", "reinhard", "clamp"))
    if isinstance(exposure, bool) or not isinstance(exposure, (int, float, torch.Tensor)):
        raise TypeError(f"exposure: expected a float > 0, got {type(exposure).__name__}")
    if isinstance(exposure, torch.Tensor) and exposure.numel() != 1:
        raise ValueError(f"exposure: expected a scalar, got a tensor of shape {tuple(exposure.shape)}")
    check_positive(exposure, "exposure")
    x = (hdr * exposure).clamp_min(0.0)
    if method == "aces":
        # the fit reaches 1 at x ≈ 7.24 and is clamped there, so capping x at 64 changes no value
        # or gradient and keeps x² finite for huge inputs (and in float16)
        x = x.clamp_max(64.0)
        return (x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0.0, 1.0)
    if method == "reinhard":
        return x / (1.0 + x)
    return x.clamp(0.0, 1.0)


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """Linear [0, 1] → sRGB-encoded [0, 1] (IEC 61966-2-1 piecewise curve; finite gradients).

    >>> linear_to_srgb(torch.tensor([0., 0.0031308, 1.]))
    tensor([0.0000, 0.0404, 1.0000])
    """
    check_tensor(x, "x")
    x = x.clamp(0.0, 1.0)
    hi = 1.055 * x.clamp_min(0.0031308).pow(1.0 / 2.4) - 0.055
    return torch.where(x <= 0.0031308, 12.92 * x, hi)


def render_shaded_frame(gbuffer, ao: torch.Tensor | None, lights: PointLights, *, lights_space: str = "view",
                        ambient=0.15, specular: float = 0.5, shininess: float = 32.0, ao_blur: str = "4tap",
                        default_albedo=0.8, background=0.0, tone_mapping: str = "aces", exposure: float = 0.8,
                        chunk_size: int | None = None) -> torch.Tensor:
    """Shade a G-buffer and return the display frame (what ``ssao-torch shade`` writes).

    ``linear_to_srgb(tone_map(shade(...), tone_mapping, exposure))``, using ``gbuffer.position``,
    ``normal``, ``mask`` and ``albedo`` (the default material where the buffer has none).

    Args:
        gbuffer: a :class:`~ssao_torch.gbuffer.GBuffer` (view space).
        ao: ``(B, 1, H, W)`` AO in [0, 1] or None.
        lights: :class:`PointLights`; in view space (``lights_space="view"``) or in world space
            (``"world"``: moved with ``gbuffer.camera.view``).
        Others: as :func:`shade` and :func:`tone_map`; ``ao_blur`` defaults to the report's fused 4-tap.

    Returns:
        ``(B, 3, H, W)`` sRGB-encoded display values in [0, 1] (differentiable); pass one view to :func:`ssao_torch.images.save_png`.
    """
    check_choice(lights_space, "lights_space", ("view", "world"))
    if lights_space == "world":
        if gbuffer.camera is None:
            raise ValueError("lights_space: 'world' needs gbuffer.camera (the world→view matrix), got None")
        lights = lights.to_view(gbuffer.camera)
    hdr = shade(gbuffer.position, gbuffer.normal, ao, lights, albedo=gbuffer.albedo, mask=gbuffer.mask.bool(),
                ambient=ambient, specular=specular, shininess=shininess, ao_blur=ao_blur,
                default_albedo=default_albedo, background=background, chunk_size=chunk_size)
    return linear_to_srgb(tone_map(hdr, tone_mapping, exposure))


class BlinnPhongShading(nn.Module):
    """Module form of :func:`render_shaded_frame` (``display=True``) or :func:`shade` (HDR); stores settings.

    ``forward(gbuffer, ao, lights) -> (B, 3, H, W)``.
    """

    def __init__(self, ambient=0.15, specular: float = 0.5, shininess: float = 32.0, ao_blur: str = "4tap",
                 default_albedo=0.8, background=0.0, tone_mapping: str = "aces", exposure: float = 0.8,
                 lights_space: str = "view", display: bool = True, chunk_size: int | None = None):
        super().__init__()
        self.ambient, self.specular, self.shininess, self.ao_blur = ambient, specular, shininess, ao_blur
        self.default_albedo, self.background = default_albedo, background
        self.tone_mapping, self.exposure, self.lights_space = tone_mapping, exposure, lights_space
        self.display, self.chunk_size = display, chunk_size

    def forward(self, gbuffer, ao, lights: PointLights) -> torch.Tensor:
        kw = dict(ambient=self.ambient, specular=self.specular, shininess=self.shininess, ao_blur=self.ao_blur,
                  default_albedo=self.default_albedo, background=self.background, chunk_size=self.chunk_size)
        if self.display:
            return render_shaded_frame(gbuffer, ao, lights, lights_space=self.lights_space,
                                       tone_mapping=self.tone_mapping, exposure=self.exposure, **kw)
        if self.lights_space == "world":
            lights = lights.to_view(gbuffer.camera)
        return shade(gbuffer.position, gbuffer.normal, ao, lights, albedo=gbuffer.albedo,
                     mask=gbuffer.mask.bool(), **kw)
