"""Ray-traced ambient-occlusion ground truth (Intel Embree through ``embreex``).

Definition
----------
For each covered pixel with first-hit point ``p`` (world space) and two-sided geometric normal
``n`` (the face normal flipped to face the camera)::

    AO_ref(p) = 1 − (1/π) ∫_{hemisphere(n)} V_d(p, ω) cos θ dω

``V_d(p, ω) = 1`` when a ray from ``p + ε·n`` in direction ``ω`` hits any geometry within the max
distance ``d`` (``d = inf`` allowed). With cosine-weighted directions (pdf ``cos θ / π``) the
integral is the probability of a hit, so the estimate is ``AO = 1 − k / spp`` for ``k`` occluded
rays out of ``spp``. ``1`` = unoccluded; background pixels are ``1`` (standard error ``0``).

Surface points
--------------
``p`` is reconstructed in float64 from the G-buffer's ``face_id`` and ``bary``:
``p = Σ_k bary_k · mesh.vertices[mesh.faces[face_id, k]]`` — it lies exactly on the (float32)
triangle that Embree intersects, which is more precise than mapping ``gbuffer.position`` back
through the inverse view matrix. ``n`` is the face's normal ``(v1 − v0) × (v2 − v0)`` normalised,
flipped so that ``dot(n, eye − p) > 0`` (``eye`` from ``camera.view``). Options: ``normals="shading"``
(hemisphere around the bary-interpolated ``mesh.vertex_normals``) or ``"gbuffer"``
(``gbuffer.normal`` mapped to world space); both are flipped to the side of the geometric ``n``.
The ray *origin* is always offset along the geometric ``n``; with a shading normal, rays that dip
below the geometric tangent plane can hit the surface itself and count as occluded.

Ray-origin offset ε
-------------------
Embree works in float32, where a point at distance ``|p|`` from the world origin carries a rounding
error of about ``|p|·2⁻²⁴``. The default offset is
``ε = 1e-5 · D + 2⁻¹⁶ · max(|p_x|, |p_y|, |p_z|)`` with ``D`` the mesh's bounding-box diagonal:
scene-relative, and at least 128 float32 ulps of the point's coordinates (Sponza: ε ≈ 0.7 mm in a
16.6 m high room). ``offset=`` overrides it (world units). Distances ``d`` are measured from the
offset origin. On a plane the offset cannot bias anything (the upper hemisphere never returns to the
plane); near a concave corner it hides occluders closer than ε.

Sampler (version :data:`SAMPLER_VERSION`)
-----------------------------------------
Each pixel gets two uniforms ``ξ1, ξ2 ∈ [0, 1)`` from a counter-based hash (SplitMix64) of
``(seed, b·H·W + row·W + col)``, so results do not depend on chunking or thread count, and a
fixed seed reproduces bit for bit. ``sampler="lattice"`` (default) uses the Cranley–Patterson
rotated Fibonacci lattice: sample ``j = 0..spp−1`` has ``u_j = (j + ξ1)/spp`` (stratified) and
azimuth ``φ_j = 2π(j·g + ξ2)`` (``g = (√5 − 1)/2``); ``"random"`` draws iid ``u, φ/2π`` per ray from
the same hash. The direction is ``sqrt(u)·(cos φ·t + sin φ·b) + sqrt(1 − u)·n`` (Malley's method:
cosine-weighted, i.e. uniform on the unit disk), with the tangent frame ``(t, b)`` of Duff et al.
(2017, "Building an orthonormal basis, revisited"). Every sample is unbiased over the random shift.

Standard error
--------------
``stderr = sqrt(q (1 − q) / (spp − 1))`` with ``q = k / spp`` the occluded fraction: the usual
estimate of the standard error of a mean of ``spp`` iid Bernoulli samples (sample variance with
Bessel's correction, divided by ``spp``). It is exact in expectation for ``sampler="random"``; for
the stratified lattice the true error is smaller, so the estimate is conservative. It is 0 where
all rays agree (e.g. an open plane, or a closed room with ``d = inf``).

Performance
-----------
Rays are traced in chunks of about ``chunk_rays`` rays (bounded memory: about 56 bytes per ray
per thread, 3.5 MiB per thread at the default 2¹⁶, plus ~100 bytes per covered pixel) by ``num_threads`` threads (``embreex`` releases the GIL during traversal; the vectorised
float32 numpy direction generation releases it too). A tqdm bar shows on long runs.

Limits: ``spp <= MAX_SPP`` (2²⁰); ``max_distance`` beyond float32's range counts as ``inf``; the
estimated memory (480 B per G-buffer pixel, 100 B per ray in flight, ``num_threads ·
max(chunk_rays, spp)`` rays) must fit :func:`ssao_torch._checks.memory_limit`
(``$SSAO_TORCH_MAX_BYTES``), else ``ValueError`` before any work.

API and layering
----------------
A core op: no file I/O, no config. :func:`reference_ao` is ``make_tracer(mesh).trace_pixels(...)``;
the :class:`Tracer` (:func:`make_tracer`) is the seam for tests and benchmarks: its
:meth:`~Tracer.pixel_rays` are the exact rays traced (:class:`PixelRays`, chunk by chunk), its
:meth:`~Tracer.count_occluded` traces them, :meth:`~Tracer.occluded` is the bare Embree query.
The on-disk cache is :func:`ssao_torch.cache.cached_reference_ao`; the PNG/npz/JSON writer is
:func:`ssao_torch.images.write_reference_outputs`. The slow oracle :func:`reference_ao_loop` has
:func:`reference_ao`'s signature.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from ._checks import check_alloc, check_choice, check_int, check_perspective, check_shape
from ._geometry import ray_triangle
from .camera import Camera, check_camera
from .gbuffer import GBuffer, check_visibility, mesh_fingerprint
from .mesh import Mesh, check_mesh

__all__ = [
    "SAMPLER_VERSION",
    "MAX_SPP",
    "reference_ao",
    "ReferenceAO",
    "make_tracer",
    "Tracer",
    "PixelRays",
    "cosine_directions",
    "default_offset",
    "embree_gbuffer",
]

SAMPLER_VERSION = 1
#: The largest ``spp`` accepted (2²⁰ rays per pixel: the standard error is then below 5·10⁻⁴, and
#: the run time grows as pixels · spp, so larger values are refused as a mistake rather than traced).
MAX_SPP = 2 ** 20
#: Distances beyond float32's range (~3.4e38) are unbounded for Embree's float32 rays: such a
#: ``max_distance`` is treated exactly as ``math.inf`` (same result, same cache key).
_F32_MAX = float(np.finfo(np.float32).max)
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_NORMALS = ("geometric", "shading", "gbuffer")
_SAMPLERS = ("lattice", "random")


# ----------------------------------------------------------------------------------------------
# Hashing (counter-based randomness), frames, directions
# ----------------------------------------------------------------------------------------------

def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        z = x + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def _hash_uniform(seed: int, keys: np.ndarray, stream: int) -> np.ndarray:
    """Uniforms in [0, 1) (float64, 53 bits) from ``(seed, key, stream)``; ``keys`` uint64 array."""
    s = _splitmix64(np.array([seed, stream], dtype=np.uint64))
    with np.errstate(over="ignore"):
        h = _splitmix64(_splitmix64(keys.astype(np.uint64) ^ s[0]) + s[1])
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _pixel_shifts(seed: int, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The per-pixel Cranley–Patterson shifts ``(ξ1, ξ2)``, each ``(N,)`` float64 in [0, 1)."""
    return _hash_uniform(seed, keys, 0), _hash_uniform(seed, keys, 1)


def _ray_uniforms(seed: int, keys: np.ndarray, spp: int) -> tuple[np.ndarray, np.ndarray]:
    """iid per-ray uniforms ``(u, v)`` of shape ``(N, spp)`` for ``sampler="random"``."""
    k = keys.astype(np.uint64)[:, None] * np.uint64(spp) + np.arange(spp, dtype=np.uint64)[None, :]
    return _hash_uniform(seed, k, 2), _hash_uniform(seed, k, 3)


def _onb(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Duff et al. (2017) orthonormal basis: unit ``n (N, 3)`` → tangents ``t, b (N, 3)``."""
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sign = np.where(z >= 0, 1.0, -1.0).astype(n.dtype)
    a = -1.0 / (sign + z)
    bb = x * y * a
    t = np.stack((1.0 + sign * x * x * a, sign * bb, -sign * x), axis=1)
    b = np.stack((bb, sign + y * y * a, -y), axis=1)
    return t, b


def cosine_directions(normal, spp: int, seed: int = 0, *, sampler: str = "lattice", keys=None) -> torch.Tensor:
    """The reference's cosine-weighted hemisphere directions (for inspection and tests).

    Args:
        normal: ``(N, 3)`` unit normals (world space), a tensor or array.
        spp: directions per normal (>= 1).
        seed: the sampler seed (int >= 0).
        sampler: ``"lattice"`` or ``"random"`` (see the module docstring).
        keys: optional ``(N,)`` int pixel keys (``b·H·W + row·W + col``); default ``0..N−1``.

    Returns:
        ``(N, spp, 3)`` float64 unit directions with ``dot(ω, n) >= 0``, computed the slow direct way
        (no frame folding), in the same order as :func:`reference_ao_loop` uses them.

    >>> d = cosine_directions(torch.tensor([[0., 0., 1.]]), 1024)
    >>> bool((d[..., 2] >= 0).all()), round(float(d[..., 2].mean()), 2)  # E[cos θ] = 2/3
    (True, 0.67)
    """
    n = np.asarray(torch.as_tensor(normal).detach().cpu().double().numpy() if isinstance(normal, torch.Tensor)
                   else normal, dtype=np.float64)
    if n.ndim != 2 or n.shape[1] != 3:
        raise ValueError(f"normal: expected shape (N, 3), got {tuple(n.shape)}")
    spp = _check_spp(spp, 1)
    seed = check_int(seed, "seed", minimum=0)
    check_choice(sampler, "sampler", _SAMPLERS)
    check_alloc(n.shape[0] * spp * 3 * 8 * 2, f"normal/spp ({n.shape[0]} normals x {spp} directions)")
    keys = np.arange(n.shape[0], dtype=np.uint64) if keys is None else np.asarray(keys, dtype=np.uint64)
    out = np.empty((n.shape[0], spp, 3))
    for i in range(n.shape[0]):
        out[i] = _pixel_directions_loop(n[i], spp, seed, int(keys[i]), sampler)
    return torch.from_numpy(out)


def _pixel_directions_loop(n: np.ndarray, spp: int, seed: int, key: int, sampler: str) -> np.ndarray:
    """``(spp, 3)`` float64 directions of one pixel, straight from the sampler's definition."""
    t, b = _onb(n[None, :])
    t, b = t[0], b[0]
    k = np.array([key], dtype=np.uint64)
    if sampler == "lattice":
        xi1, xi2 = (float(v[0]) for v in _pixel_shifts(seed, k))
        us = [(j + xi1) / spp for j in range(spp)]
        vs = [j * _GOLDEN + xi2 for j in range(spp)]
    else:
        u, v = _ray_uniforms(seed, k, spp)
        us, vs = list(u[0]), list(v[0])
    out = np.empty((spp, 3))
    for j in range(spp):
        r, z, phi = math.sqrt(us[j]), math.sqrt(max(0.0, 1.0 - us[j])), 2.0 * math.pi * vs[j]
        out[j] = r * math.cos(phi) * t + r * math.sin(phi) * b + z * n
    return out


# ----------------------------------------------------------------------------------------------
# Input checks and surface reconstruction
# ----------------------------------------------------------------------------------------------

def _check_distance(d) -> float:
    """``max_distance`` → a float in ``(0, inf]``; values beyond float32's range become ``inf``."""
    if isinstance(d, torch.Tensor):
        if d.numel() != 1:
            raise ValueError(f"max_distance: expected a scalar, got shape {tuple(d.shape)}")
        d = float(d.detach().cpu())
    if isinstance(d, bool) or not isinstance(d, (int, float, np.floating, np.integer)):
        raise TypeError(f"max_distance: expected a float (world units, inf allowed), got {type(d).__name__}")
    try:
        d = float(d)
    except OverflowError:  # an int beyond float range: unbounded as well
        d = math.inf
    if math.isnan(d) or d <= 0:
        raise ValueError(f"max_distance: expected > 0 (world units, inf allowed), got {d}")
    return math.inf if d > _F32_MAX else d


def _check_spp(spp, lo: int = 2) -> int:
    spp = check_int(spp, "spp", minimum=lo)
    if spp > MAX_SPP:
        raise ValueError(f"spp: expected an int in [{lo}, {MAX_SPP}] (MAX_SPP = 2**20 rays per pixel), got {spp}")
    return spp


_BYTES_PER_PIXEL = 480  # reference set-up per G-buffer pixel (see _validate)
_BYTES_PER_RAY = 100    # a work item's buffers per ray: planar float32 origins/directions/temporaries
                        # (48 B), Embree's ids (4 B), the random sampler's uint64 hashes (~48 B)


def default_offset(points: np.ndarray, diagonal: float) -> np.ndarray:
    """The default ray-origin offset ε per point: ``1e-5·diagonal + 2⁻¹⁶·max|p|`` (world units).

    Args:
        points: ``(N, 3)`` world-space points.
        diagonal: the mesh's bounding-box diagonal (world units).

    Returns:
        ``(N,)`` float64 offsets.
    """
    return 1e-5 * float(diagonal) + np.abs(points).max(axis=1) * 2.0 ** -16


def _validate(mesh, gbuffer, camera):
    check_mesh(mesh)
    if not isinstance(gbuffer, GBuffer):
        raise TypeError(f"gbuffer: expected a ssao_torch.GBuffer, got {type(gbuffer).__name__}")
    cam = camera if camera is not None else gbuffer.camera
    if cam is None:
        raise ValueError("camera: expected a Camera (gbuffer.camera is None and no camera= was given)")
    check_camera(cam)
    B, H, W = check_visibility(gbuffer.face_id, gbuffer.bary, gbuffer.mask, "gbuffer")
    if (cam.width, cam.height) != (W, H):
        raise ValueError(f"camera: expected image size {W}x{H} (as gbuffer), got {cam.width}x{cam.height}")
    if cam.batch_size not in (1, B):
        raise ValueError(f"camera: expected batch 1 or {B} (as gbuffer), got {cam.batch_size}")
    # float64 surface set-up: ~480 B per pixel bound (the full bary/face-id copies, then per
    # covered pixel points, normals, frames, offsets and counts), before any copy is made
    check_alloc(B * H * W * _BYTES_PER_PIXEL, f"gbuffer ({B} view(s) of {W} x {H} pixels)")
    fp = getattr(gbuffer, "mesh_fingerprint", None)
    if fp is not None:
        got = mesh_fingerprint(mesh)
        if got != fp:
            raise ValueError(f"mesh: expected the mesh the G-buffer was rasterized from ({fp}), got a different "
                             f"mesh ({got}); face ids and barycentrics only make sense with their own mesh")
    fid = gbuffer.face_id.detach().cpu()
    F = mesh.num_faces
    if fid.numel() and (int(fid.min()) < -1 or int(fid.max()) >= F):
        raise ValueError(f"gbuffer.face_id: expected values in [-1, {F}) for a mesh of {F} faces, "
                         f"got range [{int(fid.min())}, {int(fid.max())}]")
    mask = gbuffer.mask.detach().cpu()
    if not torch.equal(mask, fid >= 0):
        raise ValueError(f"gbuffer.mask: expected mask == (face_id >= 0), got {int((mask != (fid >= 0)).sum())} "
                         "disagreeing pixels")
    return cam, B, H, W


def _surface(mesh: Mesh, gbuffer: GBuffer, cam: Camera, normals: str):
    """Covered pixels → keys ``(N,)`` uint64, world points ``p``, geometric ``ng`` and hemisphere ``nh`` (float64)."""
    B, _, H, W = gbuffer.face_id.shape
    fid = gbuffer.face_id.detach().cpu().reshape(-1).numpy()
    keys = np.flatnonzero(fid >= 0)
    if keys.size == 0:
        e = np.zeros((0, 3))
        return keys.astype(np.uint64), e, e, e
    f = fid[keys]
    bview, pix = keys // (H * W), keys % (H * W)
    bary = gbuffer.bary.detach().cpu().double().permute(0, 2, 3, 1).reshape(-1, 3).numpy()[keys]
    if not np.isfinite(bary).all():
        raise ValueError(f"gbuffer.bary: expected finite values on covered pixels, got {int((~np.isfinite(bary)).any(1).sum())} bad pixels")
    V = mesh.vertices.detach().cpu().double().numpy()
    tri = V[mesh.faces.cpu().numpy()[f]]  # (N, 3, 3)
    p = np.einsum("nk,nkc->nc", bary, tri)
    ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    views = cam.view.detach().cpu().double().numpy()
    if views.shape[0] == 1:
        views = np.repeat(views, B, axis=0)
    eye = np.linalg.inv(views)[:, :3, 3]
    to_eye = eye[bview] - p
    need_gb = normals == "gbuffer"
    ln = np.linalg.norm(ng, axis=1)
    degenerate = ln <= 1e-300
    if degenerate.any() or need_gb:
        check_shape(gbuffer.normal, "gbuffer.normal", (B, 3, H, W), floating=True)
        nv = gbuffer.normal.detach().cpu().double().permute(0, 2, 3, 1).reshape(-1, 3).numpy()[keys]
        nw = np.einsum("nji,nj->ni", views[bview, :3, :3], nv)  # M^T n_view
        nwl = np.linalg.norm(nw, axis=1, keepdims=True)
        if not (np.isfinite(nw).all() and (nwl > 0).all()):
            raise ValueError("gbuffer.normal: expected finite non-zero normals on covered pixels")
        nw = nw / nwl
    if degenerate.any():  # a hit on a zero-area face: fall back to the G-buffer's normal
        ng[degenerate] = nw[degenerate]
        ln = np.where(degenerate, 1.0, ln)
    ng = ng / ln[:, None]
    ng = np.where((np.einsum("nc,nc->n", ng, to_eye) < 0)[:, None], -ng, ng)
    if normals == "geometric":
        nh = ng
    else:
        if normals == "shading":
            if mesh.vertex_normals is None:
                raise ValueError("normals: 'shading' needs mesh.vertex_normals, got a mesh without them "
                                 "(load it with load_mesh(..., vertex_normals=True))")
            vn = mesh.vertex_normals.detach().cpu().double().numpy()[mesh.faces.cpu().numpy()[f]]
            nh = np.einsum("nk,nkc->nc", bary, vn)
        else:
            nh = nw
        nl = np.linalg.norm(nh, axis=1, keepdims=True)
        bad = ~(np.isfinite(nl[:, 0]) & (nl[:, 0] > 1e-12))
        nh = np.where(bad[:, None], ng, nh / np.where(bad[:, None], 1.0, nl))
        nh = np.where((np.einsum("nc,nc->n", nh, ng) < 0)[:, None], -nh, nh)
    return keys.astype(np.uint64), p, ng, nh


# ----------------------------------------------------------------------------------------------
# Embree
# ----------------------------------------------------------------------------------------------

_SCENES: "OrderedDict[str, tuple]" = OrderedDict()
_SCENES_LOCK = threading.Lock()


def _embree_scene(mesh: Mesh, key: str | None = None):
    """A committed ``embreex`` scene of ``mesh`` (cached per process by content hash, 4 entries)."""
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    key = key or mesh.content_hash()
    with _SCENES_LOCK:
        if key in _SCENES:
            _SCENES.move_to_end(key)
            return _SCENES[key][0]
        v = np.ascontiguousarray(mesh.vertices.detach().cpu().numpy(), dtype=np.float32)
        f = np.ascontiguousarray(mesh.faces.cpu().numpy(), dtype=np.int32)
        scene = rtcore_scene.EmbreeScene()
        geom = TriangleMesh(scene, v, f)
        z = np.zeros((1, 3), np.float32)
        scene.run(z, np.array([[0, 0, 1]], np.float32), query="OCCLUDED")  # commits (not thread-safe)
        _SCENES[key] = (scene, geom, v, f)
        while len(_SCENES) > 4:
            _SCENES.popitem(last=False)
        return scene


def _occluded_ids(scene, origins: np.ndarray, directions: np.ndarray, max_distance: float) -> np.ndarray:
    """Raw embreex OCCLUDED query: ``(N,)`` int32, ``0`` where a hit lies within d, ``-1`` where none.

    ``origins``/``directions`` are ``(N, 3)`` float32 (any strides). The far distance goes in as
    a scalar (embreex fills every ray's ``tfar``; it does not check the length of an array).
    """
    dists = None if math.isinf(max_distance) else float(np.float32(max_distance))
    return scene.run(origins, directions, dists=dists, query="OCCLUDED")


def _default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class _RayGen:
    """Fast path: chunked float32 direction generation into planar (per-thread) buffers."""

    def __init__(self, org, t, b, n, delta, spp, sampler, seed, keys):
        c32 = lambda x: np.ascontiguousarray(x.T, dtype=np.float32)  # (3, N) planar
        self.orgT, self.tT, self.bT, self.nT = c32(org), c32(t), c32(b), c32(n)
        self.delta, self.spp, self.sampler, self.seed, self.keys = delta, spp, sampler, seed, keys
        j = np.arange(spp, dtype=np.float64)
        self.a = (j / spp).astype(np.float32)[None, :]
        ang = 2.0 * np.pi * np.mod(j * _GOLDEN, 1.0)
        self.c = np.cos(ang).astype(np.float32)[None, :]
        self.s = np.sin(ang).astype(np.float32)[None, :]
        self.local = threading.local()

    def new_buffers(self, P: int, L=None):
        n = P * self.spp
        L = L if L is not None else SimpleNamespace()
        L.cap = P
        L.org = np.empty(3 * n, np.float32)  # planar (3, P, S): x-plane, y-plane, z-plane
        L.dir = np.empty(3 * n, np.float32)
        L.tmp3 = np.empty(3 * n, np.float32)
        L.tmp = [np.empty(n, np.float32) for _ in range(3)]
        return L

    def buffers(self, P: int):
        """This thread's buffers for ``P`` pixels (reused, grown on demand)."""
        L = self.local
        if getattr(L, "cap", 0) < P:
            self.new_buffers(P, L)
        return L

    def directions(self, lo: int, hi: int, L) -> tuple[np.ndarray, np.ndarray]:
        """Origins and directions of pixels ``lo:hi`` as ``(P·S, 3)`` float32 views of planar buffers."""
        P, S = hi - lo, self.spp
        n = P * S
        org = L.org[: 3 * n].reshape(3, P, S)
        np.copyto(org, self.orgT[:, lo:hi, None])
        u, r, z = (tm[:n].reshape(P, S) for tm in L.tmp)
        if self.sampler == "lattice":
            np.add(self.a, self.delta[lo:hi, None], out=u)
            c, s = self.c, self.s
        else:
            uu, vv = _ray_uniforms(self.seed, self.keys[lo:hi], S)
            u[...] = np.minimum(uu, 1.0 - 2.0 ** -24)
            phi = (2.0 * np.pi) * vv
            c, s = np.cos(phi).astype(np.float32), np.sin(phi).astype(np.float32)
        np.sqrt(u, out=r)
        np.subtract(np.float32(1.0), u, out=z)  # u <= 1 after float32 rounding: no clamp needed
        np.sqrt(z, out=z)
        d = L.dir[: 3 * n].reshape(3, P, S)
        tmp = L.tmp3[: 3 * n].reshape(3, P, S)
        np.multiply(self.tT[:, lo:hi, None], c, out=d)  # r (cos φ t + sin φ b) + z n, per plane
        np.multiply(self.bT[:, lo:hi, None], s, out=tmp)
        np.add(d, tmp, out=d)
        np.multiply(d, r, out=d)
        np.multiply(self.nT[:, lo:hi, None], z, out=tmp)
        np.add(d, tmp, out=d)
        return org.reshape(3, n).T, d.reshape(3, n).T


class _Work:
    """One tracing pass: per work item, directions then Embree OCCLUDED; timings summed over threads."""

    def __init__(self, gen: _RayGen, scene, max_distance: float):
        self.gen, self.scene, self.max_distance, self.spp = gen, scene, max_distance, gen.spp
        self.gen_time = 0.0
        self.trace_time = 0.0
        self._lock = threading.Lock()

    def __call__(self, lo: int, hi: int) -> tuple[int, int, np.ndarray]:
        L = self.gen.buffers(hi - lo)
        t0 = time.perf_counter()
        org, dirs = self.gen.directions(lo, hi, L)
        t1 = time.perf_counter()
        occ = _occluded_ids(self.scene, org, dirs, self.max_distance)  # 0 occluded, -1 free
        t2 = time.perf_counter()
        with self._lock:
            self.gen_time += t1 - t0
            self.trace_time += t2 - t1
        return lo, hi, occ.reshape(hi - lo, self.spp).sum(axis=1, dtype=np.int32) + self.spp


def _frames(nh: np.ndarray, xi2: np.ndarray | None):
    """Tangent frame per point; for the lattice the azimuth shift 2π·ξ2 is folded into it (float32)."""
    t, b = _onb(nh)
    if xi2 is not None:
        ca, sa = np.cos(2 * np.pi * xi2)[:, None], np.sin(2 * np.pi * xi2)[:, None]
        t, b = ca * t + sa * b, -sa * t + ca * b
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)
    return f32(t), f32(b), f32(nh)


@dataclass(frozen=True, eq=False)
class PixelRays:
    """The reference's rays from the covered pixels of a G-buffer (:meth:`Tracer.pixel_rays`).

    Attributes:
        keys: ``(N,)`` uint64 keys ``b·H·W + row·W + col`` of the covered pixels, ascending.
        points: ``(N, 3)`` float64 world-space surface points ``p`` (from ``face_id`` and ``bary``).
        geometric_normals: ``(N, 3)`` float64 unit two-sided face normals (facing the camera).
        normals: ``(N, 3)`` float64 unit hemisphere normals (the geometric ones for
            ``normals="geometric"``; see the module docstring).
        origins: ``(N, 3)`` float32 ray origins ``p + ε·n_g``.
        spp, seed, sampler: the sampler's settings; ``shape``: the G-buffer's ``(B, 1, H, W)``.
    """

    keys: np.ndarray
    points: np.ndarray
    geometric_normals: np.ndarray
    normals: np.ndarray
    origins: np.ndarray
    spp: int
    seed: int
    sampler: str
    shape: tuple[int, int, int, int]
    _gen: _RayGen = field(repr=False)

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def chunk(self, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Origins and directions of pixels ``lo:hi`` (``0 <= lo <= hi <= len(self)``).

        Returns two ``((hi − lo)·spp, 3)`` float32 arrays (ray ``j`` of pixel ``i`` at row
        ``(i − lo)·spp + j``), freshly allocated: views of planar ``(3, n)`` storage, exactly the
        rays :meth:`Tracer.count_occluded` traces (float32 unit directions, cosine-weighted).
        """
        lo = check_int(lo, "lo", minimum=0)
        hi = check_int(hi, "hi", minimum=lo)
        if hi > len(self):
            raise ValueError(f"hi: expected <= {len(self)} (the number of covered pixels), got {hi}")
        return self._gen.directions(lo, hi, self._gen.new_buffers(hi - lo))


class Tracer:
    """Ray queries against one world-space mesh with Embree (float32 rays): the reference's engine.

    Built by :func:`make_tracer`; :func:`reference_ao` is ``make_tracer(mesh).trace_pixels(...)``.
    The Embree scene is built on first use from the mesh as it is then (later in-place edits of
    ``mesh`` are not seen; make a new tracer) and shared by tracers of meshes with the same
    content (a per-process cache of 4 scenes). Methods may be called from several threads.

    Attributes:
        mesh: the :class:`~ssao_torch.mesh.Mesh`.
    """

    def __init__(self, mesh: Mesh):
        self.mesh = check_mesh(mesh)
        self._scene_obj = None
        self._scene_lock = threading.Lock()

    def __repr__(self) -> str:
        return f"Tracer(mesh with {self.mesh.num_vertices} vertices, {self.mesh.num_faces} faces)"

    @property
    def scene(self):
        """The committed ``embreex`` scene (built on first access)."""
        if self._scene_obj is None:
            with self._scene_lock:
                if self._scene_obj is None:
                    self._scene_obj = _embree_scene(self.mesh)
        return self._scene_obj

    def occluded(self, origins, directions, max_distance=math.inf) -> np.ndarray:
        """Does the ray ``origins[i] + t·directions[i]``, ``0 <= t <= max_distance``, hit any triangle?

        Args:
            origins, directions: ``(N, 3)`` arrays (converted to float32; any strides). Distances
                are in units of ``|directions[i]|`` (unit directions: world units).
            max_distance: ``> 0``, ``math.inf`` for unbounded (as :func:`reference_ao`'s).

        Returns:
            ``(N,)`` bool.
        """
        o = np.asarray(origins, dtype=np.float32)
        dr = np.asarray(directions, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"origins: expected shape (N, 3), got {tuple(o.shape)}")
        if dr.shape != o.shape:
            raise ValueError(f"directions: expected shape {tuple(o.shape)} (as origins), got {tuple(dr.shape)}")
        d = _check_distance(max_distance)
        if o.shape[0] == 0:
            return np.zeros(0, bool)
        return _occluded_ids(self.scene, o, dr, d) != -1

    def pixel_rays(self, gbuffer: GBuffer, spp: int = 256, seed: int = 0, *, normals: str = "geometric",
                   sampler: str = "lattice", offset: float | None = None, camera: Camera | None = None) -> PixelRays:
        """The rays :func:`reference_ao` traces for ``gbuffer`` (arguments and checks as there)."""
        cam, B, H, W, _, spp, seed = _prepare(self.mesh, gbuffer, math.inf, spp, seed, normals, sampler, offset,
                                              camera)
        return self._pixel_rays(gbuffer, cam, (B, 1, H, W), spp, seed, normals, sampler, offset)

    def _pixel_rays(self, gbuffer, cam, shape, spp, seed, normals, sampler, offset) -> PixelRays:
        mesh = self.mesh
        keys, p, ng, nh = _surface(mesh, gbuffer, cam, normals)
        N = keys.shape[0]
        eps = (default_offset(p, mesh.diagonal()) if offset is None else np.full(N, float(offset))) if N \
            else np.zeros(0)
        org = np.ascontiguousarray(p + eps[:, None] * ng, dtype=np.float32)
        xi1, xi2 = _pixel_shifts(seed, keys)
        t, b, n = _frames(nh, xi2 if sampler == "lattice" else None)
        delta = (xi1 / spp).astype(np.float32)
        gen = _RayGen(org, t, b, n, delta, spp, sampler, seed, keys)
        return PixelRays(keys, p, ng, nh, org, spp, seed, sampler, tuple(shape), gen)

    def count_occluded(self, rays: PixelRays, max_distance, *, num_threads: int | None = None,
                       chunk_rays: int = 1 << 16, progress: bool | None = None,
                       stats: dict | None = None) -> np.ndarray:
        """Trace ``rays`` (from :meth:`pixel_rays`): ``(N,)`` int64 occluded rays per pixel.

        ``max_distance``, ``num_threads``, ``chunk_rays``, ``progress`` and ``stats`` (``gen_s``,
        ``trace_s``, ``rays``, ``threads``) as :func:`reference_ao`'s. The counts do not depend on
        the threads or the chunking.
        """
        if not isinstance(rays, PixelRays):
            raise TypeError(f"rays: expected PixelRays (from Tracer.pixel_rays), got {type(rays).__name__}")
        d = _check_distance(max_distance)
        nt = _default_threads() if num_threads is None else check_int(num_threads, "num_threads", minimum=1)
        chunk_rays = check_int(chunk_rays, "chunk_rays", minimum=1)
        _check_rays_in_flight(nt, chunk_rays, rays.spp, max(1, len(rays)))
        return self._count(rays, d, nt, chunk_rays, progress, stats if stats is not None else {})

    def _count(self, rays: PixelRays, d: float, nt: int, chunk_rays: int, progress, st: dict) -> np.ndarray:
        N, spp = len(rays), rays.spp
        counts = np.zeros(N, np.int64)
        st.update(threads=nt)
        if not N:
            st.update(gen_s=0.0, trace_s=0.0, rays=0)
            return counts
        work = _Work(rays._gen, self.scene, d)
        P = max(1, chunk_rays // spp)
        ranges = [(lo, min(N, lo + P)) for lo in range(0, N, P)]
        total = N * spp
        from tqdm.auto import tqdm

        disable = (None if total >= 2e7 else True) if progress is None else (not progress)
        with tqdm(total=total, unit="ray", unit_scale=True, desc="reference AO", disable=disable, leave=False) as bar:
            if nt == 1 or len(ranges) == 1:
                for lo, hi in ranges:
                    lo, hi, c = work(lo, hi)
                    counts[lo:hi] = c
                    bar.update((hi - lo) * spp)
            else:
                ex = ThreadPoolExecutor(max_workers=nt)
                try:
                    futs = [ex.submit(work, lo, hi) for lo, hi in ranges]
                    for fu in as_completed(futs):
                        lo, hi, c = fu.result()
                        counts[lo:hi] = c
                        bar.update((hi - lo) * spp)
                finally:  # on an error or Ctrl-C, drop the queued chunks instead of tracing them
                    ex.shutdown(wait=True, cancel_futures=True)
        st.update(gen_s=work.gen_time, trace_s=work.trace_time, rays=total)
        return counts

    def trace_pixels(self, gbuffer: GBuffer, max_distance, spp: int = 256, seed: int = 0, *,
                     return_stderr: bool = False, normals: str = "geometric", sampler: str = "lattice",
                     offset: float | None = None, camera: Camera | None = None, num_threads: int | None = None,
                     chunk_rays: int = 1 << 16, progress: bool | None = None, stats: dict | None = None,
                     dtype: torch.dtype | None = None):
        """:func:`reference_ao` of :attr:`mesh`: same arguments, checks and results.

        ``dtype`` (default: ``gbuffer.bary``'s float dtype) is the dtype of the returned images;
        ``torch.float64`` gives the exact occluded fractions.
        """
        t_start = time.perf_counter()
        call = _check_call(self.mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera,
                           num_threads, chunk_rays)
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype: expected None or a floating torch.dtype, got {dtype!r}")
        B, H, W, spp = call.B, call.H, call.W, call.spp
        st = stats if stats is not None else {}
        st.update(gen_s=0.0, trace_s=0.0, rays=0, threads=call.num_threads, cache="off")
        rays = self._pixel_rays(gbuffer, call.camera, (B, 1, H, W), spp, call.seed, normals, sampler, offset)
        counts = self._count(rays, call.max_distance, call.num_threads, call.chunk_rays, progress, st)
        ao64, se64 = _finish(counts, rays.keys, B, H, W, spp, torch.empty(0, dtype=torch.float64), True)
        st["wall_s"] = time.perf_counter() - t_start
        like = gbuffer.bary
        if dtype is None:
            dtype = like.dtype if like.is_floating_point() else torch.float32
        ao, se = ao64.to(device=like.device, dtype=dtype), se64.to(device=like.device, dtype=dtype)
        return (ao, se) if return_stderr else ao


def make_tracer(mesh: Mesh) -> Tracer:
    """A :class:`Tracer` of ``mesh`` (world space): Embree occlusion queries and the reference's rays.

    >>> import math, numpy as np, torch
    >>> from ssao_torch import Mesh
    >>> plane = Mesh(torch.tensor([[-1., 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]]),
    ...              torch.tensor([[0, 1, 2], [0, 2, 3]]))
    >>> tr = make_tracer(plane)
    >>> tr.occluded(np.array([[0., 1, 0], [0., 1, 0]]), np.array([[0., -1, 0], [0., 1, 0]]), math.inf).tolist()
    [True, False]
    """
    return Tracer(mesh)


def _prepare(mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera):
    cam, B, H, W = _validate(mesh, gbuffer, camera)
    d = _check_distance(max_distance)
    spp = _check_spp(spp)
    seed = check_int(seed, "seed", minimum=0)
    if seed >= 2 ** 63:
        raise ValueError(f"seed: expected an int < 2**63, got {seed}")
    check_choice(normals, "normals", _NORMALS)
    check_choice(sampler, "sampler", _SAMPLERS)
    if offset is not None:
        ok = not isinstance(offset, bool) and isinstance(offset, (int, float, np.integer, np.floating))
        if not (ok and math.isfinite(offset) and offset >= 0):
            raise ValueError(f"offset: expected None or a finite float >= 0 (world units), got {offset!r}")
    return cam, B, H, W, d, spp, seed


class _Call(NamedTuple):
    """The checked arguments of one reference call."""

    camera: Camera
    B: int
    H: int
    W: int
    max_distance: float
    spp: int
    seed: int
    num_threads: int
    chunk_rays: int


def _check_rays_in_flight(nt: int, chunk_rays: int, spp: int, items: int) -> None:
    # rays in flight: each of nt threads holds one work item of max(1, chunk_rays // spp) pixels
    rays_per_item = max(1, chunk_rays // spp) * spp
    check_alloc(min(nt, items) * rays_per_item * _BYTES_PER_RAY,
                f"spp/chunk_rays/num_threads ({nt} thread(s) x {rays_per_item} rays in flight)")


def _check_call(mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera, num_threads,
                chunk_rays) -> _Call:
    """Every check of :func:`reference_ao` (also used by :func:`ssao_torch.cache.cached_reference_ao`)."""
    cam, B, H, W, d, spp, seed = _prepare(mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera)
    nt = _default_threads() if num_threads is None else check_int(num_threads, "num_threads", minimum=1)
    chunk_rays = check_int(chunk_rays, "chunk_rays", minimum=1)
    _check_rays_in_flight(nt, chunk_rays, spp, max(1, B * H * W))
    return _Call(cam, B, H, W, d, spp, seed, nt, chunk_rays)


def _finish(occ_count, keys, B, H, W, spp, like: torch.Tensor, return_stderr: bool):
    ao = np.ones(B * H * W, np.float64)
    se = np.zeros(B * H * W, np.float64)
    q = occ_count.astype(np.float64) / spp
    ao[keys.astype(np.int64)] = 1.0 - q
    se[keys.astype(np.int64)] = np.sqrt(q * (1.0 - q) / (spp - 1))
    dtype = like.dtype if like.is_floating_point() else torch.float32
    to = lambda a: torch.from_numpy(a.reshape(B, 1, H, W)).to(device=like.device, dtype=dtype)
    return (to(ao), to(se)) if return_stderr else to(ao)


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------

def reference_ao(mesh: Mesh, gbuffer: GBuffer, max_distance, spp: int = 256, seed: int = 0, *,
                 return_stderr: bool = False, normals: str = "geometric", sampler: str = "lattice",
                 offset: float | None = None, camera: Camera | None = None, num_threads: int | None = None,
                 chunk_rays: int = 1 << 16, progress: bool | None = None, stats: dict | None = None):
    """Ray-traced ambient occlusion of every covered G-buffer pixel (Embree, cosine-weighted).

    See the module docstring for the exact definition, the sampler, the offset ε and the error
    estimate. No file I/O: :func:`ssao_torch.cache.cached_reference_ao` is the same call through
    the on-disk cache. ``reference_ao(mesh, ...)`` is ``make_tracer(mesh).trace_pixels(...)``.

    Args:
        mesh: the :class:`~ssao_torch.mesh.Mesh` the G-buffer was rendered from (world space).
        gbuffer: a :class:`~ssao_torch.gbuffer.GBuffer` of B views, H×W; only ``face_id``
            ``(B, 1, H, W)``, ``bary`` ``(B, 3, H, W)`` and ``mask`` ``(B, 1, H, W)`` are read
            (plus ``normal`` for ``normals="gbuffer"``).
        max_distance: occluder distance ``d`` in world units, ``> 0``; ``math.inf`` for unbounded
            (any value beyond float32's range, ~3.4e38, e.g. ``1e300``, is treated as ``math.inf``:
            Embree's rays are float32). NaN and values ``<= 0`` raise ``ValueError``.
        spp: rays per pixel, in ``[2, MAX_SPP]`` (:data:`MAX_SPP` = 2²⁰).
        seed: sampler seed (int in [0, 2**63)); same inputs + seed → bit-identical output.
        return_stderr: also return the per-pixel standard-error estimate.
        normals: hemisphere normal: ``"geometric"`` (two-sided face normal, default), ``"shading"``
            (interpolated ``mesh.vertex_normals``) or ``"gbuffer"`` (``gbuffer.normal``).
        sampler: ``"lattice"`` (rotated Fibonacci lattice, default) or ``"random"`` (iid).
        offset: ray-origin offset ε in world units (default: :func:`default_offset`).
        camera: the camera if ``gbuffer.camera`` is None (batch 1 or B, same H×W).
        num_threads: tracing threads (default: the CPUs this process may use).
        chunk_rays: about this many rays per work item (memory ~56 B per ray per thread).
        progress: tqdm bar: ``None`` = only for runs of >= 2·10⁷ rays on a terminal.
        stats: optional dict filled with timings (``gen_s``, ``trace_s`` summed over threads,
            ``wall_s``), ``rays``, ``threads`` and ``cache`` (always ``"off"`` here; see
            :func:`~ssao_torch.cache.cached_reference_ao`).

    Returns:
        ``ao``: ``(B, 1, H, W)`` in [0, 1] on ``gbuffer``'s device and float dtype (1 = unoccluded,
        background 1); with ``return_stderr=True`` the tuple ``(ao, stderr)``, ``stderr``
        ``(B, 1, H, W)`` ≥ 0 (background 0). Not differentiable (a fixed target).

    Raises:
        TypeError / ValueError: naming the argument, for wrong types, shapes or values; ``mesh``
        when ``gbuffer.mesh_fingerprint`` (set by the rasterizer) names another mesh than
        ``mesh``; ``gbuffer`` or ``spp/chunk_rays/num_threads`` when the estimated memory
        (480 bytes per G-buffer pixel; 100 bytes per ray in flight, ``num_threads ·
        max(chunk_rays, spp)`` rays) exceeds :func:`ssao_torch._checks.memory_limit`.

    >>> from ssao_torch import Camera, GBuffer, Mesh
    >>> import torch
    >>> plane = Mesh(torch.tensor([[-9., 0, -9], [9, 0, -9], [9, 0, 9], [-9, 0, 9]]),
    ...              torch.tensor([[0, 1, 2], [0, 2, 3]]))
    >>> cam = Camera.look_at((0., 2., 0.), (0., 0., 0.), (0., 0., -1.), 30., 1, 1)
    >>> fid = torch.zeros(1, 1, 1, 1, dtype=torch.int64)
    >>> bary = torch.tensor([1 / 3, 1 / 3, 1 / 3]).reshape(1, 3, 1, 1)
    >>> z = torch.zeros(1, 3, 1, 1)
    >>> gb = GBuffer(z, z, z[:, :1], fid >= 0, fid, bary, camera=cam)
    >>> ao, se = reference_ao(plane, gb, max_distance=float("inf"), spp=64, return_stderr=True)
    >>> ao.item(), se.item()  # an open plane is unoccluded
    (1.0, 0.0)
    """
    return make_tracer(mesh).trace_pixels(
        gbuffer, max_distance, spp, seed, return_stderr=return_stderr, normals=normals, sampler=sampler,
        offset=offset, camera=camera, num_threads=num_threads, chunk_rays=chunk_rays, progress=progress, stats=stats)


def reference_ao_loop(mesh: Mesh, gbuffer: GBuffer, max_distance, spp: int = 256, seed: int = 0, *,
                      return_stderr: bool = False, normals: str = "geometric", sampler: str = "lattice",
                      offset: float | None = None, camera: Camera | None = None, num_threads: int | None = None,
                      chunk_rays: int = 1 << 16, progress: bool | None = None, stats: dict | None = None):
    """Slow, obviously correct oracle of :func:`reference_ao` (tiny meshes and images only).

    Same signature, checks, definition and outputs as :func:`reference_ao`, but a per-pixel
    Python loop: the point and normal from the face's vertices and the barycentrics, each
    direction straight from the sampler's formula (:func:`cosine_directions`, float64, no frame
    folding), and intersections by brute-force Möller–Trumbore
    (:func:`ssao_torch._geometry.ray_triangle`) against every triangle in float64 — no Embree.
    It differs from the fast path only on rays that graze an edge or pass within float32
    rounding of the distance ``d``. ``num_threads``/``chunk_rays`` are checked but the loop is
    single-threaded; ``progress`` is ignored; ``stats`` gets ``rays``, ``threads`` (1), ``cache``
    (``"off"``), ``gen_s`` (0), ``trace_s`` and ``wall_s``.
    """
    t_start = time.perf_counter()
    cam, B, H, W, d, spp, seed = _prepare(mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera)
    if num_threads is not None:
        check_int(num_threads, "num_threads", minimum=1)
    check_int(chunk_rays, "chunk_rays", minimum=1)
    keys, p, ng, nh = _surface(mesh, gbuffer, cam, normals)
    tris = mesh.vertices.detach().cpu().double().numpy()[mesh.faces.cpu().numpy()]
    diag = mesh.diagonal()
    counts = np.zeros(keys.shape[0], np.int64)
    for i in range(keys.shape[0]):
        eps = float(default_offset(p[i:i + 1], diag)[0]) if offset is None else float(offset)
        o = p[i] + eps * ng[i]
        dirs = _pixel_directions_loop(nh[i], spp, seed, int(keys[i]), sampler)
        t, _, _, hit = ray_triangle(o, dirs, tris)
        counts[i] = int((hit & (t > 0) & (t <= d)).any(axis=1).sum())
    if stats is not None:
        wall = time.perf_counter() - t_start
        stats.update(gen_s=0.0, trace_s=wall, rays=int(keys.shape[0]) * spp, threads=1, cache="off", wall_s=wall)
    return _finish(counts, keys, B, H, W, spp, gbuffer.bary, return_stderr)


def embree_gbuffer(mesh: Mesh, camera: Camera, *, dtype=torch.float32) -> GBuffer:
    """A ray-cast G-buffer: Embree first hits of rays from the eye through every pixel centre.

    For tests, benchmarks and cross-checking the rasterizer. Pixel centres follow
    :func:`~ssao_torch.conventions.pixel_centers_ndc`; the ray through pixel (i, j) goes from the
    camera centre towards the unprojected NDC point (float64 matrices, float32 Embree rays). Hits
    with a view depth outside the camera's [near, far] count as background (like a clipping
    rasterizer). ``position``/``normal`` are view space, recomputed in float64 from the hit face and
    barycentrics; the normal is the two-sided geometric one (``dot(normal, position) <= 0``).

    Args:
        mesh: world-space mesh.
        camera: B views of H×W.
        dtype: float dtype of the returned buffers (on ``mesh``'s device).

    Returns:
        :class:`~ssao_torch.gbuffer.GBuffer` with ``camera`` and ``mesh_fingerprint`` set, no albedo.
    """
    from .conventions import pixel_centers_ndc

    check_mesh(mesh)
    check_camera(camera)
    B, H, W = camera.batch_size, camera.height, camera.width
    check_perspective(camera.proj, "camera.proj")
    # float64 per-view ray set-up and hit records (~300 B per pixel of one view) + the outputs
    check_alloc(H * W * 300 + B * H * W * (9 * 8 + 8 + 10 * dtype.itemsize),
                f"camera ({B} view(s) of {W} x {H} pixels)")
    scene = _embree_scene(mesh)
    V = mesh.vertices.detach().cpu().double().numpy()
    Fc = mesh.faces.cpu().numpy()
    view = camera.view.detach().cpu().double().numpy()
    proj = camera.proj.detach().cpu().double().numpy()
    near, far = (t.detach().cpu().double().numpy() for t in camera.near_far)
    ndc = pixel_centers_ndc(H, W, dtype=torch.float64).reshape(-1, 2).numpy()
    out = {k: np.zeros((B, c, H * W)) for k, c in (("position", 3), ("normal", 3), ("bary", 3))}
    fid_all = np.full((B, 1, H * W), -1, np.int64)
    for bi in range(B):
        inv = np.linalg.inv(proj[bi] @ view[bi])
        eye = np.linalg.inv(view[bi])[:3, 3]
        clip = np.concatenate([ndc, np.ones((H * W, 1)), np.ones((H * W, 1))], axis=1)  # far plane
        pw = clip @ inv.T
        pw = pw[:, :3] / pw[:, 3:]
        dirs = pw - eye
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        res = scene.run(np.ascontiguousarray(np.broadcast_to(eye, dirs.shape), dtype=np.float32),
                        np.ascontiguousarray(dirs, dtype=np.float32), query="INTERSECT", output=True)
        fid = res["primID"].astype(np.int64)
        ok = fid >= 0
        bary = np.stack((1.0 - res["u"] - res["v"], res["u"], res["v"]), axis=1).astype(np.float64)
        tri = V[Fc[np.where(ok, fid, 0)]]
        p = np.einsum("nk,nkc->nc", bary, tri)
        pv = p @ view[bi][:3, :3].T + view[bi][:3, 3]
        ok &= (-pv[:, 2] >= near[bi]) & (-pv[:, 2] <= far[bi])
        ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) @ view[bi][:3, :3].T
        ng /= np.maximum(np.linalg.norm(ng, axis=1, keepdims=True), 1e-300)
        ng = np.where((np.einsum("nc,nc->n", ng, pv) > 0)[:, None], -ng, ng)
        okc = ok[:, None]
        out["position"][bi] = np.where(okc, pv, 0.0).T
        out["normal"][bi] = np.where(okc, ng, 0.0).T
        out["bary"][bi] = np.where(okc, bary, 0.0).T
        fid_all[bi, 0] = np.where(ok, fid, -1)
    dev = mesh.device
    t = lambda a, c: torch.from_numpy(a.reshape(B, c, H, W)).to(device=dev, dtype=dtype)
    pos = t(out["position"], 3)
    face_id = torch.from_numpy(fid_all.reshape(B, 1, H, W)).to(dev)
    return GBuffer(position=pos, normal=t(out["normal"], 3), depth=-pos[:, 2:3], mask=face_id >= 0,
                   face_id=face_id, bary=t(out["bary"], 3), camera=camera, mesh_fingerprint=mesh_fingerprint(mesh))


class ReferenceAO(nn.Module):
    """Thin module around :func:`reference_ao`: stores the settings, ``forward(mesh, gbuffer)``.

    Args: as :func:`reference_ao` (``max_distance``, ``spp``, ``seed`` and the keyword options).
    """

    def __init__(self, max_distance, spp: int = 256, seed: int = 0, **options):
        super().__init__()
        self.max_distance = _check_distance(max_distance)
        self.spp = _check_spp(spp)
        self.seed = check_int(seed, "seed", minimum=0)
        self.options = dict(options)

    def forward(self, mesh: Mesh, gbuffer: GBuffer):
        return reference_ao(mesh, gbuffer, self.max_distance, self.spp, self.seed, **self.options)

    def extra_repr(self) -> str:
        return f"max_distance={self.max_distance}, spp={self.spp}, seed={self.seed}, options={self.options}"
