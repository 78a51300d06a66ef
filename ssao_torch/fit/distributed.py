r"""Fitting and reference generation over many processes and machines with ``torch.distributed``.

Launched by ``torchrun`` (one process per rank; ``gloo`` on CPUs, ``nccl`` when CUDA is there)::

    torchrun --nproc_per_node 2 -m ssao_torch.cli fit --config CONFIG --out RUN
    torchrun --nproc_per_node 2 -m ssao_torch.cli reference --config CONFIG      # fill the cache
    torchrun --nnodes 4 --nproc_per_node 8 --rdzv-backend c10d --rdzv-endpoint HOST:29400 \
             --rdzv-id fit1 -m ssao_torch.cli fit --config CONFIG --out RUN

**Sharding.** The views of the config in plan order (:func:`~ssao_torch.fit.dataset.plan_views`:
training views, then test views) are split into ``world_size`` contiguous blocks of sizes that
differ by at most one (:func:`shard`), training and test views separately; a rank builds — and,
on a cache miss, ray-traces — only its own block, so two ranks never trace the same view. The
cache entries are one per view and written atomically (:mod:`ssao_torch.cache`), so concurrent
ranks on a shared folder are safe, and a rank killed mid-write leaves no entry that would be used.

**The loss** is the global mean over all covered pixels of all views (each view weighs by its
covered pixel count, not per-rank averages): every rank evaluates ``Σ_b loss_b · n_b / N`` over
its batches ``b`` (``n_b`` covered pixels, ``N`` the global count), with its gradient; the
``(1 + P + 1)`` float64 vector ``[loss, ∂loss/∂θ, interrupt flag]`` is all-gathered and summed in
rank order (:meth:`DistContext.sum`), so every rank holds bit-identical totals whatever the
reduction algorithm. **Rank 0 drives**: it runs the optimiser (Adam, LBFGS: unchanged code) and
asks the other ranks for each evaluation (:class:`ShardedObjective` broadcasts ``θ``, tau and
the lookup); they serve (:meth:`ShardedObjective.serve`) until rank 0 says stop. Only rank 0's
decisions exist, so the ranks cannot diverge (no LBFGS line search that ends differently on
another CPU). Per evaluation on the wire: one broadcast of ``6 + P`` float64 and an all-gather of
``P + 2`` float64 per rank — tens of bytes.

**The optimistix solvers** (Levenberg–Marquardt, Gauss–Newton, BFGS) are refused with
``world_size > 1`` (:class:`DistributedSetupError`): their Jacobian is taken by ``torch.func``
transforms of the residual inside :mod:`ssao_torch.fit.bridge`, where no collective can run. The
path to them: rank 0 runs the solver; the bridge calls two plain callbacks, ``residual(x)`` and
``jacobian(x)``, which rank 0 serves exactly like :class:`ShardedObjective` (each rank computes
the rows of its covered pixels, gathered to rank 0: ``N·(P+1)`` floats per Jacobian).

**Checks before any work** (:func:`preflight`; each failure is a :class:`DistributedSetupError`
raised on every rank with the same one-line message — the CLI prints it on rank 0 and every rank
exits with status 2; nothing waits for a rank that is gone: the collectives have a timeout,
``SSAO_TORCH_DIST_TIMEOUT_S``, default 1800 s, and a first barrier ``SSAO_TORCH_PREFLIGHT_S``,
default 120 s):

* the config (minus ``reference.cache_dir``, which may be mounted elsewhere on another node), the
  package and torch versions and the command's options hash the same on every rank;
* ``world_size`` is at most the number of training views (``reference``: of all views);
* the cache folder is shared: rank 0 writes a token file there, every rank must read it back (a
  node-local folder would make every node re-trace every view — refused, with that explanation).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import secrets
import signal
import threading
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import torch

__all__ = ["DistContext", "DistributedSetupError", "SINGLE", "launched_by_torchrun", "init_distributed", "shard",
           "config_hash", "preflight", "ShardedObjective", "fill_reference_cache"]

log = logging.getLogger("ssao_torch.fit")

#: Environment variables torchrun sets for each worker.
_TORCHRUN_ENV = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


class DistributedSetupError(ValueError):
    """A distributed run refused before (or instead of) doing work: mismatched configs between
    ranks, more ranks than views, a cache folder that is not shared, a rank that failed to build
    its views. Raised on every rank with the same one-line message."""


def _env_seconds(name: str, default: float) -> float:
    raw = os.environ.get(name)
    if raw is None or raw == "":
        return default
    try:
        v = float(raw)
    except ValueError:
        raise ValueError(f"{name}: expected a number of seconds > 0, got {raw!r}") from None
    if not v > 0:
        raise ValueError(f"{name}: expected a number of seconds > 0, got {raw!r}")
    return v


@dataclass(frozen=True)
class DistContext:
    """Rank and world size of this process (``world_size == 1``: a plain single process, every
    collective is the identity). ``created``: this context initialised the process group (and
    :meth:`close` destroys it). ``backend``: ``"gloo"``/``"nccl"`` or ``None``."""

    rank: int = 0
    world_size: int = 1
    created: bool = False
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # ------------------------------------------------------------------ collectives
    def gather_objects(self, obj) -> list:
        """``obj`` of every rank (rank order), on every rank (picklable plain data only)."""
        if not self.enabled:
            return [obj]
        import torch.distributed as dist

        out = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def broadcast_object(self, obj, src: int = 0):
        """Rank ``src``'s ``obj`` on every rank."""
        if not self.enabled:
            return obj
        import torch.distributed as dist

        box = [obj if self.rank == src else None]
        dist.broadcast_object_list(box, src=src)
        return box[0]

    def broadcast(self, t: torch.Tensor, src: int = 0) -> torch.Tensor:
        """Rank ``src``'s tensor (same shape/dtype on every rank), in place; returns it."""
        if self.enabled:
            import torch.distributed as dist

            dist.broadcast(t, src=src)
        return t

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        """``Σ_rank t`` of a 1-D tensor, summed in rank order after an all-gather: every rank
        gets bit-identical values (an all-reduce may add in a different order per rank/chunk)."""
        if not self.enabled:
            return t
        import torch.distributed as dist

        parts = [torch.empty_like(t) for _ in range(self.world_size)]
        dist.all_gather(parts, t.contiguous())
        out = parts[0].clone()
        for p in parts[1:]:
            out += p
        return out

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            dist.barrier()

    def agree(self, error: str | None) -> None:
        """Collective: raise :class:`DistributedSetupError` on every rank if any rank passes an
        error message (the message names the lowest such rank); ``None`` = fine here."""
        errs = self.gather_objects(error)
        bad = [(r, e) for r, e in enumerate(errs) if e]
        if bad:
            r, e = bad[0]
            more = f" (and {len(bad) - 1} more rank(s))" if len(bad) > 1 else ""
            raise DistributedSetupError(e if not self.enabled else f"rank {r}: {e}{more}")

    def close(self) -> None:
        """Destroy the process group if this context created it."""
        if self.created and self.enabled:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


#: The single-process context.
SINGLE = DistContext()


def launched_by_torchrun() -> bool:
    """``True`` when the torchrun/``torch.distributed.run`` environment (``RANK``, ``WORLD_SIZE``,
    ``MASTER_ADDR``, ``MASTER_PORT``) is set."""
    return all(k in os.environ for k in _TORCHRUN_ENV)


def init_distributed(backend: str | None = None) -> DistContext:
    """The :class:`DistContext` of this process: the existing process group if one is
    initialised, a new one from torchrun's environment (``env://``; ``backend`` default ``nccl``
    with CUDA, else ``gloo``; timeout ``SSAO_TORCH_DIST_TIMEOUT_S``), else :data:`SINGLE`."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), False, dist.get_backend())
    if not launched_by_torchrun():
        return SINGLE
    world = int(os.environ["WORLD_SIZE"])
    if world <= 1:
        return SINGLE
    if not dist.is_available():
        raise RuntimeError("torch.distributed is not available in this torch build")
    backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
    timeout = timedelta(seconds=_env_seconds("SSAO_TORCH_DIST_TIMEOUT_S", 1800.0))
    dist.init_process_group(backend=backend, timeout=timeout)
    return DistContext(dist.get_rank(), dist.get_world_size(), True, backend)


def shard(n: int, world_size: int, rank: int) -> range:
    """The indices ``[0, n)`` rank ``rank`` of ``world_size`` owns: contiguous blocks whose sizes
    differ by at most one, the larger ones first (``shard(5, 2, 0) == range(0, 3)``).

    >>> [list(shard(5, 2, r)) for r in range(2)]
    [[0, 1, 2], [3, 4]]
    """
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"rank/world_size: expected 0 <= rank < world_size, got {rank}/{world_size}")
    sizes = _sizes(n, world_size)
    return range(sum(sizes[:rank]), sum(sizes[:rank + 1]))


def _sizes(n: int, world: int) -> list[int]:
    q, r = divmod(n, world)
    return [q + (1 if i < r else 0) for i in range(world)]


def config_hash(cfg, extra: dict | None = None) -> str:
    """SHA-256 (16 hex digits) of the config without ``reference.cache_dir`` (a shared folder may
    be mounted at another path per node), the package and torch versions and ``extra`` (the
    command's options)."""
    from .. import __version__

    d = cfg.to_dict()
    d.get("reference", {}).pop("cache_dir", None)
    blob = json.dumps({"config": d, "ssao_torch": __version__, "torch": torch.__version__, "extra": extra or {}},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def preflight(ctx: DistContext, cfg, *, n_views: int, what: str = "training views", need_cache: bool = False,
              extra: dict | None = None) -> None:
    """The collective checks of a distributed run (see the module docstring); a no-op in one
    process. Raises :class:`DistributedSetupError` on every rank."""
    if not ctx.enabled:
        return
    import torch.distributed as dist

    if ctx.backend == "gloo":  # every rank alive and here, or a named error within the timeout
        try:
            dist.monitored_barrier(timeout=timedelta(seconds=_env_seconds("SSAO_TORCH_PREFLIGHT_S", 120.0)))
        except RuntimeError as e:
            raise DistributedSetupError(f"rank {ctx.rank}: not every rank reached the start "
                                        f"({' '.join(str(e).split())[:200]})") from None
    h = config_hash(cfg, extra)
    hashes = ctx.gather_objects(h)
    if len(set(hashes)) > 1:
        groups = {}
        for r, x in enumerate(hashes):
            groups.setdefault(x, []).append(r)
        desc = "; ".join(f"ranks {v} hash {k}" for k, v in groups.items())
        raise DistributedSetupError(f"the ranks run different configs or versions ({desc}); launch every rank "
                                    f"with the same --config file contents, options and ssao_torch/torch versions")
    if ctx.world_size > n_views:
        raise DistributedSetupError(f"--nproc_per_node x --nnodes = {ctx.world_size} ranks but the config has only "
                                    f"{n_views} {what}: every rank needs at least one; use at most {n_views} ranks")
    cache = cfg.reference.cache_dir
    if not cache:
        if need_cache:
            raise DistributedSetupError("reference.cache_dir is '': filling the reference cache needs a cache folder "
                                        "(a path every rank can write)")
        return
    check_shared_cache(ctx, Path(cache))


def check_shared_cache(ctx: DistContext, cache: Path) -> None:
    """Collective: rank 0 writes a token file into ``cache``; every rank must read it back.
    Raises :class:`DistributedSetupError` naming the ranks that cannot see it."""
    token, err = None, None
    path = None
    if ctx.is_main:
        token = secrets.token_hex(16)
        path = cache / f".ssao_torch_shared_{token}"
        try:
            cache.mkdir(parents=True, exist_ok=True)
            from .._io import atomic_write_text

            atomic_write_text(path, token)
        except OSError as e:
            err = f"reference.cache_dir {str(cache)!r} is not writable ({type(e).__name__}: {e})"
    err = ctx.broadcast_object(err)
    if err:
        raise DistributedSetupError(f"rank 0: {err}")
    token = ctx.broadcast_object(token)
    mine = cache / f".ssao_torch_shared_{token}"
    try:
        ok = mine.read_text(encoding="utf-8") == token
    except OSError:
        ok = False
    seen = ctx.gather_objects(ok)
    if ctx.is_main:
        try:
            path.unlink()
        except OSError:
            pass
    missing = [r for r, s in enumerate(seen) if not s]
    if missing:
        raise DistributedSetupError(
            f"reference.cache_dir {str(cache)!r} is not shared between the ranks: ranks {missing} cannot see the "
            f"token file rank 0 wrote there (a node-local folder?); put the cache on a filesystem every node mounts "
            f"(NFS, Lustre, ...) — each node may mount it at another path — or fill it first with "
            f"`torchrun ... -m ssao_torch.cli reference` on one node and copy it")


# ------------------------------------------------------------------------------ the sharded objective
_OP_STOP, _OP_LOSS, _OP_CALL = 0.0, 1.0, 2.0
_CMD = 6  # a command's header: op, tau, lookup, grad, dtype, draw (-1: none); then theta
_LOOKUPS = ("nearest", "bilinear")
_DTYPES = (torch.float32, torch.float64)


class _Flag:
    """A SIGINT flag for serving ranks (main thread, default handler only): a Ctrl-C sets it
    (sent to rank 0 with the next evaluation; rank 0 then stops the run for every rank). Further
    ones are only logged: raising would leave this rank at another collective than rank 0."""

    def __init__(self):
        self.pending = False
        self._old = None

    def __enter__(self):
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            def on(signum, frame):
                if self.pending:
                    log.warning("rank %s: interrupt pending, rank 0 is finishing the run", os.environ.get("RANK"))
                self.pending = True

            self._old = signal.signal(signal.SIGINT, on)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


class ShardedObjective:
    """The fit loss over the views of every rank, driven by rank 0.

    ``source``: this rank's views (:class:`~ssao_torch.fit.dataset.InMemoryViews` or
    :class:`~ssao_torch.fit.dataset.StreamedViews`); ``n_total``: the covered pixels of all
    ranks (computed here collectively when ``None``).

    :meth:`__call__` (rank 0, or any code in one process) returns the 0-d loss — the mean over
    all covered pixels of all views — and with ``grad=True`` adds ``∂loss/∂θ`` into
    ``theta.grad``; in one process with one batch it is exactly :func:`~ssao_torch.fit.model.objective`
    (the weight ``n_b/N`` is 1). ``interrupted`` is set when a serving rank received a Ctrl-C.
    :meth:`serve` (ranks > 0) answers rank 0's evaluations until :meth:`stop`. :meth:`call`
    runs a registered function on every rank's views and gathers the results (evaluation metrics).
    """

    def __init__(self, cfg, space, source, ctx: DistContext = SINGLE, *, n_total: int | None = None,
                 calls: dict | None = None):
        self.cfg, self.space, self.source, self.ctx = cfg, space, source, ctx
        n_local = int(source.n_covered)
        self.n_local = n_local
        if n_total is None:
            n_total = int(ctx.sum(torch.tensor([float(n_local)], dtype=torch.float64))[0]) if ctx.enabled else n_local
        self.n_total = int(n_total)
        self._fixed: dict = {}
        self.calls = dict(calls or {})
        self.interrupted = False
        self.n_evals = 0
        self.flag = _Flag() if ctx.enabled and not ctx.is_main else None

    def _fixed_for(self, dtype, device):
        from .model import fixed_settings

        k = (dtype, str(device))
        if k not in self._fixed:
            self._fixed[k] = fixed_settings(self.cfg, dtype=dtype, device=device)
        return self._fixed[k]

    def _bands(self, vs, draw: int | None):
        """``(bands, n_bands)``: the row bands of step ``draw`` (``[fit] pixel_fraction`` < 1,
        :mod:`ssao_torch.fit.bands`; the same on every rank and batch) and how many the image has;
        or ``None``: whole images."""
        f = self.cfg.fit.pixel_fraction
        if draw is None or f >= 1.0:
            return None
        from .bands import band_windows, draw_bands

        allb = band_windows(vs.reference.shape[2], self.cfg.ssao.blur)
        return [allb[i] for i in draw_bands(len(allb), f, self.cfg.seed, draw)], len(allb)

    def local(self, theta: torch.Tensor, *, tau: float, lookup: str | None, grad: bool,
              draw: int | None = None) -> torch.Tensor:
        """This rank's share ``Σ_b objective_b · n_b / N`` (0-d, ``theta``'s dtype; detached). With
        ``draw`` (a step number) and ``[fit] pixel_fraction`` < 1 each batch's objective is over the
        ``k`` of ``n`` row bands of that draw (:mod:`ssao_torch.fit.bands`), the Horvitz–Thompson
        form ``Σ_{covered band pixels} ℓ · n / (k · N)``: every band is drawn with probability
        ``k / n``, so its expectation over draws is the whole-image loss (and gradient) exactly,
        whatever the batching or the number of ranks; a batch with no covered pixel in them adds 0."""
        from .model import band_rows_of, objective

        total = None
        for vs in self.source.batches(theta.dtype):
            n = vs.n_covered
            if n == 0:
                continue
            drawn = self._bands(vs, draw)
            bands = None if drawn is None else drawn[0]
            if bands is not None:
                n = int(band_rows_of(vs.mask, bands).sum())       # the batch's covered band pixels
                if n == 0:
                    continue
                n = n * drawn[1] / len(bands)                      # ÷ the inclusion probability k / n_bands
            fixed = self._fixed_for(theta.dtype, vs.reference.device)
            loss = objective(theta, self.space, vs, self.cfg, tau=tau, lookup=lookup, fixed=fixed, bands=bands)
            if n != self.n_total:
                loss = loss * (n / self.n_total)
            if grad:
                loss.backward()
            loss = loss.detach()
            total = loss if total is None else total + loss
            del vs
        if total is None:
            total = torch.zeros((), dtype=theta.dtype, device=theta.device)
            if grad and theta.grad is None:  # nothing covered in this draw: a zero gradient, as a rank would sum
                theta.grad = torch.zeros_like(theta)
        return total

    def __call__(self, theta: torch.Tensor, *, tau: float, lookup: str | None = None, grad: bool = False,
                 draw: int | None = None) -> torch.Tensor:
        lookup = lookup or self.cfg.fit.lookup
        self.n_evals += 1
        if not self.ctx.enabled:
            return self.local(theta, tau=tau, lookup=lookup, grad=grad, draw=draw)
        if not self.ctx.is_main:
            raise RuntimeError("ShardedObjective: only rank 0 drives the evaluations; the other ranks serve()")
        P = theta.shape[0]
        cmd = torch.zeros(_CMD + P, dtype=torch.float64)
        cmd[0], cmd[1], cmd[2] = _OP_LOSS, float(tau), float(_LOOKUPS.index(lookup))
        cmd[3], cmd[4] = float(grad), float(_DTYPES.index(theta.dtype))
        cmd[5] = -1.0 if draw is None else float(draw)
        cmd[_CMD:] = theta.detach().double().cpu()
        self.ctx.broadcast(cmd)
        return self._answer(theta, tau, lookup, grad, draw)

    def _answer(self, theta, tau, lookup, grad, draw=None) -> torch.Tensor:
        P = theta.shape[0]
        loss = self.local(theta, tau=tau, lookup=lookup, grad=grad, draw=draw)
        vec = torch.zeros(P + 2, dtype=torch.float64)
        vec[0] = loss.double()
        if grad and theta.grad is not None:
            vec[1:1 + P] = theta.grad.detach().double().cpu()
        vec[P + 1] = float(self.flag.pending) if self.flag is not None else 0.0
        tot = self.ctx.sum(vec)
        if tot[P + 1] > 0:
            self.interrupted = True
        if grad:
            g = tot[1:1 + P].to(dtype=theta.dtype, device=theta.device)
            if theta.grad is None:
                theta.grad = g
            else:
                theta.grad.copy_(g)
        return tot[0].to(dtype=theta.dtype, device=theta.device)

    def call(self, name: str, *args):
        """Run ``calls[name](source, *args)`` on every rank's views; the results in rank order (rank 0)."""
        fn = self.calls[name]
        if not self.ctx.enabled:
            return [fn(self.source, *args)]
        if not self.ctx.is_main:
            raise RuntimeError("ShardedObjective.call: only rank 0 drives")
        cmd = torch.zeros(_CMD + self.space.size, dtype=torch.float64)
        cmd[0] = _OP_CALL
        self.ctx.broadcast(cmd)
        self.ctx.broadcast_object((name, args))
        return self.ctx.gather_objects(fn(self.source, *args))

    def stop(self) -> None:
        """Rank 0: release the serving ranks (idempotent)."""
        if self.ctx.enabled and self.ctx.is_main and not getattr(self, "_stopped", False):
            self._stopped = True
            cmd = torch.zeros(_CMD + self.space.size, dtype=torch.float64)
            cmd[0] = _OP_STOP
            self.ctx.broadcast(cmd)

    def serve(self) -> None:
        """Ranks > 0: answer rank 0's evaluations until it stops."""
        if not self.ctx.enabled or self.ctx.is_main:
            return
        P = self.space.size
        with self.flag:
            while True:
                cmd = torch.zeros(_CMD + P, dtype=torch.float64)
                self.ctx.broadcast(cmd)
                op = float(cmd[0])
                if op == _OP_STOP:
                    return
                if op == _OP_CALL:
                    name, args = self.ctx.broadcast_object(None)
                    self.ctx.gather_objects(self.calls[name](self.source, *args))
                    continue
                tau, lookup = float(cmd[1]), _LOOKUPS[int(cmd[2])]
                grad, dtype = bool(cmd[3]), _DTYPES[int(cmd[4])]
                draw = None if float(cmd[5]) < 0 else int(cmd[5])
                theta = cmd[_CMD:].to(dtype).clone().requires_grad_(grad)
                self.n_evals += 1
                self._answer(theta, tau, lookup, grad, draw)


# ------------------------------------------------------------------------------ reference fill
def fill_reference_cache(cfg, ctx: DistContext = SINGLE, *, device=None, progress: bool = True) -> dict:
    """Build the G-buffer and reference cache entries of every view of ``cfg`` (train and test),
    this rank's shard only (:func:`shard` over all views in plan order); a no-op for entries that
    are already there. Holds one view at a time.

    Returns:
        ``{"views": n, "views_per_rank": [[ids], ...], "traced": this rank's misses,
        "wall_s": ...}`` (the same on every rank except ``traced``/``wall_s``).

    Raises:
        DistributedSetupError: :func:`preflight` failed, or a rank failed to build a view (every
            rank raises, with that rank's message).
    """
    import time

    from .dataset import build_views, plan_views

    if not cfg.reference.cache_dir:
        raise ValueError("reference.cache_dir: filling the reference cache needs a cache folder, got ''")
    err, plan = None, None
    try:
        plan = plan_views(cfg, device=device)
    except (ValueError, OSError) as e:
        err = " ".join(str(e).split())
    ctx.agree(err)
    refs = list(plan.train) + list(plan.test)
    preflight(ctx, cfg, n_views=len(refs), what="views", need_cache=True, extra={"command": "reference"})
    per_rank = [[refs[i].id for i in shard(len(refs), ctx.world_size, r)] for r in range(ctx.world_size)]
    mine = [refs[i] for i in shard(len(refs), ctx.world_size, ctx.rank)]
    t0 = time.perf_counter()
    from tqdm.auto import tqdm

    bar = tqdm(total=len(mine), disable=not (progress and ctx.is_main), desc="reference cache", leave=False)
    err = None
    try:
        build_views(mine, cfg, device=device, scenes=plan.scenes, keep=False, on_view=lambda i, r: bar.update(1))
    except (ValueError, OSError, RuntimeError) as e:
        err = f"building views: {' '.join(str(e).split())}"
    finally:
        bar.close()
    ctx.agree(err)
    wall = time.perf_counter() - t0
    log.info("reference cache %s: %d views on %d rank(s) (%.1f s on rank %d)", cfg.reference.cache_dir, len(refs),
             ctx.world_size, wall, ctx.rank)
    return {"views": len(refs), "views_per_rank": per_rank, "wall_s": wall}
