"""Shared pieces of the benchmarks: the synthetic G-buffer, the timing loop, and loading a module's
source from another git revision beside the current one.

Imported as ``benchmarks._common`` (each benchmark puts the repository root on ``sys.path``).
"""
from __future__ import annotations

import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

from ssao_torch.camera import Camera
from ssao_torch.conventions import pixel_centers_ndc
from ssao_torch.gbuffer import GBuffer


def synthetic_gbuffer(H: int, W: int, dtype=torch.float32, device="cpu", eye_x: float = 0.0) -> GBuffer:
    """A wavy wall (depth ≈ 3) with a box (depth 2.2) in front, seen by a camera at (eye_x, 0, 0)
    looking down −Z (60° vertical field of view, near 0.1, far 20; B = 1).

    Built in float64 and cast: ``position``/``normal`` (normals from finite differences of the
    position image), ``depth``, an all-covered ``mask``, ``albedo`` 0.7 and the camera.
    """
    cam = Camera.look_at((eye_x, 0.0, 0.0), (eye_x, 0.0, -1.0), (0.0, 1.0, 0.0), 60.0, W, H, near=0.1, far=20.0,
                         dtype=torch.float64)
    P = cam.proj[0]
    xy = pixel_centers_ndc(H, W, dtype=torch.float64)
    x, y = xy[..., 0], xy[..., 1]
    depth = 3.0 + 0.25 * torch.sin(6 * x) * torch.cos(5 * y)
    depth = torch.where((x.abs() < 0.3) & (y.abs() < 0.3), torch.full_like(depth, 2.2), depth)
    pos = torch.stack((x * depth / P[0, 0], y * depth / P[1, 1], -depth))[None]
    # normals from finite differences of the position image (cross of the two tangents)
    dx, dy = torch.zeros_like(pos), torch.zeros_like(pos)
    dx[..., :, 1:-1] = pos[..., :, 2:] - pos[..., :, :-2]
    dy[..., 1:-1, :] = pos[..., :-2, :] - pos[..., 2:, :]
    n = torch.linalg.cross(dx, dy, dim=1)
    n = torch.where(n.norm(dim=1, keepdim=True) > 0, n, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).view(1, 3, 1, 1))
    n = n / n.norm(dim=1, keepdim=True)
    mask = torch.ones(1, 1, H, W, dtype=torch.bool)
    f = lambda t: t.to(device=device, dtype=dtype)
    return GBuffer(position=f(pos), normal=f(n), depth=f(depth[None, None]), mask=mask.to(device),
                   face_id=torch.zeros(1, 1, H, W, dtype=torch.int64, device=device), bary=f(torch.zeros_like(pos)),
                   albedo=f(torch.full_like(pos, 0.7)), camera=cam.to(device=device, dtype=dtype))


def sync(device) -> None:
    """Wait for the device's queued work (CUDA); a no-op on the CPU."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def median_time(fn, repeats: int, *, device=None, clock=time.perf_counter) -> float:
    """Median of ``repeats`` timed calls of ``fn`` after one warm-up (seconds of ``clock``; the
    device is synchronised around each call)."""
    fn()
    sync(device)
    ts = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        sync(device)
        ts.append(clock() - t0)
    return statistics.median(ts)


def interleaved_times(fns: dict, repeats: int, *, device=None, clock=time.perf_counter) -> dict:
    """``{name: [seconds, ...]}``: ``repeats`` timed calls of each ``fns[name]``, round-robin (one
    call of each per round, after one warm-up of each), so that a machine whose speed drifts
    (a shared VM) slows every row of a ratio alike; the device is synchronised around each call."""
    for fn in fns.values():
        fn()
    sync(device)
    out = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = clock()
            fn()
            sync(device)
            out[k].append(clock() - t0)
    return out


def load_module_copy(text: str, name: str, path: Path):
    """Module source ``text`` (another revision's) as ``sys.modules[name]`` (``name`` inside the
    ``ssao_torch`` package, so that its relative imports resolve), from a copy written to ``path``
    (rewritten only when it differs: a real file, so that Numba caches its kernels between runs)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
