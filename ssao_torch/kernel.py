"""SSAO sample kernels and the 4×4 rotation-noise tile, seeded and deterministic.

Both are generated on the CPU from a :class:`torch.Generator` in float64 (so a seed gives the same
numbers on every device and dtype), then moved to the requested ``device``/``dtype``.

* :func:`hemisphere_kernel` — LearnOpenGL's tangent-space hemisphere:
  ``v = (U(−1,1), U(−1,1), U(0,1))``, normalised, times ``U(0,1)``, times
  ``lerp(0.1, 1.0, (i/S)²)`` so samples cluster near the origin.
* :func:`sphere_kernel` — Crytek's original full sphere (``z ∈ (−1, 1)``); it occludes a flat
  wall by about one half.
* :func:`noise_tile` — ``(4, 4, 3)`` rotation vectors ``(U(−1,1), U(−1,1), 0)``; pixel ``(i, j)``
  (row ``i`` from the top) uses ``tile[i % 4, j % 4]``.

**Kernel patterns** (:data:`KERNEL_PATTERNS`, the ``pattern=`` of :func:`make_kernel`): besides
LearnOpenGL's ``"random"`` draw there are deterministic, low-discrepancy sets (no seed; the same
numbers for every S-independent call) with Chapman's length ramp: sample ``i`` has length exactly
``lerp(0.1, 1, (i/S)²)`` and a direction from a 2-D low-discrepancy point ``(u, v) ∈ [0, 1)²``
(azimuth ``2πv``; hemisphere ``z = 1 − u``, sphere ``z = 1 − 2u``, i.e. uniform in solid angle):

* ``"fibonacci"`` — the spherical Fibonacci set: direction ``j`` has ``u = (j + ½)/S`` and
  ``v = frac(j/φ)`` (the golden angle); sample ``i`` takes direction ``j = i·p mod S`` with ``p`` the
  integer coprime to ``S`` nearest ``S/φ``, so length and elevation form a rank-1 lattice too.
* ``"fibonacci_cosine"`` — the same, cosine-weighted: ``z = √(1 − u)`` (hemisphere) or
  ``sign(s)·√|s|`` with ``s = 1 − 2u`` (sphere), so directions are denser near the normal.
* ``"hammersley"`` — the 3-D Hammersley set ``(i/S, Φ₂(i), Φ₃(i))`` (radical inverses in bases 2
  and 3): length from ``i/S``, ``u = Φ₂(i)``, ``v = Φ₃(i)``.
"""
from __future__ import annotations

import torch

from ._checks import check_choice, check_int, check_shape

__all__ = ["hemisphere_kernel", "sphere_kernel", "noise_tile", "make_kernel", "pattern_kernel", "noise_texture_for_gl",
           "KERNEL_SHAPES", "KERNEL_PATTERNS", "MAX_SAMPLES", "SEED_BELOW"]

KERNEL_SHAPES = ("hemisphere", "sphere")
#: ``"random"`` (LearnOpenGL, from the seed) and the deterministic low-discrepancy patterns
KERNEL_PATTERNS = ("random", "fibonacci", "fibonacci_cosine", "hammersley")
_GOLDEN = (1.0 + 5.0 ** 0.5) / 2.0

#: noise_tile(seed) draws from a generator seeded with ``seed + _NOISE_SEED_OFFSET`` so that the
#: kernel and the noise of the same seed are not built from the same random numbers.
_NOISE_SEED_OFFSET = 7919


#: seeds of the kernel and noise generators are ints in ``[0, SEED_BELOW)``
SEED_BELOW = 2 ** 62


def _check_seed(seed, name: str = "seed") -> int:
    return check_int(seed, name, minimum=0, below=SEED_BELOW)


#: The most SSAO samples a kernel may have (2²⁰): the kernel costs ~60 bytes per sample to make,
#: and SSAO's run time grows linearly in it (a real shader uses 8–256), so more is refused as a mistake.
MAX_SAMPLES = 2 ** 20


def _check_samples(samples) -> int:
    samples = check_int(samples, "samples", minimum=1)
    if samples > MAX_SAMPLES:
        raise ValueError(f"samples: expected an int in [1, {MAX_SAMPLES}] (MAX_SAMPLES = 2**20), got {samples}")
    return samples


def _generator(seed: int) -> torch.Generator:
    g = torch.Generator(device="cpu")
    g.manual_seed(seed)
    return g


def _radical_inverse(i: torch.Tensor, base: int) -> torch.Tensor:
    """Van der Corput radical inverse of the int64 ``i`` in ``base`` (float64 in ``[0, 1)``)."""
    out = torch.zeros(i.shape, dtype=torch.float64)
    f = 1.0 / base
    n = i.clone()
    while bool((n > 0).any()):
        out += f * (n % base).double()
        n = n // base
        f /= base
    return out


def _coprime_near(samples: int, x: float) -> int:
    """The integer in ``[1, S]`` coprime to ``S`` nearest ``x`` (ties: the smaller)."""
    import math

    best = 1
    for c in range(1, samples + 1):
        if math.gcd(c, samples) == 1 and (abs(c - x), c) < (abs(best - x), best):
            best = c
    return best


def pattern_kernel(samples: int, pattern: str, shape: str = "hemisphere", *, dtype=torch.float32,
                   device=None) -> torch.Tensor:
    """A deterministic low-discrepancy kernel (see the module docstring for the constructions).

    Args:
        samples: ``S``, ``1 <= S <= MAX_SAMPLES``.
        pattern: ``"fibonacci"``, ``"fibonacci_cosine"`` or ``"hammersley"``.
        shape: ``"hemisphere"`` (``z > 0``) or ``"sphere"``.

    Returns:
        ``(S, 3)`` offsets in radii; sample ``i`` has length exactly ``lerp(0.1, 1, (i/S)²)``.
        Computed in float64, then cast.

    >>> k = pattern_kernel(32, "fibonacci")
    >>> k.shape, bool((k[:, 2] > 0).all()), round(float(k[0].norm()), 6)
    (torch.Size([32, 3]), True, 0.1)
    """
    samples = _check_samples(samples)
    check_choice(shape, "kernel_shape", KERNEL_SHAPES)
    check_choice(pattern, "kernel_pattern", tuple(p for p in KERNEL_PATTERNS if p != "random"))
    i = torch.arange(samples, dtype=torch.int64)
    if pattern == "hammersley":
        u, v = _radical_inverse(i, 2), _radical_inverse(i, 3)
    else:
        j = (i * _coprime_near(samples, samples / _GOLDEN)) % samples
        u = (j.double() + 0.5) / samples
        v = torch.remainder(j.double() / _GOLDEN, 1.0)
    if shape == "hemisphere":
        z = torch.sqrt(1.0 - u) if pattern == "fibonacci_cosine" else 1.0 - u
    else:
        s = 1.0 - 2.0 * u
        z = torch.sign(s) * torch.sqrt(s.abs()) if pattern == "fibonacci_cosine" else s
    rho = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = 2.0 * torch.pi * v
    d = torch.stack((rho * torch.cos(phi), rho * torch.sin(phi), z), dim=1)
    t = i.double() / samples
    scale = 0.1 + (1.0 - 0.1) * t * t
    return (d * scale[:, None]).to(device=device, dtype=dtype)


def make_kernel(samples: int = 64, seed: int = 0, shape: str = "hemisphere", *, dtype=torch.float32,
                device=None, pattern: str = "random") -> torch.Tensor:
    """A tangent-space sample kernel of the given ``shape`` (``"hemisphere"`` or ``"sphere"``).

    Args:
        samples: number of samples, ``1 <= S <= MAX_SAMPLES`` (2²⁰).
        seed: int seed; the same seed gives the same kernel on every device/dtype (validated but
            not used by the deterministic patterns).
        shape: ``"hemisphere"`` (LearnOpenGL, ``z >= 0``) or ``"sphere"`` (Crytek, ``z ∈ (−1, 1)``).
        pattern: one of :data:`KERNEL_PATTERNS`; ``"random"`` (default) is LearnOpenGL's draw, the
            others are :func:`pattern_kernel`.

    Returns:
        ``(S, 3)`` tensor of offsets in units of the SSAO radius (``|k_i| <= 1``); sample ``i`` has
        length at most ``lerp(0.1, 1, (i/S)²)``. Tangent space: ``z`` along the surface normal.

    >>> k = make_kernel(16, seed=3, shape="sphere")
    >>> k.shape, bool((k.norm(dim=1) <= 1).all()), bool((k[:, 2] < 0).any())
    (torch.Size([16, 3]), True, True)
    """
    samples = _check_samples(samples)
    seed = _check_seed(seed)
    check_choice(shape, "kernel_shape", KERNEL_SHAPES)
    check_choice(pattern, "kernel_pattern", KERNEL_PATTERNS)
    if pattern != "random":
        return pattern_kernel(samples, pattern, shape, dtype=dtype, device=device)
    u = torch.rand(samples, 4, generator=_generator(seed), dtype=torch.float64)
    z = u[:, 2] if shape == "hemisphere" else 2.0 * u[:, 2] - 1.0
    v = torch.stack((2.0 * u[:, 0] - 1.0, 2.0 * u[:, 1] - 1.0, z), dim=1)
    length = v.norm(dim=1, keepdim=True)
    # A zero-length draw has probability 0; map it to the normal direction rather than NaN.
    v = torch.where(length > 0, v / length.clamp_min(1e-300), v.new_tensor([0.0, 0.0, 1.0]))
    i = torch.arange(samples, dtype=torch.float64)
    s = (i / samples) ** 2
    scale = 0.1 + (1.0 - 0.1) * s
    k = v * u[:, 3:4] * scale[:, None]
    return k.to(device=device, dtype=dtype)


def hemisphere_kernel(samples: int = 64, seed: int = 0, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """LearnOpenGL's hemisphere kernel, ``(S, 3)`` in tangent space (``z >= 0`` along the normal).

    ``v = (U(−1,1), U(−1,1), U(0,1))`` normalised, times ``U(0,1)``, times ``lerp(0.1, 1, (i/S)²)``.
    Units: multiples of the SSAO radius.

    >>> k = hemisphere_kernel(32, seed=0)
    >>> k.shape, bool((k[:, 2] >= 0).all()), bool(torch.equal(k, hemisphere_kernel(32, seed=0)))
    (torch.Size([32, 3]), True, True)
    """
    return make_kernel(samples, seed, "hemisphere", dtype=dtype, device=device)


def sphere_kernel(samples: int = 64, seed: int = 0, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """Crytek's full-sphere kernel, ``(S, 3)`` with ``z ∈ (−1, 1)`` (same radial law as the hemisphere).

    >>> sphere_kernel(8, seed=1).shape
    torch.Size([8, 3])
    """
    return make_kernel(samples, seed, "sphere", dtype=dtype, device=device)


def noise_tile(seed: int = 0, *, dtype=torch.float32, device=None) -> torch.Tensor:
    """The ``(4, 4, 3)`` rotation-noise tile: ``(U(−1,1), U(−1,1), 0)`` per entry (not normalised).

    Pixel ``(i, j)`` (row ``i`` counted from the top) uses ``tile[i % 4, j % 4]``. Deterministic in
    ``seed`` (drawn from a generator seeded with ``seed + 7919``).

    >>> t = noise_tile(0)
    >>> t.shape, bool((t[..., 2] == 0).all()), bool((t[..., :2].abs() <= 1).all())
    (torch.Size([4, 4, 3]), True, True)
    """
    seed = _check_seed(seed)
    u = torch.rand(4, 4, 2, generator=_generator(seed + _NOISE_SEED_OFFSET), dtype=torch.float64)
    t = torch.cat((2.0 * u - 1.0, torch.zeros(4, 4, 1, dtype=torch.float64)), dim=-1)
    return t.to(device=device, dtype=dtype)


def noise_texture_for_gl(noise: torch.Tensor, height: int) -> torch.Tensor:
    """The 4×4 tile laid out as an OpenGL texture, so an engine rotates the same pixels as here.

    Here pixel ``(i, j)`` (row ``i`` from the **top**) uses ``noise[i % 4, j % 4]``. A GLSL shader
    samples its ``GL_REPEAT`` noise texture at ``TexCoords · (W/4, H/4)``, i.e. texel row
    ``r % 4`` with ``r = H − 1 − i`` counted from the **bottom**. So texture row ``t`` (the
    ``t``-th row passed to ``glTexImage2D``, bottom first) must hold ``noise[(H − 1 − t) % 4]``.

    Args:
        noise: ``(4, 4, 3)`` tile (e.g. :func:`noise_tile`).
        height: the framebuffer height ``H`` in pixels the SSAO pass runs at.

    Returns:
        ``(4, 4, 3)``: ``out[t, s]`` = texel (s, t) of the GL texture (row 0 = bottom row).

    >>> n = noise_tile(0)
    >>> bool((noise_texture_for_gl(n, 8)[0] == n[3]).all())   # H = 8: bottom texture row = tile row 3
    True
    """
    check_shape(noise, "noise", (4, 4, 3), floating=True)
    if isinstance(height, bool) or not isinstance(height, int) or height < 1:
        raise ValueError(f"height: expected an int >= 1, got {height!r}")
    rows = [(height - 1 - t) % 4 for t in range(4)]
    return noise[rows]
