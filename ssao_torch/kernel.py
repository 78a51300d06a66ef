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
"""
from __future__ import annotations

import torch

from ._checks import check_choice, check_int, check_shape

__all__ = ["hemisphere_kernel", "sphere_kernel", "noise_tile", "make_kernel", "noise_texture_for_gl", "KERNEL_SHAPES",
           "MAX_SAMPLES", "SEED_BELOW"]

KERNEL_SHAPES = ("hemisphere", "sphere")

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


def make_kernel(samples: int = 64, seed: int = 0, shape: str = "hemisphere", *, dtype=torch.float32,
                device=None) -> torch.Tensor:
    """A tangent-space sample kernel of the given ``shape`` (``"hemisphere"`` or ``"sphere"``).

    Args:
        samples: number of samples, ``1 <= S <= MAX_SAMPLES`` (2²⁰).
        seed: int seed; the same seed gives the same kernel on every device/dtype.
        shape: ``"hemisphere"`` (LearnOpenGL, ``z >= 0``) or ``"sphere"`` (Crytek, ``z ∈ (−1, 1)``).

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
