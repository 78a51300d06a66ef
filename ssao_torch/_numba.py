"""Numba, the one place the package's fused CPU kernels get their compiler (private).

Some CPU hot spots (the rasterizer's visibility pass, the SSAO chunk's backward) are loops that
eager PyTorch can only write as many whole-array passes. They are compiled with Numba instead:
one pass over the data, no temporaries. Every such kernel has a torch path beside it with the
same signature (the reference it is tested against, and what runs on CUDA, under
``torch.compile``/``torch.func``, or where Numba is unavailable).

* :func:`enabled` — whether the Numba kernels are used: Numba imports, and the environment
  variable ``SSAO_TORCH_NUMBA`` is not ``0`` (read on each call, so a test or a benchmark can
  switch between the two paths in one process).
* :func:`njit` — ``numba.njit`` with this package's settings: ``cache=True`` (compiled once per
  machine into Numba's cache, ``NUMBA_CACHE_DIR`` if set; where no cache folder is writable, the
  kernels compile once per process instead), no ``fastmath`` (IEEE semantics, so a kernel can
  reproduce the torch path's float arithmetic), ``nogil``.
* :func:`in_compiled_region` — inside ``torch.compile`` (tracing, or a compiled function's eager
  frames) the torch paths run.
* :func:`plain_cpu` — whether a kernel may take these tensors at all (enabled, not in a compiled
  region or a ``torch.func`` transform, plain CPU tensors with data); each kernel adds its own
  dtype / shape rules.
* :func:`as_array` — a CPU tensor's data as the NumPy array a kernel takes.
"""
from __future__ import annotations

import functools
import os

__all__ = ["as_array", "enabled", "in_compiled_region", "njit", "plain_cpu"]


@functools.cache
def _numba():
    try:
        import numba
    except Exception:  # noqa: BLE001 - any import failure means "not available"
        return None
    return numba


def switched_on() -> bool:
    """True if ``SSAO_TORCH_NUMBA`` is not ``"0"`` (no import: ``torch.compile`` can trace it)."""
    return os.environ.get("SSAO_TORCH_NUMBA", "1") != "0"


def enabled() -> bool:
    """True if Numba imports and ``SSAO_TORCH_NUMBA`` is not ``"0"``."""
    return switched_on() and _numba() is not None


def in_compiled_region() -> bool:
    """True while ``torch.compile`` traces, and in the frames a compiled function runs eagerly
    (after a graph break, dynamo's frame hook is still installed and would try to convert Numba's
    own dispatcher frames): the Numba kernels are not called there."""
    import torch

    if torch.compiler.is_compiling():
        return True
    get = getattr(getattr(torch._C, "_dynamo", None), "eval_frame", None)
    get = getattr(get, "get_eval_frame_callback", None)
    return get is not None and get() is not None


def njit(*args, parallel: bool = False, **kwargs):
    """``numba.njit(cache=True, nogil=True, parallel=parallel)``; a decorator. Without Numba the
    decorated function is returned unchanged (it is never called then: callers check
    :func:`enabled` first)."""
    nb = _numba()

    def wrap(fn):
        if nb is None:
            return fn
        try:
            return nb.njit(cache=True, nogil=True, parallel=parallel, **kwargs)(fn)
        except RuntimeError as exc:  # no writable cache location: compile per process instead
            if "cannot cache" not in str(exc):
                raise
            return nb.njit(cache=False, nogil=True, parallel=parallel, **kwargs)(fn)

    if args and callable(args[0]):
        return wrap(args[0])
    return wrap


def plain_cpu(*tensors, in_transforms: bool = False) -> bool:
    """True if a Numba kernel may read these tensors (``None`` entries skipped): :func:`enabled`,
    not :func:`in_compiled_region`, outside ``torch.func`` transforms (``in_transforms``: also
    inside them — for a custom Function's forward, which functorch calls with unwrapped tensors),
    and every tensor a plain CPU ``torch.Tensor`` / ``Parameter`` (no subclass: fake / functional
    tensors of a trace have no data) without a functorch wrapper (batched or dual tensors) and not
    legacy-batched (the incoming gradients of ``jacobian(..., vectorize=True)``)."""
    import torch

    if in_compiled_region() or not enabled():
        return False
    if not in_transforms and torch._C._functorch.peek_interpreter_stack() is not None:
        return False
    for t in tensors:
        if t is None:
            continue
        if type(t) is not torch.Tensor and type(t) is not torch.nn.Parameter:
            return False
        if t.device.type != "cpu" or torch._C._functorch.is_functorch_wrapped_tensor(t):
            return False
        if torch._C._functorch.is_legacy_batchedtensor(t):  # a batched backward's gradients (vectorize=True)
            return False
    return True


def as_array(t):
    """A NumPy view of a CPU tensor's data (``t`` detached, made contiguous if it is not), for a
    kernel's arguments. Through DLPack, not ``Tensor.numpy``: no value read of the tensor API, so
    the host-sync counters of the tests see none."""
    import numpy as np

    return np.from_dlpack(t.detach().contiguous())
