"""The fitting data set: G-buffers and ray-traced references of the configured views, built once.

:func:`build_dataset` loads each scene of an :class:`~ssao_torch.fit.config.ExperimentConfig`,
rasterises the selected views (:func:`ssao_torch.raster.rasterize`) and ray-traces their
references (:func:`ssao_torch.cache.cached_reference_ao`, with ``d = reference.distance ·
scene.scale``). Both are cached on disk under ``reference.cache_dir``: the reference by the
reference's own cache (keyed by mesh, camera, resolution, d, spp, seed and sampler version), the
G-buffers in ``<cache_dir>/gbuffers/<key>.pt`` keyed by a SHA-256 of the mesh contents, the camera
matrices, the resolution and the rasteriser's source (so a changed rasteriser invalidates them).
A G-buffer cache file that does not load or does not match is recomputed, never used.

All views of all scenes share one resolution, so the training views of several scenes are one
batch (:class:`ViewSet`): each view carries its own projection (in ``gbuffer.camera``) and its own
max distance ``d`` (``ViewSet.distance``), so parameters fitted as multiples of ``d`` are shared
across scenes of different size.
"""
from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from .._io import atomic_write
from ..camera import Camera
from .config import ExperimentConfig
from ..gbuffer import GBuffer, mesh_fingerprint
from ..scenes import load_scene

__all__ = ["ViewSet", "Dataset", "build_dataset", "gbuffer_cached", "resolve_views"]

log = logging.getLogger("ssao_torch.fit")

_GBUFFER_CACHE_VERSION = 1


@dataclass(frozen=True, eq=False)
class ViewSet:
    """B views (possibly from several scenes) with their references.

    Attributes:
        gbuffer: :class:`GBuffer` of the B views (``gbuffer.camera`` set: its ``proj`` is what
            SSAO projects with).
        reference: ``(B, 1, H, W)`` ray-traced AO in [0, 1] (1 = unoccluded; background 1).
        stderr: ``(B, 1, H, W)`` its per-pixel standard error (0 on background).
        distance: ``(B,)`` reference max distance ``d`` of each view, world units.
        scenes: per view, the scene name.
        views: per view, the index into its scene file's cameras.
    """

    gbuffer: GBuffer
    reference: torch.Tensor
    stderr: torch.Tensor
    distance: torch.Tensor
    scenes: tuple[str, ...]
    views: tuple[int, ...]

    @property
    def batch_size(self) -> int:
        return self.reference.shape[0]

    @property
    def mask(self) -> torch.Tensor:
        """``(B, 1, H, W)`` bool covered pixels."""
        return self.gbuffer.mask

    @property
    def n_covered(self) -> int:
        return int(self.gbuffer.mask.sum())

    def to(self, device=None, dtype=None) -> "ViewSet":
        """A copy on ``device`` with float tensors (G-buffer and camera included) cast to ``dtype``."""
        f = lambda t: t.to(device=device, dtype=dtype)
        return ViewSet(self.gbuffer.to(device, dtype), f(self.reference), f(self.stderr), f(self.distance),
                       self.scenes, self.views)

    def select(self, scene: str) -> "ViewSet":
        """The views of one scene."""
        idx = [i for i, s in enumerate(self.scenes) if s == scene]
        if not idx:
            raise ValueError(f"scene: expected one of {sorted(set(self.scenes))}, got {scene!r}")
        return _subset(self, idx)

    @staticmethod
    def cat(sets: "list[ViewSet]") -> "ViewSet":
        if not sets:
            raise ValueError("sets: expected a non-empty list of ViewSets")
        return ViewSet(GBuffer.cat([s.gbuffer for s in sets]), torch.cat([s.reference for s in sets]),
                       torch.cat([s.stderr for s in sets]), torch.cat([s.distance for s in sets]),
                       sum((s.scenes for s in sets), ()), sum((s.views for s in sets), ()))


@dataclass(frozen=True, eq=False)
class Dataset:
    """Train and test views of an experiment (``test`` may be ``None`` when no view is held out).

    ``scales`` maps scene name → its ``scale``; ``distances`` maps scene name → ``d`` (world units).
    """

    train: ViewSet
    test: ViewSet | None
    scales: dict
    distances: dict


def resolve_views(n_cameras: int, train_views, test_views, where: str) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Apply the default split (train = all but the last view, test = the last) and check indices."""
    if train_views is None and test_views is None:
        if n_cameras < 2:
            return tuple(range(n_cameras)), ()
        return tuple(range(n_cameras - 1)), (n_cameras - 1,)
    if train_views is None:
        train_views = tuple(i for i in range(n_cameras) if i not in test_views)
    if test_views is None:
        test_views = tuple(i for i in range(n_cameras) if i not in train_views)
    for key, vs in (("train_views", train_views), ("test_views", test_views)):
        for v in vs:
            if not 0 <= v < n_cameras:
                raise ValueError(f"config: {where}.{key}: view {v} out of range for a scene with {n_cameras} cameras")
    if not train_views:
        raise ValueError(f"config: {where}.train_views: expected at least one training view")
    return tuple(train_views), tuple(test_views)


def _raster_source_hash() -> str:
    from .. import raster

    try:
        return hashlib.sha256(Path(raster.__file__).read_bytes()).hexdigest()[:16]
    except OSError:
        return "unknown"


def gbuffer_cached(mesh, camera: Camera, cache_dir: str | Path | None) -> GBuffer:
    """``rasterize(mesh, camera)`` through an on-disk cache (``None``: no cache).

    Args:
        mesh: :class:`~ssao_torch.mesh.Mesh`.
        camera: :class:`Camera` of B views, W × H.
        cache_dir: folder for ``<key>.pt`` files.

    Returns:
        The :class:`GBuffer` (``camera`` set to ``camera``).
    """
    from ..raster import rasterize

    if cache_dir is None:
        return rasterize(mesh, camera)
    h = hashlib.sha256()
    h.update(f"v{_GBUFFER_CACHE_VERSION}|{camera.width}x{camera.height}|{_raster_source_hash()}|".encode())
    h.update(mesh.content_hash().encode())
    h.update(camera.view.detach().cpu().double().numpy().tobytes())
    h.update(camera.proj.detach().cpu().double().numpy().tobytes())
    key = h.hexdigest()[:32]
    path = Path(cache_dir) / f"{key}.pt"
    if path.is_file():
        try:
            blob = torch.load(path, map_location=camera.device, weights_only=True)
            if blob.get("key") == key:
                # the fingerprint is recomputed, not trusted: an entry of older code may carry a stale one
                g = GBuffer(**{**blob["fields"], "mesh_fingerprint": mesh_fingerprint(mesh)}, camera=camera)
                if g.position.shape == (camera.batch_size, 3, camera.height, camera.width):
                    log.debug("G-buffer cache hit %s", path)
                    return g
            log.warning("G-buffer cache entry %s does not match; recomputing", path)
        except Exception as e:  # a corrupt file: recompute, never use
            log.warning("G-buffer cache entry %s unreadable (%s); recomputing", path, e)
    g = rasterize(mesh, camera)
    blob = {"key": key, "fields": {fl.name: getattr(g, fl.name) for fl in fields(g)
                                   if fl.name != "camera" and getattr(g, fl.name) is not None}}
    atomic_write(path, lambda p: torch.save(blob, p))  # a unique temporary: concurrent builders don't collide
    if g.camera is None:
        g = GBuffer(**{**{fl.name: getattr(g, fl.name) for fl in fields(g)}, "camera": camera})
    return g


def _scene_views(scene_ref: str, views: tuple[int, ...], cfg: ExperimentConfig, device) -> ViewSet:
    from ..cache import cached_reference_ao

    scene = load_scene(scene_ref, device=device)
    cam = scene.camera(cfg.data.width, cfg.data.height, views=list(views), device=device)
    cache = cfg.reference.cache_dir or None
    g = gbuffer_cached(scene.mesh, cam, None if cache is None else Path(cache) / "gbuffers")
    d = cfg.reference.distance * scene.scale
    log.info("scene %s: views %s, %dx%d, d = %.4g (%.3g x scale %.4g), %d spp", scene.name, list(views),
             cfg.data.width, cfg.data.height, d, cfg.reference.distance, scene.scale, cfg.reference.spp)
    ref, err = cached_reference_ao(scene.mesh, g, d, spp=cfg.reference.spp, seed=cfg.reference.seed,
                                   cache_dir=cache, return_stderr=True)
    ref = ref.to(g.position.dtype)
    err = err.to(g.position.dtype)
    dist = torch.full((len(views),), d, dtype=g.position.dtype, device=g.position.device)
    return ViewSet(g, ref, err, dist, (scene.name,) * len(views), tuple(views))


def build_dataset(cfg: ExperimentConfig, *, device=None) -> Dataset:
    """G-buffers and references of every train/test view of ``cfg`` (float32, on ``device``).

    Training scenes contribute their ``train_views`` to ``train`` and their ``test_views`` to
    ``test``; every view of a ``test_scenes`` scene is a test view.

    Raises:
        ValueError: a view index out of range (naming the config key) or no training view.
        FileNotFoundError: an unknown scene.
    """
    train, test, scales, dists = [], [], {}, {}
    for i, s in enumerate(cfg.data.scenes):
        scene = load_scene(s.scene, device=device)
        tv, sv = resolve_views(len(scene.cameras), s.train_views, s.test_views, f"data.scenes[{i}]")
        if scene.name in scales:
            raise ValueError(f"config: data.scenes[{i}].scene: scene {scene.name!r} listed twice")
        scales[scene.name] = scene.scale
        dists[scene.name] = cfg.reference.distance * scene.scale
        # one rasterisation/reference pass per scene, split afterwards
        allv = tuple(tv) + tuple(sv)
        vs = _scene_views(s.scene, allv, cfg, device)
        n = len(tv)
        train.append(_subset(vs, list(range(n))))
        if sv:
            test.append(_subset(vs, list(range(n, len(allv)))))
    for i, s in enumerate(cfg.data.test_scenes):
        scene = load_scene(s, device=device)
        if scene.name in scales:
            raise ValueError(f"config: data.test_scenes[{i}]: scene {scene.name!r} is also a training scene")
        scales[scene.name] = scene.scale
        dists[scene.name] = cfg.reference.distance * scene.scale
        test.append(_scene_views(s, tuple(range(len(scene.cameras))), cfg, device))
    return Dataset(ViewSet.cat(train), ViewSet.cat(test) if test else None, scales, dists)


def _subset(vs: ViewSet, idx: list[int]) -> ViewSet:
    t = torch.tensor(idx, device=vs.reference.device)
    return ViewSet(vs.gbuffer[t], vs.reference[t], vs.stderr[t], vs.distance[t],
                   tuple(vs.scenes[i] for i in idx), tuple(vs.views[i] for i in idx))
