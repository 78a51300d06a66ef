"""Input validation shared by every public function: typed errors naming the argument.

The messages always say which argument, what it got and what was expected, e.g.
``ValueError: position: expected shape (B, 3, H, W), got (2, 4, 8, 8)``.
"""
from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence

import torch

__all__ = [
    "check_tensor",
    "check_shape",
    "check_same_device_dtype",
    "check_choice",
    "check_positive",
    "check_finite",
    "as_batch_param",
    "check_proj",
    "check_perspective",
    "perspective_rows",
    "PERSPECTIVE_LAST_ROW",
    "check_finite_many",
    "compute_dtype",
    "HALF_DTYPES",
    "check_mask",
    "check_int",
    "memory_limit",
    "check_alloc",
    "check_alloc_traced",
    "check_bool",
    "MEMORY_LIMIT_ENV",
    "eager_when_compiled",
    "constant_result",
    "value_checks_traced",
    "traced_error_path",
]


# ------------------------------------------------------------------ dynamo markers, lazily
# ``torch.compiler.disable`` / ``torch._dynamo.assume_constant_result`` used as decorators import
# torch._dynamo when ssao_torch is imported (about 45 % of ``import ssao_torch``); these two do the
# same without importing it until something is actually compiled.
_DISABLED: dict = {}


def eager_when_compiled(fn):
    """Decorator: ``fn`` runs eagerly, never traced, when called from code that ``torch.compile``
    compiles (``torch.compiler.disable`` applied at the first compiled call; an ordinary call is a
    plain call). Cost against a plain ``@torch.compiler.disable``: one more graph break, and one
    recompile of the caller at its second call (the cache entry added at the first fails a guard);
    the steady state is the same graph."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if torch.compiler.is_compiling():  # dynamo is imported by now
            run = _DISABLED.get(fn)
            if run is None:
                run = _DISABLED[fn] = torch.compiler.disable(fn)
            return run(*args, **kwargs)
        return fn(*args, **kwargs)

    return wrapper


def constant_result(fn):
    """Decorator: ``torch._dynamo.assume_constant_result`` (its result is a trace-time constant)
    without importing dynamo: that decorator only sets this attribute (torch 2.13)."""
    fn._dynamo_marked_constant = True
    return fn


def check_tensor(x, name: str) -> torch.Tensor:
    """Raise ``TypeError`` unless ``x`` is a ``torch.Tensor``."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x


def check_shape(x, name: str, spec: Sequence[int | str | None], *, floating: bool | None = None) -> dict[str, int]:
    """Check ``x.shape`` against ``spec``; return the sizes bound to named dimensions.

    ``spec`` entries are ints (exact), strings (a named size that must agree wherever the same name
    appears, e.g. ``("B", 3, "H", "W")``) or ``None`` (any). ``floating=True`` also requires a
    floating dtype; ``False`` requires a non-floating one.
    """
    check_tensor(x, name)

    def want() -> str:  # formatted only for a message (sizes may be symbolic while tracing)
        return "(" + ", ".join("*" if s is None else str(s) for s in spec) + ")"

    if x.dim() != len(spec):
        raise ValueError(f"{name}: expected shape {want()}, got {tuple(x.shape)}")
    bound: dict[str, int] = {}
    for size, s in zip(x.shape, spec):
        if s is None:
            continue
        if isinstance(s, (int, torch.SymInt)):
            if size != s:
                raise ValueError(f"{name}: expected shape {want()}, got {tuple(x.shape)}")
        else:
            if s in bound and bound[s] != size:
                raise ValueError(f"{name}: expected shape {want()} with consistent {s}, got {tuple(x.shape)}")
            bound[s] = size
    if floating is True and not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    if floating is False and x.is_floating_point():
        raise TypeError(f"{name}: expected an integer or bool tensor, got dtype {x.dtype}")
    return bound


def check_same_device_dtype(ref: torch.Tensor, ref_name: str, **others: torch.Tensor | None) -> None:
    """Raise ``ValueError``/``TypeError`` if any of ``others`` differs from ``ref`` in device or float dtype."""
    for name, t in others.items():
        if t is None:
            continue
        if t.device != ref.device:
            raise ValueError(f"{name}: expected device {ref.device} (as {ref_name}), got {t.device}")
        if t.is_floating_point() and t.dtype != ref.dtype:
            raise TypeError(f"{name}: expected dtype {ref.dtype} (as {ref_name}), got {t.dtype}")


def check_choice(value, name: str, choices: Sequence[str]) -> str:
    """Raise ``ValueError`` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")
    return value


def check_positive(value, name: str, *, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` if a float/tensor ``value`` is negative (or zero, unless allowed) or non-finite."""
    if isinstance(value, torch.Tensor):
        t = value.detach()
    else:
        try:
            t = torch.as_tensor(float(value))
        except (TypeError, ValueError, OverflowError):
            raise TypeError(f"{name}: expected a float or a tensor, got {type(value).__name__} {value!r:.40}") from None
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite values, got {t.tolist() if t.numel() < 8 else 'non-finite entries'}")
    bad = (t < 0) if allow_zero else (t <= 0)
    if bool(bad.any()):
        rel = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected {rel}, got {t.tolist() if t.numel() < 8 else t.min().item()}")


def check_finite(x: torch.Tensor, name: str, where: torch.Tensor | None = None) -> None:
    """Raise ``ValueError`` if ``x`` has NaN/inf (restricted to ``where`` if given, broadcastable)."""
    bad = ~torch.isfinite(x.detach())
    if where is not None:
        bad = bad & where
    if bool(bad.any()):
        raise ValueError(f"{name}: expected finite values, got {int(bad.sum())} non-finite entries")


def as_batch_param(value, name: str, batch: int, *, like: torch.Tensor) -> torch.Tensor:
    """A float, 0-d tensor or ``(B,)`` tensor → ``(B,)`` tensor on ``like``'s device/dtype (grad kept)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, torch.Tensor)):
        raise TypeError(f"{name}: expected a float or a tensor of shape () or ({batch},), got {type(value).__name__}")
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device) if not isinstance(value, torch.Tensor) else value
    if t.device != like.device:
        raise ValueError(f"{name}: expected device {like.device}, got {t.device}")
    if t.dim() == 0:
        t = t.to(like.dtype).expand(batch)
    elif t.shape == (batch,):
        t = t.to(like.dtype)
    else:
        raise ValueError(f"{name}: expected shape () or ({batch},), got {tuple(t.shape)}")
    return t


def check_finite_many(tensors: dict, where: torch.Tensor | None = None) -> None:
    """:func:`check_finite` of several tensors with **one** host sync (``None`` entries skipped).

    ``where`` (broadcastable against each tensor) restricts the test, e.g. to the covered pixels.
    The error names the first offending tensor, as :func:`check_finite` would.
    """
    items = [(n, t) for n, t in tensors.items() if t is not None]
    if not items:
        return
    flags = []
    for _, t in items:
        bad = ~torch.isfinite(t.detach())
        flags.append((bad & where).any() if where is not None else bad.any())
    if not bool(torch.stack(flags).any()):
        return
    for name, t in items:
        check_finite(t, name, where)


#: The last row of an OpenGL perspective matrix: clip ``w = −z_view``. The rasterizer's depth test
#: keys on ``1/w``, SSAO divides by ``w``, and ``near``/``far`` are read from the third row.
PERSPECTIVE_LAST_ROW = (0.0, 0.0, -1.0, 0.0)

#: half dtypes: the image stages compute them in float32 (see :func:`compute_dtype`).
HALF_DTYPES = (torch.float16, torch.bfloat16)


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the image stages (SSAO, shading, bilateral/temporal blur) compute in: float32 for
    ``float16``/``bfloat16`` inputs (their range and precision break the relaxed steps' and the
    light sums' gradients), the input dtype otherwise. Results are returned in the input dtype."""
    return torch.float32 if dtype in HALF_DTYPES else dtype


def perspective_rows(proj: torch.Tensor) -> torch.Tensor:
    """``(B,)`` bool: which of the ``(B, 4, 4)`` matrices has the perspective last row
    :data:`PERSPECTIVE_LAST_ROW` exactly (no host sync). The one definition of "perspective"."""
    last = torch.tensor(PERSPECTIVE_LAST_ROW, dtype=proj.dtype, device=proj.device)
    return (proj.detach()[:, 3] == last).all(dim=1)


def _proj_status(proj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per matrix of a ``(B, 4, 4)`` float tensor: finite, perspective, non-singular, and the
    relative determinant (no host sync).

    With the last row ``(0, 0, −1, 0)``, ``det(P)`` equals the determinant of the 3×3 block of
    rows 0–2 and columns 0, 1, 3; it is compared with its Hadamard bound (the product of that
    block's row norms, computed in float64): a ratio at or below the epsilon of the compute dtype
    (float32 for half matrices) counts as singular, e.g. a zero focal length, or ``P[2, 3] = 0``
    (``near = 0``); so is a singular 2×2 block ``P[:2, :2]`` (an image axis that ignores x and y).
    A gluPerspective (or off-centre frustum) matrix has both ratios 1: its blocks are diagonal."""
    P = proj.detach()
    eps = torch.finfo(compute_dtype(P.dtype)).eps
    finite = torch.isfinite(P).flatten(1).all(dim=1)
    persp = perspective_rows(P)
    M = P[:, :3][:, :, (0, 1, 3)]  # a 3×3 per view: float64 (where the device has it) keeps large entries finite
    M = M.double() if M.device.type != "mps" else M.float()
    a, b, c = M[:, 0].unbind(1)
    d, e, f = M[:, 1].unbind(1)
    g, h, i = M[:, 2].unbind(1)
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    bound = M.norm(dim=2).prod(dim=1)
    rel = det.abs() / torch.where(bound > 0, bound, torch.ones_like(bound))
    # the image axes must see x and y: the 2×2 block P[:2, :2] non-singular as well (every real
    # camera's is diagonal; position_from_depth solves with it)
    det2 = a * e - b * d
    bound2 = M[:, :2, :2].norm(dim=2).prod(dim=1)
    rel2 = det2.abs() / torch.where(bound2 > 0, bound2, torch.ones_like(bound2))
    nonsing = (bound > 0) & (rel > eps) & (bound2 > 0) & (rel2 > eps)
    return finite, persp, nonsing, torch.minimum(rel, rel2)


def check_perspective(proj: torch.Tensor, name: str = "proj") -> None:
    """Raise ``ValueError`` unless every matrix of the ``(B, 4, 4)`` float tensor ``proj`` is a
    finite, non-singular OpenGL perspective projection (last row exactly ``(0, 0, −1, 0)``).

    One host sync on success. This is the rule of the rasterizer, :attr:`Camera.near_far`,
    :func:`~ssao_torch.ssao.ssao`, :func:`~ssao_torch.ssao.position_from_depth` and the reference:
    an all-zero, identity or orthographic matrix is refused.
    """
    finite, persp, nonsing, rel = _proj_status(proj)
    if bool((finite & persp & nonsing).all()):
        return
    if not bool(finite.all()):
        bad = int((~torch.isfinite(proj.detach())).sum())
        raise ValueError(f"{name}: expected finite values, got {bad} non-finite entries")
    if not bool(persp.all()):
        rows = proj.detach()[:, 3]
        got = rows[~persp][:4].tolist()
        raise ValueError(f"{name}: expected OpenGL perspective matrices (last row (0, 0, -1, 0)); an "
                         f"orthographic or other matrix is not supported, got last row(s) {got}")
    k = int((~nonsing).nonzero()[0, 0])
    raise ValueError(f"{name}: expected a non-singular perspective matrix, got a singular one (matrix {k}: "
                     f"|det| / Hadamard bound = {float(rel[k]):.3g}; e.g. a zero focal length or near = 0)")


def check_proj(proj, batch: int, like: torch.Tensor, name: str = "proj", *, perspective: bool = False) -> torch.Tensor:
    """A ``(4, 4)``, ``(1, 4, 4)`` or ``(B, 4, 4)`` finite float matrix on ``like``'s device and
    dtype → ``(B, 4, 4)`` (expanded, not copied).

    ``perspective=True`` also requires a non-singular OpenGL perspective (:func:`check_perspective`);
    either way the value checks cost one host sync."""
    if not isinstance(proj, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor of shape (4, 4) or ({batch}, 4, 4), got {type(proj).__name__}")
    if proj.dim() == 2:
        check_shape(proj, name, (4, 4), floating=True)
        proj = proj[None]
    elif proj.dim() == 3 and proj.shape[0] in (1, batch) and proj.shape[1:] == (4, 4):
        check_shape(proj, name, (None, 4, 4), floating=True)
    else:
        raise ValueError(f"{name}: expected shape (4, 4), (1, 4, 4) or ({batch}, 4, 4), got {tuple(proj.shape)}")
    check_same_device_dtype(like, "the image tensors", **{name: proj})
    if perspective:
        check_perspective(proj, name)
    else:
        check_finite(proj, name)
    return proj.expand(batch, 4, 4)


def check_mask(mask, shape: tuple[int, int, int], like: torch.Tensor, name: str = "mask") -> torch.Tensor:
    """A bool ``(B, 1, H, W)`` tensor on ``like``'s device (``shape`` = ``(B, H, W)``)."""
    B, H, W = shape
    check_shape(mask, name, (B, 1, H, W))
    if mask.dtype != torch.bool:
        raise TypeError(f"{name}: expected a bool tensor, got dtype {mask.dtype}")
    if mask.device != like.device:
        raise ValueError(f"{name}: expected device {like.device}, got {mask.device}")
    return mask


def check_int(value, name: str, *, minimum: int | None = None, below: int | None = None) -> int:
    """An ``int`` (numpy integers accepted, ``bool`` refused) with ``minimum <= value < below``."""
    import numbers

    rng = f" >= {minimum}" if minimum is not None else ""
    rng += f" and < {below}" if below is not None else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name}: expected an int{rng}, got {type(value).__name__}")
    if (minimum is not None and value < minimum) or (below is not None and value >= below):
        raise ValueError(f"{name}: expected an int{rng}, got {value}")
    return int(value)


#: Environment variable that overrides :func:`memory_limit` (bytes; suffixes K, M, G, T accepted).
MEMORY_LIMIT_ENV = "SSAO_TORCH_MAX_BYTES"


def _parse_bytes(text: str) -> int:
    s = text.strip().upper().removesuffix("B")
    mult = {"K": 2 ** 10, "M": 2 ** 20, "G": 2 ** 30, "T": 2 ** 40}
    f = mult.get(s[-1:], 1)
    try:
        v = float(s[:-1] if s[-1:] in mult else s) * f
    except ValueError:
        v = float("nan")
    if not (v > 0 and v < float("inf")):
        raise ValueError(f"{MEMORY_LIMIT_ENV}: expected a positive byte count such as 8G or 500000000, got {text!r}")
    return int(v)


@eager_when_compiled  # reads the environment and the OS: evaluated eagerly, not traced by dynamo
def memory_limit(device=None) -> int:
    """The largest allocation (bytes) an entry point may estimate before refusing.

    ``$SSAO_TORCH_MAX_BYTES`` if set (e.g. ``64G``); otherwise 75 % of the physical memory of the
    machine (CPU) or of the CUDA device ``device``.
    """
    env = os.environ.get(MEMORY_LIMIT_ENV)
    if env:
        return _parse_bytes(env)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if dev.type == "cuda" and torch.cuda.is_available():
        total = torch.cuda.get_device_properties(dev).total_memory
    else:
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            total = 16 * 2 ** 30
    return int(0.75 * total)


def check_alloc(nbytes: float, what: str, *, device=None) -> None:
    """Raise ``ValueError`` if an estimated allocation of ``nbytes`` exceeds :func:`memory_limit`.

    ``what`` names the arguments that set the size, e.g. ``"width × height (20000 × 20000)"``; the
    message gives the estimate, the limit and how to raise it.
    """
    limit = memory_limit(device)
    if not nbytes <= limit:
        raise ValueError(f"{what}: would need about {nbytes / 2 ** 30:.3g} GiB, more than the limit of "
                         f"{limit / 2 ** 30:.3g} GiB (set {MEMORY_LIMIT_ENV} to raise it)")


def check_bool(value, name: str) -> bool:
    """A Python ``bool`` switch (e.g. ``validate``); a tensor or any other type is a ``TypeError``."""
    if not isinstance(value, bool):
        raise TypeError(f"{name}: expected a bool, got {type(value).__name__}")
    return value


@constant_result
def _memory_limit_traced(device: str) -> int:
    """:func:`memory_limit`, a trace-time constant under ``torch.compile``."""
    return memory_limit(torch.device(device))


def check_alloc_traced(nbytes, what: str, device: str) -> bool:
    """:func:`check_alloc` under ``torch.compile`` (``fullgraph``-safe). ``nbytes`` may be symbolic
    (a dynamic-shape trace): the check is then a runtime assertion of the compiled graph. ``what``
    must not be formatted from sizes (they may be symbolic); the message gives the limit. The
    limit is read once, while tracing."""
    limit = _memory_limit_traced(device)
    msg = (f"{what}: the estimated allocation is more than the limit of {limit / 2 ** 30:.3g} GiB "
           f"(set {MEMORY_LIMIT_ENV} to raise it)")
    torch._check_value(nbytes <= limit, lambda: msg)
    return True


# ------------------------------------------------------------------ value checks inside a compiled graph
#: name → the error path of an entry point's folded value checks, run by :func:`value_checks_traced`
#: (registered with :func:`traced_error_path`): ``fn(tensors)`` raises the entry point's first
#: ``ValueError`` / ``TypeError`` for those tensors (the same as its eager checks).
_TRACED_ERROR_PATHS: dict[str, Callable] = {}


def traced_error_path(name: str):
    """Decorator: register ``fn(tensors: list[Tensor | None])`` as the error path ``name`` of
    :func:`value_checks_traced`."""

    def register(fn):
        _TRACED_ERROR_PATHS[name] = fn
        return fn

    return register


@torch.library.custom_op("ssao_torch::value_checks", mutates_args=())
def _value_checks_op(bad: torch.Tensor, tensors: list[torch.Tensor | None], error_path: str,
                     dtype: torch.dtype) -> torch.Tensor:
    """The one host read of an entry point's folded value checks, as one op of a compiled graph:
    ``bad`` (0-d bool, computed on the device) is read; when set, the registered error path raises
    the named error. Returns a 0-d one of ``dtype`` (the caller multiplies its outputs by it, which
    orders the read before they are returned; registered as side-effectful below, so the compiler
    never drops it)."""
    if bool(bad):                    # the one host read of a valid call
        _TRACED_ERROR_PATHS[error_path](list(tensors))
    return torch.ones((), dtype=dtype, device=bad.device)


@_value_checks_op.register_fake
def _(bad, tensors, error_path, dtype):
    return torch.empty((), dtype=dtype, device=bad.device)


# a side effect for the compiler (it may raise): never removed as dead code, also where the caller
# discards the result (e.g. only its shape is used)
torch.fx.node.has_side_effect(torch.ops.ssao_torch.value_checks.default)


def value_checks_traced(bad: torch.Tensor, tensors: Sequence[torch.Tensor | None], error_path: str, *,
                        dtype: torch.dtype) -> torch.Tensor:
    """Folded value checks under ``torch.compile`` without a graph break (``fullgraph``-safe):
    ``bad`` is a 0-d bool tensor (any rule violated, computed in the graph), read once at run time
    by an opaque op (:func:`_value_checks_op`, the same single host read as the eager checks'),
    which on a violation runs the error path registered as ``error_path``
    (:func:`traced_error_path`) on ``tensors`` (detached here), so the same
    ``ValueError`` / ``TypeError`` naming the argument is raised as without the compiler.

    Returns a 0-d one of ``dtype``: multiply the entry point's outputs by it (exact: ``x · 1 = x``,
    NaN and −0 included). That dependency orders it before the outputs are returned; the op is
    registered as having a side effect (``torch.fx.node.has_side_effect``), so it stays in the graph
    even where the caller discards the outputs."""
    ts = [None if t is None else t.detach() for t in tensors]
    return _value_checks_op(bad, ts, error_path, dtype)
