"""Geometry shared by the slow oracles: the one ray–triangle intersection (Möller–Trumbore).

Used by :func:`ssao_torch.raster.rasterize_loop` (camera rays, nearest hit) and
:func:`ssao_torch.reference.reference_ao_loop` (AO rays, any hit). numpy, float64, vectorised
over rays × triangles; no Embree, no torch.
"""
from __future__ import annotations

import numpy as np

__all__ = ["ray_triangle"]

#: ``|det|`` at or below this counts as a ray parallel to the triangle's plane (or a degenerate
#: triangle): no hit. Anything larger has a finite ``1/det`` in float64.
DET_EPS = 1e-300


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``Σ_c a[..., c]·b[..., c]`` over the last axis (of size 3), broadcasting."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def ray_triangle(origins: np.ndarray, directions: np.ndarray, triangles: np.ndarray):
    """Möller–Trumbore intersection of ``S`` rays with ``F`` triangles (float64, closed triangles).

    Args:
        origins: ``(3,)`` (one origin for every ray) or ``(S, 3)`` ray origins.
        directions: ``(S, 3)`` ray directions (any length: ``t`` is in units of it).
        triangles: ``(F, 3, 3)`` vertex positions (``triangles[f, k]`` is vertex ``k`` of face ``f``).

    Returns:
        ``(t, u, v, hit)``, each ``(S, F)``: the ray parameter of the plane crossing
        ``origins + t·directions``, the barycentrics ``(u, v)`` of vertices 1 and 2 (vertex 0 has
        ``1 − u − v``) and ``hit``: the crossing lies in the closed triangle (``u >= 0``, ``v >= 0``,
        ``u + v <= 1``: a ray exactly through an edge hits both faces sharing it) and
        ``|det| > DET_EPS``. ``t`` is not restricted (the caller picks its range); where
        ``|det| <= DET_EPS``, ``t``/``u``/``v`` are 0.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.float64)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]  # (F, 3)
    d = d[:, None, :]  # (S, 1, 3)
    pv = np.cross(d, e2[None])  # (S, F, 3)
    det = _dot(pv, e1[None])
    ok = np.abs(det) > DET_EPS
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = (o[:, None, :] if o.ndim == 2 else o[None, None, :]) - v0[None]  # (S or 1, F, 3)
    u = _dot(tv, pv) * inv
    qv = np.cross(tv, e1[None])  # (S or 1, F, 3)
    v = _dot(d, qv) * inv
    t = _dot(e2[None], qv) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    return t, u, v, hit
