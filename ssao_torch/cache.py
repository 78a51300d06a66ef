"""On-disk cache of ray-traced reference AO images (npz + JSON metadata), verified on every load.

An entry is two files in the cache directory, named by the entry's key (a SHA-256 hex digest of
everything the result depends on, see :func:`make_key`):

* ``<key>.npz`` holds the arrays (``ao`` and ``stderr``, float64 ``(B, 1, H, W)``: a round trip is
  exact whatever the caller's dtype);
* ``<key>.json`` holds the metadata: the key, the fields it was made from, the SHA-256 of the npz
  file's bytes, the arrays' shapes and the format version.

:func:`load_entry` returns ``None`` (and the caller recomputes) unless *all* of these hold: both
files exist and parse, the JSON's key and fields equal the requested ones, the npz bytes hash to
the recorded digest, the arrays have the expected names, shapes and dtype, and every value is
finite and in [0, 1]. A corrupt, tampered or mismatching entry is therefore never used silently:
a ``UserWarning`` says why it was rejected. Writes are atomic (temporary file + ``os.replace``).

:func:`cached_reference_ao` is :func:`~ssao_torch.reference.reference_ao` through this cache: the
core op itself does no file I/O.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write_bytes

__all__ = ["CACHE_FORMAT_VERSION", "make_key", "load_entry", "save_entry", "entry_paths", "cached_reference_ao",
           "reference_key", "load_reference"]

CACHE_FORMAT_VERSION = 2
_ARRAYS = ("ao", "stderr")


def _canonical(fields: dict) -> str:
    return json.dumps(fields, sort_keys=True, separators=(",", ":"), allow_nan=True)


def make_key(fields: dict) -> str:
    """SHA-256 hex digest of a JSON-serialisable ``fields`` dict (sorted keys; ``inf`` allowed)."""
    return hashlib.sha256(_canonical(fields).encode()).hexdigest()


def entry_paths(cache_dir, key: str) -> tuple[Path, Path]:
    """``(npz_path, json_path)`` of the entry ``key`` in ``cache_dir``."""
    d = Path(cache_dir)
    return d / f"{key}.npz", d / f"{key}.json"


def _reject(path: Path, why: str) -> None:
    warnings.warn(f"reference cache: ignoring entry {path.name}: {why}; recomputing", UserWarning, stacklevel=3)
    return None


def load_entry(cache_dir, key: str, fields: dict, shape: tuple[int, ...]) -> dict[str, np.ndarray] | None:
    """Load and verify the entry ``key``; ``None`` if it is absent or fails any check.

    Args:
        cache_dir: the cache directory.
        key: ``make_key(fields)``.
        fields: the fields the key was made from (compared with the stored ones).
        shape: expected shape of every array, ``(B, 1, H, W)``.

    Returns:
        ``{"ao": (B, 1, H, W) float64, "stderr": (B, 1, H, W) float64}`` or ``None``.
    """
    npz_path, json_path = entry_paths(cache_dir, key)
    try:
        have_npz, have_json = npz_path.is_file(), json_path.is_file()
    except OSError as e:  # e.g. a folder without search permission: treat as absent, recompute
        return _reject(npz_path, f"cannot look it up in {str(npz_path.parent)!r} ({type(e).__name__}: {e})")
    if not have_npz and not have_json:
        return None
    if not (have_npz and have_json):
        return _reject(npz_path, "one of its two files (.npz/.json) is missing")
    try:
        meta = json.loads(json_path.read_text())
    except (OSError, ValueError) as e:
        return _reject(json_path, f"unreadable metadata ({type(e).__name__})")
    if not isinstance(meta, dict):
        return _reject(json_path, "metadata is not a JSON object")
    if meta.get("format_version") != CACHE_FORMAT_VERSION:
        return _reject(json_path, f"format version {meta.get('format_version')!r} != {CACHE_FORMAT_VERSION}")
    if meta.get("key") != key:
        return _reject(json_path, "stored key does not match the file name")
    if _canonical(meta.get("fields")) != _canonical(fields):
        return _reject(json_path, "stored fields do not match the request")
    try:
        raw = npz_path.read_bytes()
    except OSError as e:
        return _reject(npz_path, f"unreadable data ({type(e).__name__})")
    if hashlib.sha256(raw).hexdigest() != meta.get("npz_sha256"):
        return _reject(npz_path, "data checksum mismatch (file modified or truncated)")
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile/numpy raise many types on corrupt data
        return _reject(npz_path, f"corrupt npz ({type(e).__name__})")
    if sorted(arrays) != sorted(_ARRAYS):
        return _reject(npz_path, f"arrays {sorted(arrays)} != {sorted(_ARRAYS)}")
    for k in _ARRAYS:
        a = arrays[k]
        if a.shape != tuple(shape) or a.dtype != np.float64:
            return _reject(npz_path, f"{k}: shape/dtype {a.shape}/{a.dtype} != {tuple(shape)}/float64")
        if not (np.isfinite(a).all() and a.min(initial=0.0) >= 0.0 and a.max(initial=0.0) <= 1.0):
            return _reject(npz_path, f"{k}: values outside [0, 1] or non-finite")
    return arrays


def _atomic_write(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)  # temporary file beside it + os.replace (ssao_torch._io)


def save_entry(cache_dir, key: str, fields: dict, arrays: dict[str, np.ndarray], extra: dict | None = None) -> Path:
    """Write the entry ``key`` (npz first, then the JSON that vouches for it); return the npz path.

    ``extra`` is stored in the JSON for humans (timings, ray counts) and not checked on load. Each
    file is written atomically; an ``OSError`` (unwritable folder, a file in the way, disk full)
    propagates — :func:`cached_reference_ao` turns it into a warning.
    """
    npz_path, json_path = entry_paths(cache_dir, key)
    npz_path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **{k: np.ascontiguousarray(arrays[k], dtype=np.float64) for k in _ARRAYS})
    raw = buf.getvalue()
    _atomic_write(npz_path, raw)
    meta = {"format_version": CACHE_FORMAT_VERSION, "key": key, "fields": fields,
            "npz_sha256": hashlib.sha256(raw).hexdigest(),
            "shapes": {k: list(np.shape(arrays[k])) for k in _ARRAYS}, "info": extra or {}}
    _atomic_write(json_path, json.dumps(meta, indent=1, sort_keys=True, allow_nan=True).encode())
    return npz_path


# ----------------------------------------------------------------------------------------------
# reference_ao through the cache
# ----------------------------------------------------------------------------------------------

def _hash_tensor(*ts: torch.Tensor) -> str:
    h = hashlib.sha256()
    for t in ts:
        a = t.detach().cpu()
        a = a.double() if a.is_floating_point() else a.long()
        h.update(str(tuple(a.shape)).encode())
        h.update(np.ascontiguousarray(a.numpy()).tobytes())
    return h.hexdigest()


def _reference_fields(mesh, gbuffer, cam, B, H, W, d, spp, seed, normals, sampler, offset) -> dict:
    """The fields a reference entry's key is made from (everything the result depends on)."""
    from .reference import SAMPLER_VERSION

    fields = {
        "what": "ssao_torch.reference_ao", "sampler_version": SAMPLER_VERSION, "mesh": mesh.content_hash(),
        "camera": _hash_tensor(cam.view, cam.proj), "batch": B, "width": W, "height": H,
        "gbuffer": _hash_tensor(gbuffer.face_id, gbuffer.bary),
        "max_distance": "inf" if math.isinf(d) else repr(float(d)), "spp": spp, "seed": seed,
        "normals": normals, "sampler": sampler, "offset": None if offset is None else repr(float(offset)),
    }
    if normals == "shading":
        fields["vertex_normals"] = _hash_tensor(mesh.vertex_normals)
    if normals == "gbuffer":
        fields["gbuffer_normal"] = _hash_tensor(gbuffer.normal)
    return fields


def reference_key(mesh, gbuffer, max_distance, spp: int = 256, seed: int = 0, *, normals: str = "geometric",
                  sampler: str = "lattice", offset: float | None = None, camera=None) -> tuple[str, dict, tuple]:
    """The cache entry of ``reference_ao(mesh, gbuffer, ...)`` without tracing anything:
    ``(key, fields, shape)`` with ``shape = (B, 1, H, W)`` — what :func:`load_reference` takes
    (the streamed fitter keeps these per view instead of the images). Same checks as
    :func:`cached_reference_ao`."""
    from .reference import _check_call

    call = _check_call(mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera, None, 1 << 16)
    fields = _reference_fields(mesh, gbuffer, call.camera, call.B, call.H, call.W, call.max_distance, call.spp,
                               call.seed, normals, sampler, offset)
    return make_key(fields), fields, (call.B, 1, call.H, call.W)


def load_reference(cache_dir, key: str, fields: dict, shape: tuple[int, ...], *, dtype=torch.float32,
                   device=None) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(ao, stderr)`` ``shape`` tensors of ``dtype`` from the verified entry ``key`` of
    :func:`reference_key`, or ``None`` when it is absent or fails a check (:func:`load_entry`)."""
    hit = load_entry(cache_dir, key, fields, shape)
    if hit is None:
        return None
    return (torch.from_numpy(hit["ao"]).to(device=device, dtype=dtype),
            torch.from_numpy(hit["stderr"]).to(device=device, dtype=dtype))


def cached_reference_ao(mesh, gbuffer, max_distance, spp: int = 256, seed: int = 0, *, cache_dir,
                        return_stderr: bool = False, normals: str = "geometric", sampler: str = "lattice",
                        offset: float | None = None, camera=None, num_threads: int | None = None,
                        chunk_rays: int = 1 << 16, progress: bool | None = None, stats: dict | None = None,
                        tracer=None):
    """:func:`~ssao_torch.reference.reference_ao` through the on-disk cache in ``cache_dir``.

    Same arguments, checks and return values as ``reference_ao``, plus:

    Args:
        cache_dir: directory of the cache (a str or an ``os.PathLike``; created on the first
            write); ``None`` computes without a cache (``stats["cache"] == "off"``). The key
            hashes the mesh, camera, G-buffer (face ids and barycentrics), resolution, d, spp,
            seed, sampler, normals, offset and :data:`~ssao_torch.reference.SAMPLER_VERSION`
            (:func:`make_key`). A cache that cannot be read or written (a read-only folder, a file
            in the way) never loses the result: it is computed (and returned) with a
            ``UserWarning`` naming the path and the reason (``stats["cache"] == "write-failed"``
            when the write failed).
        stats: as ``reference_ao``'s; ``stats["cache"]`` is ``"hit"``, ``"miss"``, ``"off"`` or
            ``"write-failed"``. On a hit only ``cache`` and ``wall_s`` are updated (``rays`` stays 0).
        tracer: a :func:`~ssao_torch.reference.make_tracer` of ``mesh`` to reuse (default: built
            here, and only on a miss: a hit builds no BVH). Several views of one scene share one.

    Concurrent callers (several processes, ranks of a distributed run on a shared folder) are
    safe: every file is written to a unique temporary and renamed, the JSON that vouches for the
    npz last, so a reader sees a complete entry or none; two writers of one key write the same
    bytes (the result is deterministic), and a writer killed half-way leaves at most an npz
    without its JSON, which is rejected and recomputed.

    Returns:
        As ``reference_ao``: ``ao`` (or ``(ao, stderr)``) ``(B, 1, H, W)`` on ``gbuffer``'s device
        and float dtype. The stored entry is float64, so a hit is exact whatever the dtype.
    """
    from .reference import _check_call, make_tracer

    t_start = time.perf_counter()
    call = _check_call(mesh, gbuffer, max_distance, spp, seed, normals, sampler, offset, camera, num_threads,
                       chunk_rays)
    if cache_dir is not None and not isinstance(cache_dir, (str, os.PathLike)):
        raise TypeError(f"cache_dir: expected None, a str or an os.PathLike, got {type(cache_dir).__name__}")
    kw = dict(normals=normals, sampler=sampler, offset=offset, camera=camera, num_threads=num_threads,
              chunk_rays=chunk_rays, progress=progress)
    if cache_dir is None:
        tracer = tracer if tracer is not None else make_tracer(mesh)
        return tracer.trace_pixels(gbuffer, max_distance, spp, seed, return_stderr=return_stderr, stats=stats, **kw)
    st = stats if stats is not None else {}
    st.update(gen_s=0.0, trace_s=0.0, rays=0, threads=call.num_threads, cache="off")
    like = gbuffer.bary
    fields = _reference_fields(mesh, gbuffer, call.camera, call.B, call.H, call.W, call.max_distance, call.spp,
                               call.seed, normals, sampler, offset)
    key = make_key(fields)
    hit = load_entry(cache_dir, key, fields, (call.B, 1, call.H, call.W))
    if hit is not None:
        st.update(cache="hit", wall_s=time.perf_counter() - t_start)
        ao = torch.from_numpy(hit["ao"]).to(device=like.device, dtype=like.dtype)
        se = torch.from_numpy(hit["stderr"]).to(device=like.device, dtype=like.dtype)
        return (ao, se) if return_stderr else ao
    st["cache"] = "miss"
    tracer = tracer if tracer is not None else make_tracer(mesh)
    run: dict = {}
    ao64, se64 = tracer.trace_pixels(gbuffer, max_distance, spp, seed, return_stderr=True, stats=run,
                                     dtype=torch.float64, **kw)
    st.update({k: v for k, v in run.items() if k not in ("cache", "wall_s")})
    st["wall_s"] = time.perf_counter() - t_start
    try:
        save_entry(cache_dir, key, fields, {"ao": ao64.cpu().numpy(), "stderr": se64.cpu().numpy()},
                   extra={k: v for k, v in st.items() if k != "cache"})
    except OSError as e:  # an unwritable cache must not lose the traced result
        warnings.warn(f"reference cache: could not write entry {key[:16]}... to {os.fspath(cache_dir)!r} "
                      f"({type(e).__name__}: {e}); returning the result uncached", UserWarning, stacklevel=2)
        st["cache"] = "write-failed"
    dtype = like.dtype if like.is_floating_point() else torch.float32
    ao, se = ao64.to(dtype=dtype), se64.to(dtype=dtype)
    return (ao, se) if return_stderr else ao
