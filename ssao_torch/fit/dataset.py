"""The fitting data set: G-buffers and ray-traced references of the configured views, built once.

:func:`build_dataset` loads each scene of an :class:`~ssao_torch.fit.config.ExperimentConfig`,
rasterises the selected views (:func:`ssao_torch.raster.rasterize`) and ray-traces their
references (:func:`ssao_torch.cache.cached_reference_ao`, with ``d = reference.distance ·
scene.scale``). Both are cached on disk under ``reference.cache_dir``: the reference by the
reference's own cache (keyed by mesh, camera, resolution, d, spp, seed and sampler version), the
G-buffers in ``<cache_dir>/gbuffers/<key>.pt`` keyed by a SHA-256 of the mesh contents, the camera
matrices, the resolution and the rasteriser's source (so a changed rasteriser invalidates them).
A G-buffer cache file that does not load or does not match is recomputed, never used.
**One entry per view** (G-buffer and reference): a view's reference (whose sampler stream is
keyed by the pixel's index in its batch) is the same whichever views it is built with — by one
process, by one rank of a distributed run (:mod:`ssao_torch.fit.distributed`), or streamed.

**Bounded memory.** :func:`plan_views` lists the views (:class:`ViewRef`) without rendering;
:func:`build_views` builds and caches them, keeping them (one :class:`ViewSet`) or not (one view
at a time, returning :class:`ViewRecord` s); :class:`StreamedViews` then reads them back from the
cache in batches of ``data.batch_views`` views for every evaluation (:class:`InMemoryViews` is
the same interface over a :class:`ViewSet` in memory).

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
from ..guard import GuardBand
from ..scenes import load_scene

__all__ = ["ViewSet", "Dataset", "build_dataset", "gbuffer_cached", "resolve_views", "ViewRef", "ViewPlan",
           "plan_views", "ViewRecord", "build_views", "StreamedViews", "InMemoryViews"]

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
        guard_gbuffer: with ``[data] guard_band``: the B views rendered with the guard band
            (:func:`ssao_torch.guard.guard_band`: ``H' × W'``, the inner pixel grid kept), which
            the estimator runs on before :func:`ssao_torch.guard.crop` (:func:`ssao_torch.fit.model.render`);
            ``None``: no guard band. References, masks and the blur stay on the inner view.
        guard_band: where the inner view sits in ``guard_gbuffer`` (:class:`~ssao_torch.guard.GuardBand`,
            the same for every view: one resolution); ``None`` with ``guard_gbuffer``.
    """

    gbuffer: GBuffer
    reference: torch.Tensor
    stderr: torch.Tensor
    distance: torch.Tensor
    scenes: tuple[str, ...]
    views: tuple[int, ...]
    guard_gbuffer: GBuffer | None = None
    guard_band: GuardBand | None = None

    def __post_init__(self):
        if (self.guard_gbuffer is None) != (self.guard_band is None):
            raise ValueError("guard_gbuffer, guard_band: expected both or neither, got "
                             f"{type(self.guard_gbuffer).__name__}, {type(self.guard_band).__name__}")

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
        wide = None if self.guard_gbuffer is None else self.guard_gbuffer.to(device, dtype)
        return ViewSet(self.gbuffer.to(device, dtype), f(self.reference), f(self.stderr), f(self.distance),
                       self.scenes, self.views, wide, self.guard_band)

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
        bands = {s.guard_band for s in sets}
        if len(bands) != 1:
            raise ValueError(f"sets: expected the same guard band in every ViewSet (or none), got {bands}")
        band = sets[0].guard_band
        wide = None if band is None else GBuffer.cat([s.guard_gbuffer for s in sets])
        return ViewSet(GBuffer.cat([s.gbuffer for s in sets]), torch.cat([s.reference for s in sets]),
                       torch.cat([s.stderr for s in sets]), torch.cat([s.distance for s in sets]),
                       sum((s.scenes for s in sets), ()), sum((s.views for s in sets), ()), wide, band)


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


def _gbuffer_key(mesh, camera: Camera) -> str:
    h = hashlib.sha256()
    h.update(f"v{_GBUFFER_CACHE_VERSION}|{camera.width}x{camera.height}|{_raster_source_hash()}|".encode())
    h.update(mesh.content_hash().encode())
    h.update(camera.view.detach().cpu().double().numpy().tobytes())
    h.update(camera.proj.detach().cpu().double().numpy().tobytes())
    return h.hexdigest()[:32]


def _load_gbuffer(path: Path, key: str, camera: Camera, fingerprint: str | None) -> GBuffer | None:
    """The cached G-buffer ``path`` (verified: key, shape) or ``None`` (absent, corrupt, other)."""
    if not path.is_file():
        return None
    try:
        blob = torch.load(path, map_location=camera.device, weights_only=True)
        if blob.get("key") == key:
            g = GBuffer(**{**blob["fields"], "mesh_fingerprint": fingerprint}, camera=camera)
            if g.position.shape == (camera.batch_size, 3, camera.height, camera.width):
                log.debug("G-buffer cache hit %s", path)
                return g
        log.warning("G-buffer cache entry %s does not match; recomputing", path)
    except Exception as e:  # a corrupt file: recompute, never use
        log.warning("G-buffer cache entry %s unreadable (%s); recomputing", path, e)
    return None


def gbuffer_cached(mesh, camera: Camera, cache_dir: str | Path | None) -> GBuffer:
    """``rasterize(mesh, camera)`` through an on-disk cache (``None``: no cache).

    Args:
        mesh: :class:`~ssao_torch.mesh.Mesh`.
        camera: :class:`Camera` of B views, W × H.
        cache_dir: folder for ``<key>.pt`` files (written atomically through a unique temporary:
            concurrent builders, e.g. the ranks of a distributed run, never see half a file).

    Returns:
        The :class:`GBuffer` (``camera`` set to ``camera``).
    """
    from ..raster import rasterize

    if cache_dir is None:
        return rasterize(mesh, camera)
    key = _gbuffer_key(mesh, camera)
    path = Path(cache_dir) / f"{key}.pt"
    # the fingerprint is recomputed, not trusted: an entry of older code may carry a stale one
    g = _load_gbuffer(path, key, camera, mesh_fingerprint(mesh))
    if g is not None:
        return g
    g = rasterize(mesh, camera)
    blob = {"key": key, "fields": {fl.name: getattr(g, fl.name) for fl in fields(g)
                                   if fl.name not in ("camera", "mesh_fingerprint") and getattr(g, fl.name) is not None}}
    atomic_write(path, lambda p: torch.save(blob, p))  # a unique temporary: concurrent builders don't collide
    if g.camera is None:
        g = GBuffer(**{**{fl.name: getattr(g, fl.name) for fl in fields(g)}, "camera": camera})
    return g


# ------------------------------------------------------------------------------ views: plan, build, stream
@dataclass(frozen=True)
class ViewRef:
    """One view of the experiment: ``scene_ref`` (the config's scene string), the scene's
    ``name``, ``view`` (index into the scene file's cameras) and ``split`` (``"train"``/``"test"``).
    ``id`` is ``"<scene>:<view>"`` (as ``params.json``'s ``"views"``)."""

    scene_ref: str
    scene: str
    view: int
    split: str

    @property
    def id(self) -> str:
        return f"{self.scene}:{self.view}"


@dataclass(frozen=True, eq=False)
class ViewPlan:
    """Every view of an experiment in a fixed order (config order: training scenes with their
    train views, then their test views, then the test scenes), before anything is rendered;
    ``scales``/``distances`` per scene name as in :class:`Dataset`. ``scenes`` holds the loaded
    scenes (by ``scene_ref``) for reuse."""

    train: tuple[ViewRef, ...]
    test: tuple[ViewRef, ...]
    scales: dict
    distances: dict
    scenes: dict


def plan_views(cfg: ExperimentConfig, *, device=None) -> ViewPlan:
    """The views of ``cfg`` (split resolved, indices checked); loads each scene once.

    Raises:
        ValueError: a view index out of range (naming the config key), no training view, a scene
            listed twice.
        FileNotFoundError: an unknown scene.
    """
    train, test, scales, dists, scenes = [], [], {}, {}, {}
    tail = []
    for i, s in enumerate(cfg.data.scenes):
        scene = load_scene(s.scene, device=device)
        tv, sv = resolve_views(len(scene.cameras), s.train_views, s.test_views, f"data.scenes[{i}]")
        if scene.name in scales:
            raise ValueError(f"config: data.scenes[{i}].scene: scene {scene.name!r} listed twice")
        scales[scene.name] = scene.scale
        dists[scene.name] = cfg.reference.distance * scene.scale
        scenes[s.scene] = scene
        train += [ViewRef(s.scene, scene.name, v, "train") for v in tv]
        test += [ViewRef(s.scene, scene.name, v, "test") for v in sv]
    for i, s in enumerate(cfg.data.test_scenes):
        scene = load_scene(s, device=device)
        if scene.name in scales:
            raise ValueError(f"config: data.test_scenes[{i}]: scene {scene.name!r} is also a training scene")
        scales[scene.name] = scene.scale
        dists[scene.name] = cfg.reference.distance * scene.scale
        scenes[s] = scene
        tail += [ViewRef(s, scene.name, v, "test") for v in range(len(scene.cameras))]
    return ViewPlan(tuple(train), tuple(test + tail), scales, dists, scenes)


@dataclass(frozen=True, eq=False)
class ViewRecord:
    """Where one view's G-buffer and reference live in the cache (what a streamed batch loads):
    the :class:`ViewRef`, its camera (1 view), ``d``, the G-buffer entry (path, key, mesh
    fingerprint) and the reference entry (key, fields, shape)."""

    ref: ViewRef
    camera: Camera
    distance: float
    gbuffer_path: Path
    gbuffer_key: str
    fingerprint: str | None
    ref_key: str
    ref_fields: dict
    ref_shape: tuple
    n_covered: int = 0


def _trace_threads() -> int | None:
    """Embree threads per process: the reference's default (every core of this process's
    affinity) in one process; under torchrun that share divided by the ranks of this node
    (``LOCAL_WORLD_SIZE``), so N ranks on a node do not run N × cores threads."""
    import os

    local = os.environ.get("LOCAL_WORLD_SIZE")
    if not local or "RANK" not in os.environ:
        return None
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, int(local)))


def _guard_gbuffer(mesh, cam: Camera, cfg: ExperimentConfig, gdir) -> tuple[GBuffer | None, GuardBand | None]:
    """With ``[data] guard_band`` set (non-zero): the G-buffer of :func:`ssao_torch.guard.guard_band`'s
    wide camera (through the G-buffer cache, keyed by the wide camera) and the band; else ``(None, None)``."""
    margin = getattr(cfg.data, "guard_band", 0)
    if not margin:
        return None, None
    from ..guard import guard_band

    wide_cam, band = guard_band(cam, margin)
    return gbuffer_cached(mesh, wide_cam, gdir), band


def _one_view(scene, ref: ViewRef, cfg: ExperimentConfig, device, tracer_box: list, *, record: bool = False):
    """G-buffer and reference of one view (each through its cache), as a 1-view :class:`ViewSet`
    (and its :class:`ViewRecord` when ``record``). One view per cache entry: the reference of a
    view is the same whichever other views are built with it, by one process or by any rank."""
    from ..cache import cached_reference_ao, load_reference, reference_key
    from ..reference import make_tracer

    if record and not cfg.reference.cache_dir:
        raise ValueError("data.batch_views: streaming views needs the reference cache (reference.cache_dir is '')")

    cam = scene.camera(cfg.data.width, cfg.data.height, views=[ref.view], device=device)
    cache = cfg.reference.cache_dir or None
    gdir = None if cache is None else Path(cache) / "gbuffers"
    g = gbuffer_cached(scene.mesh, cam, gdir)
    d = cfg.reference.distance * scene.scale
    kw = dict(spp=cfg.reference.spp, seed=cfg.reference.seed)
    rk, hit = None, None
    if cache is not None:  # a hit builds no BVH; misses of one scene share one tracer
        rk = reference_key(scene.mesh, g, d, **kw)
        hit = load_reference(cache, *rk, dtype=torch.float64, device=g.position.device)
    if hit is not None:
        ref_ao, err = hit
    else:
        if not tracer_box:
            tracer_box.append(make_tracer(scene.mesh))
        ref_ao, err = cached_reference_ao(scene.mesh, g, d, cache_dir=cache, return_stderr=True, tracer=tracer_box[0],
                                          num_threads=_trace_threads(), **kw)
    wide, band = _guard_gbuffer(scene.mesh, cam, cfg, gdir)
    vs = ViewSet(g, ref_ao.to(g.position.dtype), err.to(g.position.dtype),
                 torch.full((1,), d, dtype=g.position.dtype, device=g.position.device), (ref.scene,), (ref.view,),
                 wide, band)
    if not record:
        return vs, None
    gkey = _gbuffer_key(scene.mesh, cam)
    rec = ViewRecord(ref, cam, d, gdir / f"{gkey}.pt", gkey, g.mesh_fingerprint, *rk, n_covered=vs.n_covered)
    return vs, rec


def build_views(refs, cfg: ExperimentConfig, *, device=None, scenes: dict | None = None, keep: bool = True,
                record: bool = False, on_view=None) -> tuple[ViewSet | None, list]:
    """G-buffers and references of ``refs`` (:class:`ViewRef` s), each view through the caches.

    Args:
        refs: the views, in order.
        cfg: the experiment.
        device: torch device.
        scenes: loaded scenes by ``scene_ref`` (e.g. :attr:`ViewPlan.scenes`; others are loaded).
        keep: return the views as one :class:`ViewSet` (``False``: build/cache only, return ``None``
            and hold at most one view at a time — the bounded-memory path).
        record: also return a :class:`ViewRecord` per view (needs ``reference.cache_dir``).
        on_view: ``on_view(i, ref)`` after each view (progress).

    Returns:
        ``(views or None, records)`` (``records`` empty unless ``record``).
    """
    scenes = dict(scenes or {})
    sets, recs = [], []
    tracers: dict = {}
    for i, r in enumerate(refs):
        if r.scene_ref not in scenes:
            scenes[r.scene_ref] = load_scene(r.scene_ref, device=device)
        vs, rec = _one_view(scenes[r.scene_ref], r, cfg, device, tracers.setdefault(r.scene_ref, []), record=record)
        if keep:
            sets.append(vs)
        if rec is not None:
            recs.append(rec)
        if on_view is not None:
            on_view(i, r)
    return (ViewSet.cat(sets) if keep and sets else None), recs


def _log_views(refs, cfg: ExperimentConfig, plan: ViewPlan) -> None:
    for sc in dict.fromkeys(r.scene for r in refs):
        vs = [r.view for r in refs if r.scene == sc]
        log.info("scene %s: views %s, %dx%d, d = %.4g (%.3g x scale %.4g), %d spp", sc, vs, cfg.data.width,
                 cfg.data.height, plan.distances[sc], cfg.reference.distance, plan.scales[sc], cfg.reference.spp)


class StreamedViews:
    """Views read from the caches in batches of ``batch`` views, never all in memory at once.

    Built from :class:`ViewRecord` s (:func:`build_views` with ``record=True`` wrote every entry
    first). :meth:`batches` loads each batch's G-buffers (``torch.load(weights_only=True)``, key
    and shape checked) and references (:func:`ssao_torch.cache.load_reference`, checksum and
    fields checked) anew; an entry that went missing or fails a check is rebuilt
    (:func:`build_views`), never used. ``n_covered`` (covered pixels) is counted once at build.
    """

    def __init__(self, records: list, batch: int, cfg: ExperimentConfig, n_covered: int | None = None, *,
                 device=None, scenes: dict | None = None, dtype=torch.float32):
        if batch < 1:
            raise ValueError(f"batch: expected views per batch >= 1, got {batch}")
        self.records, self.batch, self.cfg = list(records), int(batch), cfg
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.dtype = dtype
        self.n_covered = int(sum(r.n_covered for r in self.records) if n_covered is None else n_covered)
        self._scenes = dict(scenes or {})

    @property
    def n_views(self) -> int:
        return len(self.records)

    @property
    def scenes(self) -> tuple[str, ...]:
        return tuple(r.ref.scene for r in self.records)

    @property
    def views(self) -> tuple[int, ...]:
        return tuple(r.ref.view for r in self.records)

    def _load(self, rec: ViewRecord, dtype) -> ViewSet:
        from ..cache import load_reference

        g = _load_gbuffer(rec.gbuffer_path, rec.gbuffer_key, rec.camera, rec.fingerprint)
        hit = None if g is None else load_reference(self.cfg.reference.cache_dir, rec.ref_key, rec.ref_fields,
                                                     rec.ref_shape, dtype=g.position.dtype, device=g.position.device)
        if hit is None:  # gone or damaged since the build: rebuild through the caches
            log.warning("view %s: cache entry missing or invalid; rebuilding it", rec.ref.id)
            vs, _ = build_views([rec.ref], self.cfg, device=self.device, scenes=self._scenes)
        else:
            mesh = None
            if getattr(self.cfg.data, "guard_band", 0):
                sref = rec.ref.scene_ref
                if sref not in self._scenes:
                    self._scenes[sref] = load_scene(sref, device=self.device)
                mesh = self._scenes[sref].mesh
            gdir = Path(self.cfg.reference.cache_dir) / "gbuffers"
            wide, band = (None, None) if mesh is None else _guard_gbuffer(mesh, rec.camera, self.cfg, gdir)
            vs = ViewSet(g, hit[0], hit[1], torch.full((1,), rec.distance, dtype=g.position.dtype,
                                                      device=g.position.device), (rec.ref.scene,), (rec.ref.view,),
                         wide, band)
        return vs if dtype is None else vs.to(dtype=dtype)

    def batches(self, dtype=None):
        """Yield the views as :class:`ViewSet` s of at most ``batch`` views (cast to ``dtype``).

        Each view is loaded and copied into the batch's tensors (allocated once from the first
        view) before the next is loaded, so a batch costs one batch of memory, not two; the
        G-buffer's ``albedo`` (not used by SSAO, the blurs or the loss) is dropped."""
        for i in range(0, len(self.records), self.batch):
            recs = self.records[i:i + self.batch]
            n = len(recs)
            first = self._load(recs[0], dtype)
            if n == 1:
                yield _drop_albedo(first)
                continue
            g0 = first.gbuffer
            gf = {fl.name: getattr(g0, fl.name) for fl in fields(g0)}
            bufs = {k: torch.empty((n, *v.shape[1:]), dtype=v.dtype, device=v.device)
                    for k, v in gf.items() if isinstance(v, torch.Tensor) and k != "albedo"}
            ref = torch.empty((n, *first.reference.shape[1:]), dtype=first.reference.dtype, device=first.reference.device)
            err, dist = torch.empty_like(ref), torch.empty((n,), dtype=first.distance.dtype, device=first.distance.device)
            cams, fps, scenes, views, wides = [], [], [], [], []
            for j, rec in enumerate(recs):
                vs = first if j == 0 else self._load(rec, dtype)
                first = None
                g = vs.gbuffer
                for k, b in bufs.items():
                    b[j:j + 1].copy_(getattr(g, k))
                ref[j:j + 1].copy_(vs.reference)
                err[j:j + 1].copy_(vs.stderr)
                dist[j:j + 1].copy_(vs.distance)
                cams.append(g.camera)
                fps.append(g.mesh_fingerprint)
                scenes += vs.scenes
                views += vs.views
                band = vs.guard_band
                if vs.guard_gbuffer is not None:  # the guard band's wide G-buffers (a second, wider copy)
                    wides.append(_drop_albedo_g(vs.guard_gbuffer))
                del vs, g
            fp = fps[0] if all(f == fps[0] for f in fps) else None
            gb = GBuffer(**{**{k: None for k in gf}, **bufs, "camera": Camera.cat(cams), "mesh_fingerprint": fp})
            wide = GBuffer.cat(wides) if wides else None
            yield ViewSet(gb, ref, err, dist, tuple(scenes), tuple(views), wide, band if wides else None)


def _drop_albedo_g(g: GBuffer) -> GBuffer:
    if g.albedo is None:
        return g
    return GBuffer(**{**{fl.name: getattr(g, fl.name) for fl in fields(g)}, "albedo": None})


def _drop_albedo(vs: ViewSet) -> ViewSet:
    if vs.gbuffer.albedo is None and (vs.guard_gbuffer is None or vs.guard_gbuffer.albedo is None):
        return vs
    wide = None if vs.guard_gbuffer is None else _drop_albedo_g(vs.guard_gbuffer)
    return ViewSet(_drop_albedo_g(vs.gbuffer), vs.reference, vs.stderr, vs.distance, vs.scenes, vs.views, wide,
                   vs.guard_band)


class InMemoryViews:
    """A :class:`ViewSet` held in memory, handed out whole (``batch = 0``) or in slices of
    ``batch`` views (bounds the autograd graph, not the data); same interface as
    :class:`StreamedViews`."""

    def __init__(self, views: ViewSet | None, batch: int = 0, *, dtype=None, device=None):
        self.views_set, self.batch = views, int(batch)
        self._cast: dict = {}
        self.n_covered = 0 if views is None else views.n_covered
        self.dtype = views.reference.dtype if views is not None else (dtype or torch.float32)
        self.device = views.reference.device if views is not None else torch.device(device or "cpu")

    @property
    def n_views(self) -> int:
        return 0 if self.views_set is None else self.views_set.batch_size

    @property
    def scenes(self) -> tuple[str, ...]:
        return () if self.views_set is None else self.views_set.scenes

    @property
    def views(self) -> tuple[int, ...]:
        return () if self.views_set is None else self.views_set.views

    def batches(self, dtype=None):
        vs = self.views_set
        if vs is None:
            return
        if dtype is not None and dtype != vs.reference.dtype:
            if dtype not in self._cast:
                self._cast[dtype] = vs.to(dtype=dtype)
            vs = self._cast[dtype]
        B = vs.batch_size
        if self.batch <= 0 or self.batch >= B:
            yield vs
            return
        for i in range(0, B, self.batch):
            yield _slice(vs, i, min(i + self.batch, B))


def _slice(vs: ViewSet, lo: int, hi: int) -> ViewSet:
    wide = None if vs.guard_gbuffer is None else vs.guard_gbuffer[lo:hi]
    return ViewSet(vs.gbuffer[lo:hi], vs.reference[lo:hi], vs.stderr[lo:hi], vs.distance[lo:hi], vs.scenes[lo:hi],
                   vs.views[lo:hi], wide, vs.guard_band)


def build_dataset(cfg: ExperimentConfig, *, device=None) -> Dataset:
    """G-buffers and references of every train/test view of ``cfg`` (float32, on ``device``).

    Training scenes contribute their ``train_views`` to ``train`` and their ``test_views`` to
    ``test``; every view of a ``test_scenes`` scene is a test view. Each view is rasterised and
    traced on its own (one cache entry per view, :func:`build_views`), so a view's reference does
    not depend on which views it is built with (one process, a shard of a distributed run).

    Raises:
        ValueError: a view index out of range (naming the config key) or no training view.
        FileNotFoundError: an unknown scene.
    """
    plan = plan_views(cfg, device=device)
    _log_views(plan.train + plan.test, cfg, plan)
    train, _ = build_views(plan.train, cfg, device=device, scenes=plan.scenes)
    test, _ = build_views(plan.test, cfg, device=device, scenes=plan.scenes) if plan.test else (None, [])
    return Dataset(train, test, plan.scales, plan.distances)


def _subset(vs: ViewSet, idx: list[int]) -> ViewSet:
    t = torch.tensor(idx, device=vs.reference.device)
    wide = None if vs.guard_gbuffer is None else vs.guard_gbuffer[t]
    return ViewSet(vs.gbuffer[t], vs.reference[t], vs.stderr[t], vs.distance[t],
                   tuple(vs.scenes[i] for i in idx), tuple(vs.views[i] for i in idx), wide, vs.guard_band)
