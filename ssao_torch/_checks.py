"""Input validation shared by every public function: typed errors naming the argument.

The messages always say which argument, what it got and what was expected, e.g.
``ValueError: position: expected shape (B, 3, H, W), got (2, 4, 8, 8)``.
"""
from __future__ import annotations

import os
from collections.abc import Sequence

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
    "check_mask",
    "check_int",
    "memory_limit",
    "check_alloc",
    "MEMORY_LIMIT_ENV",
]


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
    want = "(" + ", ".join("*" if s is None else str(s) for s in spec) + ")"
    if x.dim() != len(spec):
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
    bound: dict[str, int] = {}
    for size, s in zip(x.shape, spec):
        if s is None:
            continue
        if isinstance(s, int):
            if size != s:
                raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
        else:
            if s in bound and bound[s] != size:
                raise ValueError(f"{name}: expected shape {want} with consistent {s}, got {tuple(x.shape)}")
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
    t = value.detach() if isinstance(value, torch.Tensor) else torch.as_tensor(float(value))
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


def check_proj(proj, batch: int, like: torch.Tensor, name: str = "proj") -> torch.Tensor:
    """A ``(4, 4)``, ``(1, 4, 4)`` or ``(B, 4, 4)`` finite float matrix on ``like``'s device and
    dtype → ``(B, 4, 4)`` (expanded, not copied)."""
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
