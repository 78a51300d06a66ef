"""Strategies, call builders and the property checker of ``tests/test_fuzz.py`` (read its docstring).

A *builder* (``build_<function>(draw)``) draws one call of a public function: small valid inputs
(a synthetic G-buffer of planes, a perspective ``proj``, a box mesh from ``trimesh.creation.box``),
then up to two *mutations* of its arguments (wrong shapes, dtypes, non-finite and extreme values,
wrong Python types, out-of-domain scalars). It returns a :class:`Call` that records which argument
names an error may name. :func:`check_call` runs the call and enforces the property:

* it raises ``ValueError``/``TypeError`` whose message names one of those arguments (as a word:
  ``gbuffer.position`` names ``gbuffer``), and only if something was mutated; or
* it returns, every output is finite (on covered pixels where the function has a mask), and
  the gradients w.r.t. the differentiable inputs are finite.

Anything else (another exception type, a NaN/inf value or gradient, a valid call that raises)
is a :class:`FuzzFailure`. Setting :data:`COLLECT` to a list makes :func:`check_call` record
failures there instead of raising (used to list every distinct failure of a long run).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from hypothesis import currently_in_test_context, note
from hypothesis import strategies as st

import ssao_torch
from ssao_torch.fit import metrics
from ssao_torch.camera import Camera
from ssao_torch.conventions import look_at_view, perspective, pixel_centers_ndc
from ssao_torch.gbuffer import GBuffer
from ssao_torch.mesh import Mesh
from ssao_torch.raster import Fragments
from ssao_torch.shading import PointLights

ALL_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int64, torch.int32, torch.bool)
FLOATS = (torch.float32, torch.float64)
NONFINITE = (math.nan, math.inf, -math.inf)
EXTREMES = (1e30, -1e30, 1e-30, -1e-30)
HUGE = 2 ** 40  # "huge" sizes are this large or larger: an unguarded allocation fails at once

#: when a list, check_call appends ``(label, signature, summary)`` for each failure instead of raising
COLLECT: list | None = None


class FuzzFailure(AssertionError):
    """The property was violated (a bug in the function under test, or a broken checker)."""


_MISSING = object()


class Build:
    """An argument built inside the call (``cls(**fields)``), so that the constructor's own checks
    are part of what is fuzzed (e.g. a GBuffer or Fragments of mutated fields)."""

    def __init__(self, cls, **fields):
        self.cls, self.fields = cls, fields

    def make(self):
        return self.cls(**self.fields)

    def __repr__(self) -> str:
        return f"{self.cls.__name__}(...)"


# ----------------------------------------------------------------------------------------------
# the call record and the property checker
# ----------------------------------------------------------------------------------------------

def _describe(v) -> str:
    if isinstance(v, torch.Tensor):
        s = f"tensor{tuple(v.shape)}:{str(v.dtype).replace('torch.', '')}"
        if v.is_floating_point() and v.numel():
            d = v.detach().double()
            fin = d[torch.isfinite(d)]
            extra = "" if fin.numel() == d.numel() else f",{d.numel() - fin.numel()} non-finite"
            if fin.numel():
                s += f"[{fin.min().item():.3g}..{fin.max().item():.3g}{extra}]"
            else:
                s += f"[all non-finite]"
        elif v.numel() and v.numel() <= 4:
            s += f"{v.tolist()}"
        return s
    if isinstance(v, (Mesh, Camera, GBuffer, Fragments, PointLights, Build)):
        return repr(v) if isinstance(v, Build) else type(v).__name__
    if isinstance(v, (list, tuple)) and len(v) > 4:
        return f"{type(v).__name__}[{len(v)}]"
    if isinstance(v, np.ndarray):
        return f"ndarray{v.shape}"
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


@dataclass
class Call:
    """One call of a public function and what the property allows it to do."""

    label: str
    fn: Callable
    kwargs: dict = field(default_factory=dict)
    names: set = field(default_factory=set)        # argument names an error message may name
    desc: list = field(default_factory=list)       # the mutations applied (empty: a valid call)
    notes: list = field(default_factory=list)      # variations inside the documented domain
    outputs: Callable | None = None                # out -> [(tensor, mask or None)] that must be finite
    grads: dict = field(default_factory=dict)      # name -> leaf tensor whose gradient must be finite
    args: tuple = ()

    @property
    def valid(self) -> bool:
        return not self.desc

    def mutated(self, what: str, *names: str) -> None:
        self.desc.append(what)
        self.names.update(names)

    def summary(self) -> str:
        kw = ", ".join(f"{k}={_describe(v)}" for k, v in self.kwargs.items())
        muts = "; ".join(self.desc) if self.desc else "none (valid input)"
        notes = f"\n    valid variations: {'; '.join(self.notes)}" if self.notes else ""
        return f"{self.label}({kw})\n    mutations: {muts}{notes}\n    error may name: {sorted(self.names)}"


def _names_in(name: str, msg: str) -> bool:
    return re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", msg) is not None


def _signature(kind: str, detail: str) -> str:
    return kind + ": " + re.sub(r"[-+]?\d[\d.e+-]*", "#", detail)[:160]


def _fail(call: Call, kind: str, detail: str, cause: BaseException | None = None) -> str:
    msg = f"{call.label}: {kind}: {detail}\n  call: {call.summary()}"
    if COLLECT is not None:
        COLLECT.append((call.label, _signature(kind, detail), msg))
        return "bug"
    if cause is not None:
        raise FuzzFailure(msg) from cause
    raise FuzzFailure(msg)


def _as_items(out) -> list:
    """Default output extraction: every floating tensor (no mask)."""
    if isinstance(out, torch.Tensor):
        return [(out, None)]
    if isinstance(out, (tuple, list)):
        return [it for o in out for it in _as_items(o)]
    if isinstance(out, dict):
        return [it for o in out.values() for it in _as_items(o)]
    if isinstance(out, float):
        return [(torch.tensor(out, dtype=torch.float64), None)]
    return []


def _fit(mask, t: torch.Tensor):
    """``mask`` if it is a bool tensor broadcastable to ``t``'s shape, else None (check everything)."""
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        return None
    try:
        return mask if torch.broadcast_shapes(mask.shape, t.shape) == t.shape else None
    except RuntimeError:
        return None


def _bad_count(t: torch.Tensor, mask) -> int:
    if not t.is_floating_point():
        return 0
    mask = _fit(mask, t)
    bad = ~torch.isfinite(t.detach())
    if mask is not None:
        bad = bad & mask
    return int(bad.sum())


def check_call(call: Call) -> str:
    """Run ``call`` and enforce the property; return ``"raised"`` or ``"returned"``."""
    if currently_in_test_context():
        note(call.summary())
    try:
        kwargs = {k: v.make() if isinstance(v, Build) else v for k, v in call.kwargs.items()}
        out = call.fn(*call.args, **kwargs)
    except (ValueError, TypeError) as e:
        msg = str(e)
        if call.valid:
            return _fail(call, "valid input raised", f"{type(e).__name__}: {msg}", e)
        if not any(_names_in(n, msg) for n in call.names):
            return _fail(call, "error does not name the argument",
                         f"{type(e).__name__}: {msg!r} names none of {sorted(call.names)}", e)
        return "raised"
    except Exception as e:  # noqa: BLE001 - any other type is the bug we are looking for
        return _fail(call, f"raised {type(e).__name__}", str(e)[:300], e)
    try:
        items = (call.outputs or _as_items)(out)
    except (ValueError, TypeError) as e:  # a derived quantity refused (e.g. near_far of an ortho proj)
        if call.valid or not any(_names_in(n, str(e)) for n in call.names):
            return _fail(call, "derived output raised", f"{type(e).__name__}: {e}", e)
        return "raised"
    except Exception as e:  # noqa: BLE001
        return _fail(call, f"derived output raised {type(e).__name__}", str(e)[:300], e)
    for i, (t, m) in enumerate(items):
        n = _bad_count(t, m)
        if n:
            return _fail(call, "non-finite output", f"output {i} {tuple(t.shape)} {t.dtype} has {n} non-finite "
                         f"values{' on covered pixels' if m is not None else ''}")
    leaves = {k: v for k, v in call.grads.items() if isinstance(v, torch.Tensor) and v.requires_grad}
    terms = []
    for t, m in items:
        if t.requires_grad:
            m, t = _fit(m, t), t.double()
            terms.append((torch.where(m, t, torch.zeros((), dtype=t.dtype)) if m is not None else t).sum())
    if not leaves or not terms:
        return "returned"
    try:
        gs = torch.autograd.grad(sum(terms), list(leaves.values()), allow_unused=True)
    except Exception as e:  # noqa: BLE001
        return _fail(call, f"backward raised {type(e).__name__}", str(e)[:300], e)
    for (name, _), g in zip(leaves.items(), gs):
        if g is not None and _bad_count(g, None):
            return _fail(call, "non-finite gradient", f"d(sum of outputs)/d{name} has {_bad_count(g, None)} "
                         f"non-finite entries (of {g.numel()})")
    return "returned"


# ----------------------------------------------------------------------------------------------
# generic mutations
# ----------------------------------------------------------------------------------------------

def _resize(t: torch.Tensor, d: int, n: int) -> torch.Tensor:
    if t.shape[d] == 0:
        shape = list(t.shape)
        shape[d] = n
        return t.new_zeros(shape)
    return t.index_select(d, torch.arange(n) % t.shape[d])


def mutate_shape(draw, t: torch.Tensor) -> tuple[torch.Tensor, str]:
    ops = ["drop", "add", "resize", "zero"] if t.dim() else ["add"]
    op = draw(st.sampled_from(ops))
    if op == "add":
        d = draw(st.integers(0, t.dim()))
        k = draw(st.sampled_from([1, 2]))
        shape = list(t.shape)
        shape.insert(d, k)
        return t.unsqueeze(d).expand(shape).contiguous(), f"shape {tuple(t.shape)}->{tuple(shape)} (extra dim)"
    d = draw(st.integers(0, t.dim() - 1))
    if op == "drop":
        out = t.select(d, 0) if t.shape[d] else t.sum(d)
        return out, f"shape {tuple(t.shape)}->{tuple(out.shape)} (dim {d} dropped)"
    if op == "zero":
        out = _resize(t, d, 0)
        return out, f"shape {tuple(t.shape)}->{tuple(out.shape)} (zero-size dim {d})"
    n = t.shape[d]
    sizes = sorted({1, 2, 3, 4, n + 1, max(n - 1, 1)} - {n})
    out = _resize(t, d, draw(st.sampled_from(sizes)))
    return out, f"shape {tuple(t.shape)}->{tuple(out.shape)} (dim {d} resized)"


def cast(t: torch.Tensor, dtype) -> torch.Tensor:
    if dtype == torch.bool:
        return t != 0
    if not dtype.is_floating_point and t.is_floating_point():
        return torch.nan_to_num(t.double(), 0.0, 0.0, 0.0).clamp(-1e6, 1e6).to(dtype)
    return t.to(dtype)


def mutate_dtype(draw, t: torch.Tensor) -> tuple[torch.Tensor, str]:
    dtype = draw(st.sampled_from([d for d in ALL_DTYPES if d != t.dtype]))
    return cast(t, dtype), f"dtype {t.dtype}->{dtype}"


def _positions(draw, t: torch.Tensor, where) -> tuple[str, torch.Tensor]:
    """A bool tensor of t's shape: one entry or all entries (of ``where``)."""
    allowed = torch.ones(t.shape, dtype=torch.bool) if where is None else torch.broadcast_to(where, t.shape).clone()
    mode = draw(st.sampled_from(["one", "all"]))
    if mode == "all":
        return "all", allowed
    idx = allowed.reshape(-1).nonzero().squeeze(1)
    if idx.numel() == 0:
        return "all", allowed
    k = draw(st.integers(0, idx.numel() - 1))
    sel = torch.zeros(t.numel(), dtype=torch.bool)
    sel[idx[k]] = True
    return f"entry {np.unravel_index(int(idx[k]), tuple(t.shape))}", sel.view(t.shape)


def mutate_nonfinite(draw, t: torch.Tensor, where=None, label: str = "") -> tuple[torch.Tensor, str]:
    v = draw(st.sampled_from(NONFINITE))
    at, sel = _positions(draw, t, where)
    return torch.where(sel, torch.tensor(v).to(t.dtype), t), f"{v} at {at}" + (f" ({label})" if label else "")


def mutate_extreme(draw, t: torch.Tensor) -> tuple[torch.Tensor, str]:
    v = draw(st.sampled_from(EXTREMES))
    mode = draw(st.sampled_from(["scale", "set"]))
    if mode == "scale":
        return t * v, f"scaled by {v}"
    at, sel = _positions(draw, t, None)
    return torch.where(sel, torch.tensor(v).to(t.dtype), t), f"{v} at {at}"      # (inf in float16)


def mutate_pytype(draw, t) -> tuple[Any, str]:
    kind = draw(st.sampled_from(["None", "str", "list", "ndarray", "float"]))
    if kind == "None":
        return None, "None"
    if kind == "str":
        return "abc", "a str"
    if kind == "float":
        return 0.5, "a float"
    tt = t.detach().float() if isinstance(t, torch.Tensor) and t.dtype == torch.bfloat16 else t
    if kind == "ndarray" and isinstance(tt, torch.Tensor):
        return tt.detach().numpy(), "a numpy array"
    return tt.tolist() if isinstance(tt, torch.Tensor) else [tt], "a list"


TENSOR_KINDS = ("shape", "dtype", "nonfinite", "extreme", "pytype")


def mutate_tensor(draw, t: torch.Tensor, *, kinds=TENSOR_KINDS, where=None, label="") -> tuple[Any, str, str]:
    """One mutation of a tensor argument; returns (value, kind, description)."""
    ok = []
    for k in kinds:
        if k in ("nonfinite", "extreme") and not t.is_floating_point():
            continue
        if k == "nonfinite" and where is not None and not bool(torch.broadcast_to(where, t.shape).any()):
            continue
        if k in ("nonfinite", "extreme") and t.numel() == 0:
            continue
        ok.append(k)
    kind = draw(st.sampled_from(ok or ["pytype"]))
    fn = {"shape": mutate_shape, "dtype": mutate_dtype, "extreme": mutate_extreme, "pytype": mutate_pytype}
    if kind == "nonfinite":
        v, d = mutate_nonfinite(draw, t, where, label)
    else:
        v, d = fn[kind](draw, t)
    return v, kind, d


def bad_scalar(draw, B: int = 1) -> tuple[Any, str]:
    """An out-of-domain (or oddly typed) scalar parameter value."""
    kind = draw(st.sampled_from(["nan", "inf", "-inf", "0", "-0.5", "1e-30", "-1e-30", "1e30", "-1e30", "True",
                                 "None", "str", "list", "np.float32", "t0", "tB", "tB+1", "t11", "t_nan", "t_int",
                                 "t_f16", "complex"]))
    simple = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "0": 0.0, "-0.5": -0.5, "1e-30": 1e-30,
              "-1e-30": -1e-30, "1e30": 1e30, "-1e30": -1e30, "True": True, "None": None, "str": "0.5",
              "list": [0.5], "np.float32": np.float32(0.5), "complex": complex(0.5, 0.0)}
    if kind in simple:
        return simple[kind], f"{simple[kind]!r}"
    t = {"t0": lambda: torch.tensor(0.5), "tB": lambda: torch.full((B,), 0.5), "tB+1": lambda: torch.full((B + 1,), 0.5),
         "t11": lambda: torch.full((1, 1), 0.5), "t_nan": lambda: torch.tensor(math.nan),
         "t_int": lambda: torch.tensor(1), "t_f16": lambda: torch.tensor(0.5, dtype=torch.float16)}[kind]()
    return t, _describe(t)


def bad_int(draw) -> tuple[Any, str]:
    """An out-of-domain (or oddly typed) integer parameter value (huge sizes are >= 2**40)."""
    v = draw(st.sampled_from([0, -1, -2 ** 63, HUGE, 2 ** 62, 2 ** 64, 2 ** 70, True, 1.0, 2.5, "4", None, [4],
                              math.nan, math.inf, "tensor"]))
    if v == "tensor":
        return torch.tensor(4), "tensor(4)"
    return v, repr(v)


def bad_choice(draw) -> tuple[Any, str]:
    v = draw(st.sampled_from(["bogus", "", None, 1, ["x"], "NEAREST"]))
    return v, repr(v)


def mutation_targets(draw, targets: list[str], max_n: int = 2) -> list[str]:
    """0 (a valid call, about 1 in 5), 1 or 2 distinct targets to mutate."""
    n = draw(st.sampled_from([0] + [1] * 3 + [2]))
    n = min(n, len(targets), max_n)
    return draw(st.lists(st.sampled_from(targets), min_size=n, max_size=n, unique=True))


def background_nonfinite(draw, call: Call, names, covered: torch.Tensor, mask_key: str = "mask") -> None:
    """A valid variation (1 in 3): NaN/±inf in one of ``names`` on uncovered pixels only, with the mask
    passed explicitly. Skipped when the mask or those arguments were mutated."""
    if bool(covered.all()) or draw(st.integers(0, 2)):
        return
    m = call.kwargs.get(mask_key)
    if not (m is None or m is covered):
        return
    B, _, H, W = covered.shape
    cands = [n for n in names if isinstance(call.kwargs.get(n), torch.Tensor) and call.kwargs[n].is_floating_point()
             and call.kwargs[n].dim() == 4 and call.kwargs[n].shape[0] == B and call.kwargs[n].shape[2:] == (H, W)
             and call.kwargs[n].numel() > 0]
    if not cands:
        return
    n = draw(st.sampled_from(cands))
    call.kwargs[mask_key] = covered
    call.kwargs[n], d = mutate_nonfinite(draw, call.kwargs[n], ~covered, "uncovered")
    call.notes.append(f"{n}: {d}")
    call.names.add(n)


def relayout(draw, call: Call, names) -> None:
    """A valid variation: some 4-d image arguments in channels_last or as non-contiguous views."""
    for n in names:
        v = call.kwargs.get(n)
        if not (isinstance(v, torch.Tensor) and v.dim() == 4) or not draw(st.booleans()):
            continue
        kind = draw(st.sampled_from(["channels_last", "strided"]))
        if kind == "channels_last":
            call.kwargs[n] = v.contiguous(memory_format=torch.channels_last)
        else:   # the same values as a view with a stride of 2 along W
            call.kwargs[n] = torch.repeat_interleave(v, 2, dim=3)[..., ::2]
        call.notes.append(f"{n}: {kind}")


def grad_leaf(v):
    """A fresh leaf requiring grad if ``v`` is a floating tensor (else ``v`` unchanged)."""
    if isinstance(v, torch.Tensor) and v.is_floating_point():
        return v.detach().clone().requires_grad_(True)
    return v


def mutate_value(draw, call: Call, name: str, *, group=(), kinds=TENSOR_KINDS, where=None, label="",
                 coverage=False) -> None:
    """Mutate ``call.kwargs[name]`` (a tensor) in place, recording the allowed names: ``name``, and
    ``group`` for shape/dtype mutations (or for any mutation of a ``coverage``-defining argument,
    since it changes which pixels the other per-pixel arguments must be valid on)."""
    v, kind, d = mutate_tensor(draw, call.kwargs[name], kinds=kinds, where=where, label=label)
    call.kwargs[name] = v
    call.mutated(f"{name}: {d}", name, *(group if coverage or kind in ("shape", "dtype") else ()))


def global_dtype(draw, call: Call, names) -> None:
    """Cast every floating tensor argument in ``names`` to one other dtype."""
    dtype = draw(st.sampled_from([d for d in ALL_DTYPES if d not in FLOATS]))
    for n in names:
        v = call.kwargs.get(n)
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            call.kwargs[n] = cast(v, dtype)
    call.mutated(f"all float tensors -> {dtype}", *names, "dtype")


# ----------------------------------------------------------------------------------------------
# small valid inputs
# ----------------------------------------------------------------------------------------------

def _gen(draw) -> torch.Generator:
    return torch.Generator().manual_seed(draw(st.integers(0, 2 ** 16 - 1)))


def planes(draw, B: int, H: int, W: int, dtype, *, background=True) -> dict:
    """A synthetic view-space G-buffer: a tilted plane with a depth step per view, some background."""
    g = _gen(draw)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)
    fov = draw(st.sampled_from([30.0, 60.0, 90.0]))
    aspect = W / H
    proj = perspective(torch.full((B,), fov, dtype=torch.float64), aspect, 0.1, 100.0)
    xy = pixel_centers_ndc(H, W, dtype=torch.float64)
    tan = math.tan(math.radians(fov) / 2)
    step = draw(st.sampled_from([0.0, 0.5, -0.5, 2.0]))
    split = draw(st.integers(0, W))
    D = 1.0 + 4.0 * u(B, 1, 1) + step * (torch.arange(W) >= split) + 0.3 * u(B, 1, 1) * xy[..., 1]
    D = D.clamp_min(0.2)                                                        # (B, H, W)
    pos = torch.stack((xy[..., 0] * tan * aspect * D, xy[..., 1] * tan * D, -D), 1)
    n0 = torch.cat((u(B, 2) - 0.5, torch.ones(B, 1, dtype=torch.float64)), 1)
    nrm = n0[:, :, None, None] + 0.2 * (u(B, 3, H, W) - 0.5)
    nrm = nrm / nrm.norm(dim=1, keepdim=True)
    p_bg = draw(st.sampled_from([0.0, 0.0, 0.25, 1.0])) if background else 0.0
    mask = u(B, 1, H, W) >= p_bg
    zero = torch.zeros((), dtype=torch.float64)
    return dict(position=torch.where(mask, pos, zero).to(dtype), normal=torch.where(mask, nrm, zero).to(dtype),
                depth=torch.where(mask, D[:, None], zero).to(dtype), mask=mask, proj=proj.to(dtype), fov=fov)


def proj_form(draw, proj: torch.Tensor):
    """``(B, 4, 4)``, or ``(4, 4)`` / ``(1, 4, 4)`` of the first view (all views share the fov here)."""
    form = draw(st.sampled_from(["B44", "44", "144"]))
    return proj if form == "B44" else proj[0] if form == "44" else proj[:1]


def special_proj(draw, like: torch.Tensor) -> tuple[torch.Tensor, str]:
    """A (4, 4) projection that is not a plain perspective, or an extreme perspective."""
    kind = draw(st.sampled_from(["zeros", "ortho", "random", "last_row_zero", "w_zero_row", "a_is_one",
                                 "near_far_extreme", "fov_tiny", "fov_179.9"]))
    dt = like.dtype
    one = torch.tensor([60.0], dtype=torch.float64)
    if kind == "zeros":
        P = torch.zeros(4, 4)
    elif kind == "ortho":
        P = torch.diag(torch.tensor([1.0, 1.0, -0.2, 1.0]))
        P[2, 3] = -1.0
    elif kind == "random":
        P = torch.randn(4, 4, generator=_gen(draw))
    elif kind == "last_row_zero":
        P = perspective(one, 1.0, 0.1, 10.0)[0]
        P[3] = 0.0
    elif kind == "w_zero_row":
        P = perspective(one, 1.0, 0.1, 10.0)[0]
        P[3] = torch.tensor([0.0, 0.0, 1.0, 0.0])        # w = +z: visible points get w < 0
    elif kind == "a_is_one":
        P = perspective(one, 1.0, 0.1, 10.0)[0]
        P[2, 2] = 1.0
    elif kind == "near_far_extreme":
        P = perspective(one, 1.0, 1e-30, 1e30)[0]
    elif kind == "fov_tiny":
        P = perspective(torch.tensor([1e-6], dtype=torch.float64), 1.0, 0.1, 10.0)[0]
    else:
        P = perspective(torch.tensor([179.9], dtype=torch.float64), 1.0, 0.1, 10.0)[0]
    return P.to(dt), f"special proj {kind}"


def mutate_proj(draw, call: Call, name: str = "proj", group=()) -> None:
    if draw(st.booleans()):
        call.kwargs[name], d = special_proj(draw, call.kwargs[name])
        call.mutated(f"{name}: {d}", name)
    else:
        mutate_value(draw, call, name, group=group)


_BOX_CACHE: dict = {}


def box_mesh(draw, dtype, *, normals=False, colors=False, two=False) -> dict:
    """A box (``trimesh.creation.box``), optionally with a second box beside it, as Mesh fields."""
    import trimesh

    ext = tuple(draw(st.sampled_from([(1.0, 1.0, 1.0), (2.0, 0.5, 1.0), (0.3, 1.5, 0.8)])))
    key = (ext, two)
    if key not in _BOX_CACHE:
        b = trimesh.creation.box(extents=ext)
        parts = [b]
        if two:
            b2 = trimesh.creation.box(extents=(0.5, 0.5, 0.5))
            b2.apply_translation((ext[0] / 2 + 0.3, 0.0, 0.0))
            parts.append(b2)
        m = trimesh.util.concatenate(parts)
        _BOX_CACHE[key] = (np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64),
                           np.asarray(m.vertex_normals, np.float64))
    v, f, vn = _BOX_CACHE[key]
    out = dict(vertices=torch.tensor(v, dtype=dtype), faces=torch.tensor(f))
    if normals:
        out["vertex_normals"] = torch.tensor(vn, dtype=dtype)
    if colors:
        out["face_colors"] = torch.rand(f.shape[0], 3, generator=_gen(draw), dtype=torch.float64).to(dtype)
    return out


def eyes(draw, B: int) -> tuple[list, list]:
    """B eye positions outside the box (radius 2.5–6) and matching up vectors."""
    g = _gen(draw)
    es, ups = [], []
    for _ in range(B):
        d = torch.randn(3, generator=g, dtype=torch.float64)
        d = d / d.norm().clamp_min(1e-9)
        if not bool(torch.isfinite(d).all()) or float(d.norm()) < 0.5:
            d = torch.tensor([0.0, 0.3, 1.0], dtype=torch.float64)
        r = 2.5 + 3.5 * float(torch.rand(1, generator=g))
        es.append((d * r).tolist())
        ups.append([0.0, 0.0, 1.0] if abs(float(d[1])) > 0.9 else [0.0, 1.0, 0.0])
    return es, ups


def make_mesh(vertices, faces, vertex_normals=None, face_colors=None, mesh=_MISSING):
    return Mesh(vertices, faces, vertex_normals=vertex_normals, face_colors=face_colors) if mesh is _MISSING else mesh


def make_camera(eye, target, up, fov_y, width, height, near, far, dtype, view=None, proj=None, camera=_MISSING):
    if camera is not _MISSING:
        return camera
    if view is not None or proj is not None:
        return Camera(view=view, proj=proj, width=width, height=height)
    return Camera.look_at(eye, target, up, fov_y, width, height, near, far, dtype=dtype)


def valid_scene(draw, *, maxhw=16, maxb=2, normals=False, colors=False):
    """A valid Mesh and Camera (box + look_at) for the functions that take those."""
    dtype = draw(st.sampled_from(FLOATS))
    B = draw(st.integers(1, maxb))
    H, W = draw(st.integers(1, maxhw)), draw(st.integers(1, maxhw))
    mf = box_mesh(draw, dtype, normals=normals, colors=colors, two=draw(st.booleans()))
    e, u = eyes(draw, B)
    mesh = Mesh(**mf)
    cam = Camera.look_at(e, (0.0, 0.0, 0.0), u, draw(st.sampled_from([30.0, 60.0, 90.0])), W, H, dtype=dtype)
    return mesh, cam


# ----------------------------------------------------------------------------------------------
# builders, one per public function (or family)
# ----------------------------------------------------------------------------------------------

def build_ssao(draw, fn=None) -> Call:
    fn = fn or ssao_torch.ssao
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    gb = planes(draw, B, H, W, dtype)
    kw = dict(position=gb["position"], normal=gb["normal"], proj=proj_form(draw, gb["proj"]))
    for name, lo, hi in (("radius", 0.05, 2.0), ("bias", -0.1, 0.1), ("power", 0.0, 4.0)):
        v = draw(st.floats(lo, hi))
        form = draw(st.sampled_from(["float", "t0", "tB"]))
        kw[name] = v if form == "float" else torch.tensor(v, dtype=dtype) if form == "t0" else torch.full((B,), v, dtype=dtype)
    S = draw(st.integers(1, 16))
    if draw(st.booleans()):
        kw["samples"] = S
    else:
        kw["kernel"] = ssao_torch.hemisphere_kernel(S, draw(st.integers(0, 9)), dtype=dtype)
    if draw(st.booleans()):
        kw["noise"] = ssao_torch.noise_tile(draw(st.integers(0, 9)), dtype=dtype)
    kw["seed"] = draw(st.integers(0, 1000))
    kw["kernel_shape"] = draw(st.sampled_from(["hemisphere", "sphere"]))
    kw["range_check"] = draw(st.sampled_from(["none", "hard", "smooth"]))
    kw["lookup"] = draw(st.sampled_from(["nearest", "bilinear"]))
    kw["tau"] = draw(st.sampled_from([0.0, 0.05, 0.5, 2.0]))
    if draw(st.booleans()):
        kw["mask"] = gb["mask"]
    if draw(st.booleans()):
        kw["depth"] = gb["depth"]
    kw["chunk"] = draw(st.sampled_from([None, 1, 3, 16]))
    kw["return_occlusion"] = draw(st.booleans())
    call = Call("ssao", fn, kw)
    covered = gb["mask"]
    image = ("position", "normal", "mask", "depth", "proj")
    targets = ["position", "normal", "proj", "mask", "depth", "kernel", "noise", "radius", "bias", "power",
               "samples", "seed", "chunk", "kernel_shape", "range_check", "lookup", "tau", "return_occlusion",
               "all_dtype"]
    for t in mutation_targets(draw, targets):
        if t in ("position", "normal", "depth"):
            kw.setdefault(t, gb[t])
            mutate_value(draw, call, t, group=image, coverage=t == "position" and "mask" not in kw)
        elif t == "proj":
            mutate_proj(draw, call, "proj", group=image)
        elif t == "mask":
            v, kind, d = mutate_tensor(draw, covered, kinds=("shape", "dtype", "pytype"))
            kw["mask"] = v
            call.mutated(f"mask: {d}", "mask", *(image if kind != "pytype" else ()))
        elif t in ("kernel", "noise"):
            base = kw.get(t)
            if base is None:
                base = ssao_torch.hemisphere_kernel(S, dtype=dtype) if t == "kernel" else ssao_torch.noise_tile(dtype=dtype)
            kw[t] = base
            mutate_value(draw, call, t, group=("position",))
        elif t in ("radius", "bias", "power", "tau"):
            kw[t], d = bad_scalar(draw, B)
            call.mutated(f"{t}: {d}", t)
        elif t in ("samples", "seed", "chunk"):
            kw[t], d = bad_int(draw)
            if t == "samples":
                kw.pop("kernel", None)
            call.mutated(f"{t}: {d}", t)
        elif t in ("kernel_shape", "range_check", "lookup"):
            kw[t], d = bad_choice(draw)
            call.mutated(f"{t}: {d}", t)
        elif t == "return_occlusion":
            kw[t] = draw(st.sampled_from([1, None, "yes", torch.tensor(True)]))
            call.mutated(f"return_occlusion: {kw[t]!r}", t)
        elif t == "all_dtype":
            global_dtype(draw, call, ("position", "normal", "depth", "proj", "kernel", "noise", "radius", "bias", "power"))
    background_nonfinite(draw, call, ("position", "normal", "depth"), covered)
    if draw(st.integers(0, 3)) == 0:
        relayout(draw, call, ("position", "normal", "mask", "depth"))
    for n in ("position", "normal", "radius", "bias", "power"):
        kw[n] = grad_leaf(kw.get(n))
        call.grads[n] = kw[n]
    return call


def build_position_from_depth(draw) -> Call:
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    gb = planes(draw, B, H, W, dtype)
    kw = dict(depth=gb["depth"], proj=proj_form(draw, gb["proj"]))
    if draw(st.booleans()):
        kw["mask"] = gb["mask"]
    call = Call("position_from_depth", ssao_torch.position_from_depth, kw)
    group = ("depth", "proj", "mask")
    for t in mutation_targets(draw, ["depth", "proj", "mask", "all_dtype"]):
        if t == "depth":
            mutate_value(draw, call, t, group=group)
        elif t == "proj":
            mutate_proj(draw, call, "proj", group=group)
        elif t == "mask":
            v, kind, d = mutate_tensor(draw, gb["mask"], kinds=("shape", "dtype", "pytype"))
            kw["mask"] = v
            call.mutated(f"mask: {d}", "mask", *(group if kind != "pytype" else ()))
        else:
            global_dtype(draw, call, ("depth", "proj"))
    return call


def build_kernel(draw) -> Call:
    name = draw(st.sampled_from(["hemisphere_kernel", "sphere_kernel", "noise_tile"]))
    fn = getattr(ssao_torch, name)
    kw = {} if name == "noise_tile" else dict(samples=draw(st.integers(1, 16)))
    kw["seed"] = draw(st.integers(0, 1000))
    kw["dtype"] = draw(st.sampled_from(FLOATS))
    kw["device"] = draw(st.sampled_from([None, "cpu", torch.device("cpu")]))
    call = Call(name, fn, kw)
    for t in mutation_targets(draw, ["seed", "dtype"] + (["samples"] if "samples" in kw else [])):
        if t == "dtype":
            kw[t] = draw(st.sampled_from([torch.float16, torch.bfloat16, torch.int64, torch.bool, None, "float32", 1]))
            call.mutated(f"dtype: {kw[t]!r}", "dtype")
        else:
            kw[t], d = bad_int(draw)
            call.mutated(f"{t}: {d}", t)
    return call


def build_blur(draw, fn=None) -> Call:
    fn = fn or draw(st.sampled_from([ssao_torch.blur_4tap, ssao_torch.box_blur_4x4]))
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    g = _gen(draw)
    ao = torch.rand(B, 1, H, W, generator=g, dtype=torch.float64).to(dtype)
    mask = torch.rand(B, 1, H, W, generator=g) >= draw(st.sampled_from([0.0, 0.3, 1.0]))
    kw = dict(ao=ao, mask=mask if draw(st.booleans()) else None)
    call = Call(fn.__name__, fn, kw)
    targets = ["ao", "mask"]
    for t in mutation_targets(draw, targets):
        if t == "ao":
            mutate_value(draw, call, "ao", group=("mask",), kinds=("shape", "dtype", "extreme", "pytype"))
        elif t == "mask":
            v, kind, d = mutate_tensor(draw, mask, kinds=("shape", "dtype", "pytype"))
            kw["mask"] = v
            call.mutated(f"mask: {d}", "mask", *(("ao",) if kind != "pytype" else ()))
    background_nonfinite(draw, call, ("ao",), mask)
    m = kw["mask"] if isinstance(kw["mask"], torch.Tensor) and kw["mask"].dtype == torch.bool \
        and kw["mask"].shape == ao.shape else None
    call.outputs = lambda out: [(out, m)]
    if draw(st.integers(0, 3)) == 0:
        relayout(draw, call, ("ao", "mask"))
    kw["ao"] = grad_leaf(kw["ao"])
    call.grads["ao"] = kw["ao"]
    return call


def build_bilateral(draw) -> Call:
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    gb = planes(draw, B, H, W, dtype)
    g = _gen(draw)
    kw = dict(ao=torch.rand(B, 1, H, W, generator=g, dtype=torch.float64).to(dtype), depth=gb["depth"],
              normal=gb["normal"] if draw(st.booleans()) else None,
              kernel_size=draw(st.sampled_from([1, 3, 5, 7])), sigma_space=draw(st.floats(0.3, 4.0)),
              sigma_depth=draw(st.floats(0.01, 1.0)), sigma_normal=draw(st.floats(0.1, 2.0)),
              mask=gb["mask"] if draw(st.booleans()) else None)
    call = Call("bilateral_blur", ssao_torch.bilateral_blur, kw)
    covered = gb["mask"]
    image = ("ao", "depth", "normal", "mask")
    targets = ["ao", "depth", "normal", "mask", "kernel_size", "sigma_space", "sigma_depth", "sigma_normal",
               "all_dtype"]
    for t in mutation_targets(draw, targets):
        if t == "ao":
            mutate_value(draw, call, "ao", group=image, kinds=("shape", "dtype", "extreme", "pytype"))
        elif t == "depth":
            mutate_value(draw, call, "depth", group=image, coverage=kw["mask"] is None)
        elif t == "normal":
            if kw["normal"] is None:
                kw["normal"] = gb["normal"]
            mutate_value(draw, call, "normal", group=image)
        elif t == "mask":
            v, kind, d = mutate_tensor(draw, covered, kinds=("shape", "dtype", "pytype"))
            kw["mask"] = v
            call.mutated(f"mask: {d}", "mask", *(image if kind != "pytype" else ()))
        elif t == "kernel_size":
            v = draw(st.sampled_from(["int", 2, 9, 33]))
            kw[t], d = bad_int(draw) if v == "int" else (v, repr(v))
            call.mutated(f"kernel_size: {d}", t)
        elif t in ("sigma_space", "sigma_depth", "sigma_normal"):
            kw[t], d = bad_scalar(draw, B)
            call.mutated(f"{t}: {d}", t)
        elif t == "all_dtype":
            global_dtype(draw, call, ("ao", "depth", "normal"))
    background_nonfinite(draw, call, ("ao", "depth", "normal"), covered)
    m = kw["mask"] if isinstance(kw["mask"], torch.Tensor) and kw["mask"].dtype == torch.bool \
        and kw["mask"].shape == covered.shape else covered
    call.outputs = lambda out: [(out, m)]
    for n in ("ao", "depth", "normal"):
        kw[n] = grad_leaf(kw[n])
        call.grads[n] = kw[n]
    return call


def build_temporal(draw) -> Call:
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    gb = planes(draw, B, H, W, dtype)
    g = _gen(draw)
    view = torch.eye(4, dtype=dtype).expand(B, 4, 4).contiguous()
    cam = Camera(view=view, proj=gb["proj"], width=W, height=H)
    gbuf = GBuffer(position=gb["position"], normal=gb["normal"], depth=gb["depth"], mask=gb["mask"],
                   face_id=torch.where(gb["mask"], 0, -1), camera=cam,
                   bary=torch.where(gb["mask"], torch.tensor([1.0, 0.0, 0.0], dtype=dtype).view(1, 3, 1, 1),
                                    torch.zeros((), dtype=dtype)))
    prev_view = torch.eye(4, dtype=dtype).expand(B, 4, 4).clone()
    prev_view[:, 0, 3] = draw(st.sampled_from([0.0, 0.05, 0.3]))
    pvp = gb["proj"] @ prev_view
    Hp, Wp = (H, W) if draw(st.booleans()) else (draw(st.integers(1, 16)), draw(st.integers(1, 16)))
    prev_depth = gb["depth"] if (Hp, Wp) == (H, W) else torch.full((B, 1, Hp, Wp), 3.0, dtype=dtype)
    kw = dict(ao=torch.rand(B, 1, H, W, generator=g, dtype=torch.float64).to(dtype),
              history=torch.rand(B, 1, Hp, Wp, generator=g, dtype=torch.float64).to(dtype) if draw(st.integers(0, 4))
              else None,
              gbuffer=gbuf,
              prev_view_proj=draw(st.sampled_from(["B44", "44", "camera"])),
              prev_depth=prev_depth, alpha=draw(st.sampled_from([0.1, 0.5, 1.0, "t0", "tB"])),
              depth_tolerance=draw(st.floats(0.01, 0.5)),
              view=view if draw(st.booleans()) else None,
              history_mode=draw(st.sampled_from(["bilinear", "nearest"])))
    kw["prev_view_proj"] = {"B44": pvp, "44": pvp[0], "camera": Camera(view=prev_view, proj=gb["proj"], width=W,
                                                                       height=H)}[kw["prev_view_proj"]]
    if isinstance(kw["alpha"], str):
        kw["alpha"] = torch.tensor(0.3, dtype=dtype) if kw["alpha"] == "t0" else torch.full((B,), 0.3, dtype=dtype)
    call = Call("temporal_accumulate", ssao_torch.temporal_accumulate, kw)
    image = ("ao", "history", "prev_depth", "gbuffer")
    targets = ["ao", "history", "prev_depth", "gbuffer", "prev_view_proj", "view", "alpha", "depth_tolerance",
               "history_mode"]
    for t in mutation_targets(draw, targets):
        if t in ("ao", "history", "prev_depth"):
            if kw[t] is None:
                kw[t] = torch.rand(B, 1, Hp, Wp, generator=g, dtype=torch.float64).to(dtype)
            kinds = TENSOR_KINDS if t == "prev_depth" else ("shape", "dtype", "extreme", "pytype")
            mutate_value(draw, call, t, group=image, kinds=kinds)
        elif t == "gbuffer":
            kind = draw(st.sampled_from(["pytype", "position_nonfinite", "position_shape", "mask_shape",
                                         "no_camera"]))
            if kind == "pytype":
                kw[t], d = mutate_pytype(draw, None)
            elif kind == "position_nonfinite":
                p, d = mutate_nonfinite(draw, gbuf.position, gbuf.mask if bool(gbuf.mask.any()) else None)
                kw[t] = Build(GBuffer, **{**gbuf.__dict__, "position": p})
            elif kind == "position_shape":
                p, d = mutate_shape(draw, gbuf.position)
                kw[t] = Build(GBuffer, **{**gbuf.__dict__, "position": p})
            elif kind == "mask_shape":
                mm, d = mutate_shape(draw, gbuf.mask)
                kw[t] = Build(GBuffer, **{**gbuf.__dict__, "mask": mm})
            else:
                kw[t], d = Build(GBuffer, **{**gbuf.__dict__, "camera": None}), "camera None"
                kw["view"] = None
                call.names.add("view")
            call.mutated(f"gbuffer: {kind} {d}", "gbuffer", "ao")
        elif t in ("prev_view_proj", "view"):
            base = kw[t] if isinstance(kw[t], torch.Tensor) else (pvp if t == "prev_view_proj" else view)
            kw[t] = base
            if draw(st.booleans()):
                kw[t] = torch.zeros_like(base)
                call.mutated(f"{t}: zero (singular) matrix", t)
            else:
                mutate_value(draw, call, t, group=("ao", "gbuffer"))
        elif t in ("alpha", "depth_tolerance"):
            kw[t], d = bad_scalar(draw, B)
            call.mutated(f"{t}: {d}", t)
        else:
            kw[t], d = bad_choice(draw)
            call.mutated(f"{t}: {d}", t)
    call.outputs = lambda out: _as_items(out[0] if isinstance(out, tuple) else out)
    for n in ("ao", "history"):
        kw[n] = grad_leaf(kw[n])
        call.grads[n] = kw[n]
    return call


def shade_with_lights(position, normal, ao, light_position, light_color, light_intensity, light_radius,
                      lights=_MISSING, **kw):
    """``shade`` with the PointLights built from its fields inside the call (so their checks are fuzzed too)."""
    if lights is _MISSING:
        lights = PointLights(light_position, light_color, light_intensity, light_radius)
    return ssao_torch.shade(position, normal, ao, lights, **kw)


def build_shade(draw) -> Call:
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    gb = planes(draw, B, H, W, dtype)
    g = _gen(draw)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64).to(dtype)
    L = draw(st.integers(1, 4))
    lp = torch.cat((4 * u(L, 2) - 2, -6 * u(L, 1)), 1)
    if draw(st.booleans()):
        lp = lp.expand(B, L, 3).contiguous()
    kw = dict(position=gb["position"], normal=gb["normal"], ao=u(B, 1, H, W) if draw(st.integers(0, 3)) else None,
              light_position=lp, light_color=u(L, 3), light_intensity=10 * u(L), light_radius=0.5 + 10 * u(L),
              albedo=u(B, 3, H, W) if draw(st.booleans()) else None,
              mask=gb["mask"] if draw(st.booleans()) else None,
              ambient=draw(st.sampled_from([0.15, 0.0, "t3"])), specular=draw(st.sampled_from([0.0, 0.5, 2.0])),
              shininess=draw(st.sampled_from([1.0, 32.0, 0.5, 128.0])), ao_blur=draw(st.sampled_from(["none", "4tap"])),
              default_albedo=draw(st.sampled_from([0.8, (0.2, 0.5, 0.9)])),
              background=draw(st.sampled_from([0.0, (0.1, 0.2, 0.3)])), chunk_size=draw(st.sampled_from([None, 1, 3])))
    if kw["ambient"] == "t3":
        kw["ambient"] = u(3)
    if kw["mask"] is None:   # all pixels covered: background pixels of the planes are at the origin
        kw["position"] = torch.where(gb["mask"], gb["position"], torch.tensor([0.0, 0.0, -1.0], dtype=dtype).view(1, 3, 1, 1))
        kw["normal"] = torch.where(gb["mask"], gb["normal"], torch.tensor([0.0, 0.0, 1.0], dtype=dtype).view(1, 3, 1, 1))
    call = Call("shade", shade_with_lights, kw)
    covered = kw["mask"] if kw["mask"] is not None else torch.ones_like(gb["mask"])
    image = ("position", "normal", "ao", "albedo", "mask", "lights", "light_position")
    light_names = {"light_position": "position", "light_color": "color", "light_intensity": "intensity",
                   "light_radius": "radius"}
    targets = ["position", "normal", "ao", "albedo", "mask", "light_position", "light_color", "light_intensity",
               "light_radius", "lights", "ambient", "specular", "shininess", "ao_blur", "default_albedo",
               "background", "chunk_size", "all_dtype"]
    for t in mutation_targets(draw, targets):
        if t in ("position", "normal", "ao", "albedo"):
            if kw[t] is None:
                kw[t] = u(B, 1 if t == "ao" else 3, H, W)
            mutate_value(draw, call, t, group=image)
        elif t == "mask":
            v, kind, d = mutate_tensor(draw, covered, kinds=("shape", "dtype", "pytype"))
            kw["mask"] = v
            call.mutated(f"mask: {d}", "mask", *(image if kind != "pytype" else ()))
        elif t in light_names:
            mutate_value(draw, call, t, group=("position", "lights"))
            call.names.update({light_names[t], "lights"})
        elif t == "lights":
            kw["lights"], d = mutate_pytype(draw, None)
            call.mutated(f"lights: {d}", "lights")
        elif t in ("ambient", "specular", "shininess"):
            kw[t], d = bad_scalar(draw, B)
            call.mutated(f"{t}: {d}", t)
        elif t in ("default_albedo", "background"):
            kw[t] = draw(st.sampled_from([math.nan, -1.0, (1.0, 2.0), "red", None, math.inf, 1e30]))
            call.mutated(f"{t}: {kw[t]!r}", t)
        elif t == "ao_blur":
            kw[t], d = bad_choice(draw)
            call.mutated(f"ao_blur: {d}", t)
        elif t == "chunk_size":
            kw[t], d = bad_int(draw)
            call.mutated(f"chunk_size: {d}", t)
        else:
            global_dtype(draw, call, ("position", "normal", "ao", "albedo", "light_position", "light_color",
                                      "light_intensity", "light_radius", "ambient"))
            call.names.update({"lights", "color", "intensity", "radius"})
    if draw(st.integers(0, 3)) == 0:
        relayout(draw, call, ("position", "normal", "ao", "albedo", "mask"))
    for n in ("position", "normal", "ao", "albedo", "ambient", "light_position", "light_color", "light_intensity",
              "light_radius"):
        kw[n] = grad_leaf(kw[n])
        call.grads[n] = kw[n]
    return call


def build_random_lights(draw) -> Call:
    kw = dict(n=draw(st.integers(1, 8)),
              bounds=draw(st.sampled_from(["list", "tensor", "mesh"])), seed=draw(st.integers(0, 1000)),
              intensity=(5.0, 12.0), radius=draw(st.sampled_from([None, (0.5, 2.0)])),
              saturation=(0.8, 1.0), margin=draw(st.sampled_from([0.0, 0.05, 0.3])),
              dtype=draw(st.sampled_from(FLOATS)))
    box = [[-1.0, 0.0, -2.0], [3.0, 2.0, 1.0]]
    kw["bounds"] = {"list": box, "tensor": torch.tensor(box),
                    "mesh": lambda: Mesh(**box_mesh(draw, torch.float32))}[kw["bounds"]]
    if callable(kw["bounds"]):
        kw["bounds"] = kw["bounds"]()
    call = Call("random_lights", ssao_torch.random_lights, kw)
    for t in mutation_targets(draw, ["n", "bounds", "seed", "intensity", "radius", "saturation", "margin", "dtype"]):
        if t in ("n", "seed"):
            kw[t], d = bad_int(draw)
        elif t == "bounds":
            b = torch.tensor(box, dtype=torch.float64)
            kind = draw(st.sampled_from(["tensor", "reversed", "point"]))
            if kind == "point":                    # documented: min <= max, so a point box is allowed
                kw[t] = torch.zeros(2, 3)
                call.notes.append("bounds: a point (min == max)")
                continue
            kw[t], d = mutate_tensor(draw, b)[::2] if kind == "tensor" else (b.flip(0), "min > max")
        elif t in ("intensity", "radius", "saturation"):
            kw[t] = draw(st.sampled_from([(math.nan, 1.0), (2.0, 1.0), (-1.0, 1.0), (0.0, math.inf), (1.0,), None,
                                          "ab", (1.0, 1e30), (1e-30, 1e-30), 3.0]))
            d = repr(kw[t])
        elif t == "margin":
            kw[t], d = bad_scalar(draw)
        else:
            kw[t] = draw(st.sampled_from([torch.float16, torch.bfloat16, torch.int64, torch.bool, None, "float32"]))
            d = repr(kw[t])
        call.mutated(f"{t}: {d}", t)
    call.outputs = lambda out: [(getattr(out, f), None) for f in ("position", "color", "intensity", "radius")]
    return call


def build_tone_map(draw) -> Call:
    dtype = draw(st.sampled_from(FLOATS))
    g = _gen(draw)
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 8)), draw(st.integers(1, 8))
    hdr = (torch.rand(B, 3, H, W, generator=g, dtype=torch.float64) * draw(st.sampled_from([1.0, 10.0, 1000.0]))).to(dtype)
    kw = dict(hdr=hdr, method=draw(st.sampled_from(["aces", "reinhard", "clamp"])),
              exposure=draw(st.sampled_from([1.0, 0.25, 4.0])))
    call = Call("tone_map", ssao_torch.tone_map, kw)
    for t in mutation_targets(draw, ["hdr", "method", "exposure"]):
        if t == "hdr":
            mutate_value(draw, call, t, kinds=("shape", "dtype", "extreme", "pytype"))
        elif t == "method":
            kw[t], d = bad_choice(draw)
            call.mutated(f"method: {d}", t)
        else:
            kw[t], d = bad_scalar(draw)
            call.mutated(f"exposure: {d}", t)
    kw["hdr"] = grad_leaf(kw["hdr"])
    call.grads["hdr"] = kw["hdr"]
    return call


def _camera_outputs(cam) -> list:
    """view, proj, eye and near_far must be finite, except ``far = +inf`` for exactly the documented
    infinite-far projection (``proj[2, 2] = -1``); never -inf or NaN."""
    items = [(cam.view, None), (cam.proj, None), (cam.eye, None)]
    if cam.is_perspective:
        near, far = cam.near_far
        inf_far = cam.proj[:, 2, 2].detach() == -1.0
        if not bool(torch.equal(far[inf_far], torch.full_like(far[inf_far], math.inf))):
            raise FuzzFailure(f"near_far: an infinite-far proj (proj[2, 2] = -1) must give far = +inf, got "
                              f"{far[inf_far].tolist()}")
        items += [(near, None), (far, ~inf_far)]           # +inf allowed only where proj[2, 2] == -1
    return items


def build_camera(draw) -> Call:
    dtype = draw(st.sampled_from(FLOATS))
    B = draw(st.integers(1, 2))
    W, H = draw(st.integers(1, 16)), draw(st.integers(1, 16))
    e, u = eyes(draw, B)
    fov = draw(st.sampled_from([30.0, 60.0, 90.0]))
    if draw(st.booleans()):
        V = look_at_view(torch.tensor(e, dtype=torch.float64), torch.zeros(B, 3, dtype=torch.float64),
                         torch.tensor(u, dtype=torch.float64)).to(dtype)
        P = perspective(torch.full((B,), fov, dtype=torch.float64), W / H, 0.05, 100.0).to(dtype)
        kw = dict(view=V if draw(st.booleans()) else V[0], proj=P if draw(st.booleans()) else P[0], width=W, height=H)
        call = Call("Camera", Camera, kw)
        for t in mutation_targets(draw, ["view", "proj", "width", "height", "all_dtype"]):
            if t == "proj":
                mutate_proj(draw, call, "proj", group=("view",))
            elif t == "view":
                if draw(st.booleans()):
                    kw["view"] = torch.zeros_like(kw["view"])
                    call.mutated("view: zero (singular)", "view")
                else:
                    mutate_value(draw, call, "view", group=("proj",))
            elif t in ("width", "height"):
                kw[t], d = bad_int(draw)
                call.mutated(f"{t}: {d}", t)
            else:
                global_dtype(draw, call, ("view", "proj"))
    else:
        form = draw(st.sampled_from(["tuple", "tensor"]))
        if B == 1 and form == "tuple":
            eye, target, up = tuple(e[0]), (0.0, 0.0, 0.0), tuple(u[0])
        else:
            eye, target, up = (torch.tensor(x, dtype=dtype) for x in (e, [[0.0, 0.0, 0.0]] * B, u))
        kw = dict(eye=eye, target=target, up=up, fov_y=fov, width=W, height=H,
                  near=draw(st.sampled_from([0.05, 0.5])), far=draw(st.sampled_from([10.0, 100.0])), dtype=dtype)
        call = Call("Camera.look_at", Camera.look_at, kw)
        for t in mutation_targets(draw, ["eye", "target", "up", "fov_y", "width", "height", "near", "far", "dtype",
                                         "eye_is_target", "up_parallel"]):
            if t in ("eye", "target", "up"):
                v, kind, d = mutate_tensor(draw, torch.as_tensor(kw[t], dtype=dtype))
                kw[t] = v
                call.mutated(f"{t}: {d}", t, *(("eye", "target", "up") if kind == "shape" else ()))
            elif t in ("fov_y", "near", "far"):
                kw[t], d = bad_scalar(draw, B)
                call.mutated(f"{t}: {d}", t)
            elif t in ("width", "height"):
                kw[t], d = bad_int(draw)
                call.mutated(f"{t}: {d}", t)
            elif t == "dtype":
                kw[t] = draw(st.sampled_from([torch.float16, torch.bfloat16, torch.int64, torch.bool, "float32"]))
                call.mutated(f"dtype: {kw[t]!r}", t)
            elif t == "eye_is_target":
                kw["target"] = kw["eye"]
                call.mutated("target == eye", "target", "eye")
            else:
                kw["up"] = kw["eye"]
                call.mutated("up parallel to the view direction", "up")
    call.outputs = _camera_outputs
    return call


def raster_call(fn, vertices, faces, vertex_normals=None, face_colors=None, mesh=_MISSING, eye=None, target=None,
                up=None, fov_y=60.0, width=8, height=8, near=0.05, far=100.0, dtype=torch.float32, view=None,
                proj=None, camera=_MISSING, **kw):
    """``fn(Mesh(...), Camera...)``: the Mesh and Camera are built inside the call so their checks are fuzzed too."""
    m = make_mesh(vertices, faces, vertex_normals, face_colors, mesh)
    c = make_camera(eye, target, up, fov_y, width, height, near, far, dtype, view, proj, camera)
    return fn(m, c, **kw)


def _raster_outputs(out) -> list:
    m = out.mask
    if isinstance(out, GBuffer):
        items = [(out.position, m), (out.normal, m), (out.depth, m), (out.bary, m)]
        if out.albedo is not None:
            items.append((out.albedo, m))
        return items
    return [(out.bary, m)]


def build_rasterize(draw) -> Call:
    fn = draw(st.sampled_from([ssao_torch.rasterize, ssao_torch.rasterize_fragments]))
    dtype = draw(st.sampled_from(FLOATS))
    B = draw(st.integers(1, 2))
    mf = box_mesh(draw, dtype, normals=draw(st.booleans()), colors=draw(st.booleans()), two=draw(st.booleans()))
    e, u = eyes(draw, B)
    kw = dict(mf, eye=e, target=(0.0, 0.0, 0.0), up=u, fov_y=draw(st.sampled_from([30.0, 60.0, 90.0])),
              width=draw(st.integers(1, 16)), height=draw(st.integers(1, 16)), near=0.05, far=100.0, dtype=dtype)
    if fn is ssao_torch.rasterize:
        kw["normals"] = "vertex" if "vertex_normals" in mf and draw(st.booleans()) else "geometric"
    if draw(st.booleans()):
        kw["chunk_size"] = draw(st.sampled_from([1024, 4096]))
    call = Call(fn.__name__, lambda **k: raster_call(fn, **k), kw)
    targets = ["vertices", "faces", "vertex_normals", "scene_scale", "eye_inside", "degenerate_faces", "mesh",
               "camera", "width", "height", "near_far", "fov_y", "view_proj", "chunk_size", "normals"]
    for t in mutation_targets(draw, targets):
        if t == "vertices":
            mutate_value(draw, call, t, group=("mesh", "camera", "faces"))
            call.names.add("mesh")
        elif t == "faces":
            kind = draw(st.sampled_from(["tensor", "out_of_range", "negative"]))
            if kind == "tensor":
                mutate_value(draw, call, t, group=("mesh", "vertices"))
            else:
                f = kw["faces"].clone()
                f[0, 0] = f.max() + 1 if kind == "out_of_range" else -1
                kw["faces"] = f
                call.mutated(f"faces: {kind}", "faces")
        elif t == "vertex_normals":
            if "vertex_normals" not in kw:
                kw["vertex_normals"] = box_mesh(draw, dtype, normals=True)["vertex_normals"]
                if kw["vertex_normals"].shape != kw["vertices"].shape:
                    kw["vertex_normals"] = _resize(kw["vertex_normals"], 0, kw["vertices"].shape[0])
            if draw(st.booleans()):
                kw["vertex_normals"] = torch.zeros_like(kw["vertices"])
                if "normals" in kw:
                    kw["normals"] = "vertex"
                call.notes.append("zero vertex_normals")        # documented fallback to the face normal
            else:
                mutate_value(draw, call, t, group=("vertices", "mesh"))
        elif t == "scene_scale":
            s = draw(st.sampled_from([1e30, 1e-30, 1e12, 1e-12]))
            kw["vertices"] = kw["vertices"] * s
            kw["eye"] = [[c * s for c in ee] for ee in kw["eye"]]
            kw["near"], kw["far"] = 0.05 * s, 100.0 * s
            call.mutated(f"scene and camera scaled by {s}", "vertices", "mesh", "eye", "near", "far", "camera")
        elif t == "eye_inside":
            kw["eye"] = [[0.01, 0.02, 0.03]] * B
            call.notes.append("eye inside the box")        # valid: the camera sees the inside
        elif t == "degenerate_faces":
            f = kw["faces"].clone()
            f[: f.shape[0] // 2, 1] = f[: f.shape[0] // 2, 0]
            kw["faces"] = f
            call.notes.append("half the faces have zero area")   # valid input
        elif t in ("mesh", "camera"):
            kw[t], d = mutate_pytype(draw, None)
            call.mutated(f"{t}: {d}", t)
        elif t in ("width", "height"):
            kw[t], d = bad_int(draw)
            call.mutated(f"{t}: {d}", t, "camera")
        elif t == "near_far":
            kw["near"], kw["far"] = draw(st.sampled_from([(1e-30, 1e30), (0.0, 1.0), (1.0, 0.5), (math.nan, 1.0),
                                                          (0.05, math.inf), (1e-30, 100.0)]))
            call.mutated(f"near, far = {kw['near']}, {kw['far']}", "near", "far", "near/far", "camera", "proj")
        elif t == "fov_y":
            kw[t], d = bad_scalar(draw, B)
            call.mutated(f"fov_y: {d}", t, "camera")
        elif t == "view_proj":
            V = look_at_view(torch.tensor(e, dtype=torch.float64), torch.zeros(B, 3, dtype=torch.float64),
                             torch.tensor(u, dtype=torch.float64)).to(dtype)
            w, h = kw["width"], kw["height"]
            ok = all(type(x) is int and 0 < x <= 16 for x in (w, h))
            P = perspective(torch.full((B,), 60.0, dtype=torch.float64), w / h if ok else 1.0, 0.05, 100.0).to(dtype)
            kw["view"], kw["proj"] = V, P
            if draw(st.booleans()):
                mutate_proj(draw, call, "proj", group=("view", "camera"))
            else:
                mutate_value(draw, call, "view", group=("proj", "camera"))
            call.names.add("camera")
        elif t == "chunk_size":
            kw[t], d = bad_int(draw)
            call.mutated(f"chunk_size: {d}", t)
        elif t == "normals":
            v = draw(st.sampled_from(["vertex", "bogus", None, 3]))
            if fn is ssao_torch.rasterize and v == "vertex" and "vertex_normals" in kw:
                continue
            kw[t] = v           # (rasterize_fragments has no such argument: a TypeError naming it)
            call.mutated(f"normals: {v!r}", t)
    call.outputs = _raster_outputs
    return call


def build_interpolate(draw) -> Call:
    mesh, cam = valid_scene(draw, maxhw=12)
    frag = ssao_torch.rasterize_fragments(mesh, cam)
    dtype = mesh.vertices.dtype
    V, B = mesh.num_vertices, cam.batch_size
    C = draw(st.integers(1, 4))
    g = _gen(draw)
    attr = torch.rand(*((B, V, C) if draw(st.booleans()) else (V, C)), generator=g, dtype=torch.float64).to(dtype)
    kw = dict(attr=attr, faces=mesh.faces, fragments=frag)
    call = Call("interpolate", ssao_torch.interpolate, kw)
    for t in mutation_targets(draw, ["attr", "faces", "fragments"]):
        if t == "attr":
            mutate_value(draw, call, t, group=("fragments", "faces"), kinds=("shape", "dtype", "extreme", "pytype"))
        elif t == "faces":
            kind = draw(st.sampled_from(["tensor", "out_of_range", "negative"]))
            if kind == "tensor":
                mutate_value(draw, call, t, group=("attr", "fragments"), kinds=("shape", "dtype", "pytype"))
            else:
                f = mesh.faces.clone()
                f[0, 0] = V if kind == "out_of_range" else -1
                kw["faces"] = f
                call.mutated(f"faces: {kind}", "faces")
        else:   # a Fragments built inside the call (its own checks are fuzzed too), or not a Fragments
            kind = draw(st.sampled_from(["pytype", "bary_shape", "face_id_range", "face_id_dtype"]))
            if kind == "pytype":
                kw[t], d = mutate_pytype(draw, None)
            elif kind == "bary_shape":
                b, d = mutate_shape(draw, frag.bary)
                kw[t] = Build(Fragments, face_id=frag.face_id, bary=b, mask=frag.mask)
            elif kind == "face_id_range":
                fid = frag.face_id.clone().reshape(-1)
                fid[0] = mesh.num_faces + 5
                kw[t], d = Build(Fragments, face_id=fid.view_as(frag.face_id), bary=frag.bary, mask=frag.mask), \
                    "face_id >= F"
            else:
                kw[t], d = Build(Fragments, face_id=frag.face_id.double(), bary=frag.bary, mask=frag.mask), \
                    "float face_id"
            call.mutated(f"fragments: {kind} {d}", "fragments", "attr")
    call.outputs = lambda out: [(out, frag.mask)]
    kw["attr"] = grad_leaf(kw["attr"])
    call.grads["attr"] = kw["attr"]
    return call


def build_reference_ao(draw) -> Call:
    mesh, cam = valid_scene(draw, maxhw=8, normals=True)
    gbuf = ssao_torch.rasterize(mesh, cam)
    B, H, W = cam.batch_size, cam.height, cam.width
    kw = dict(mesh=mesh, gbuffer=gbuf, max_distance=draw(st.sampled_from([0.3, 1.0, math.inf])),
              spp=draw(st.integers(2, 16)), seed=draw(st.integers(0, 1000)),
              return_stderr=draw(st.booleans()), normals=draw(st.sampled_from(["geometric", "shading", "gbuffer"])),
              sampler=draw(st.sampled_from(["lattice", "random"])),
              offset=draw(st.sampled_from([None, 0.0, 1e-4])), num_threads=draw(st.sampled_from([None, 1, 2])),
              progress=False)
    call = Call("reference_ao", ssao_torch.reference_ao, kw)
    targets = ["mesh", "gbuffer", "max_distance", "spp", "seed", "normals", "sampler", "offset", "camera",
               "num_threads", "chunk_rays"]
    for t in mutation_targets(draw, targets):
        if t == "mesh":
            kind = draw(st.sampled_from(["pytype", "other_mesh", "moved_mesh", "no_vertex_normals"]))
            if kind == "pytype":
                kw[t], d = mutate_pytype(draw, None)
            elif kind == "other_mesh":
                tri = Build(Mesh, vertices=torch.tensor([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
                                                        dtype=mesh.vertices.dtype), faces=torch.tensor([[0, 1, 2]]))
                kw[t], d = tri, "a different mesh (1 triangle) than the G-buffer's"
            elif kind == "moved_mesh":     # same faces, moved vertices: only a fingerprint can tell
                kw[t], d = Build(Mesh, vertices=mesh.vertices + 0.25, faces=mesh.faces,
                                 vertex_normals=mesh.vertex_normals), "the G-buffer's mesh, moved"
            else:
                kw[t], d = Build(Mesh, vertices=mesh.vertices, faces=mesh.faces), "no vertex_normals"
                if kw["normals"] != "shading":
                    continue
            call.mutated(f"mesh: {d}", "mesh", "gbuffer", "normals")
        elif t == "gbuffer":
            kind = draw(st.sampled_from(["pytype", "face_id_float", "face_id_shape", "bary_nonfinite", "mask_mismatch",
                                         "normal_nonfinite", "no_camera"]))
            f = dict(gbuf.__dict__)
            if kind == "pytype":
                kw[t], d = mutate_pytype(draw, None)
            else:
                if kind == "face_id_float":
                    f["face_id"] = gbuf.face_id.double()
                elif kind == "face_id_shape":
                    f["face_id"], _ = mutate_shape(draw, gbuf.face_id)
                elif kind == "bary_nonfinite":
                    if not bool(gbuf.mask.any()):
                        continue
                    f["bary"], _ = mutate_nonfinite(draw, gbuf.bary, gbuf.mask)
                elif kind == "mask_mismatch":
                    f["mask"] = ~gbuf.mask
                elif kind == "normal_nonfinite":
                    if not bool(gbuf.mask.any()):
                        continue
                    f["normal"], _ = mutate_nonfinite(draw, gbuf.normal, gbuf.mask)
                    kw["normals"] = "gbuffer"
                else:
                    f["camera"] = None
                    call.names.add("camera")
                kw[t], d = Build(GBuffer, **f), kind
            call.mutated(f"gbuffer: {d}", "gbuffer")
        elif t in ("max_distance", "offset"):
            kw[t], d = bad_scalar(draw, B)
            call.mutated(f"{t}: {d}", t)
        elif t in ("spp", "seed", "num_threads", "chunk_rays"):
            kw[t], d = bad_int(draw)
            if t == "num_threads" and type(kw[t]) is int and kw[t] >= HUGE:   # a pool that size is not an error
                kw[t], d = 0, "0"
            call.mutated(f"{t}: {d}", t)
        elif t in ("normals", "sampler"):
            kw[t], d = bad_choice(draw)
            call.mutated(f"{t}: {d}", t)
        else:
            kind = draw(st.sampled_from(["pytype", "size", "batch"]))
            if kind == "pytype":
                kw[t], d = mutate_pytype(draw, None)
                if kw[t] is None:
                    continue
            elif kind == "size":
                kw[t], d = Build(Camera, view=cam.view, proj=cam.proj, width=W + 1, height=H), "width + 1"
            else:
                kw[t], d = Build(Camera, view=cam.view[:1].expand(B + 1, 4, 4), proj=cam.proj[:1].expand(B + 1, 4, 4),
                                 width=W, height=H), "batch + 1"
            call.mutated(f"camera: {d}", "camera")
    return call


METRIC_FNS = ("mse", "mae", "rmse", "ssim_loss", "image_loss", "evaluate", "per_view_mae", "masked_mean")


def build_metric(draw) -> Call:
    name = draw(st.sampled_from(METRIC_FNS))
    dtype = draw(st.sampled_from(FLOATS))
    B, H, W = draw(st.integers(1, 2)), draw(st.integers(1, 16)), draw(st.integers(1, 16))
    g = _gen(draw)
    C = draw(st.integers(1, 3)) if name == "masked_mean" else 1
    pred = torch.rand(B, C, H, W, generator=g, dtype=torch.float64).to(dtype)
    target = torch.rand(B, 1, H, W, generator=g, dtype=torch.float64).to(dtype)
    if draw(st.booleans()):
        target = pred.clone()          # a perfect prediction: the loss and its gradient at 0
    mask = torch.rand(B, 1, H, W, generator=g) >= draw(st.sampled_from([0.0, 0.5, 0.9]))
    mask.view(-1)[draw(st.integers(0, mask.numel() - 1))] = True     # at least one covered pixel
    fn = getattr(metrics, name)
    if name == "masked_mean":
        kw = dict(x=pred, mask=mask)
    else:
        kw = dict(pred=pred, target=target, mask=mask)
    if name == "image_loss":
        kw = dict(name=draw(st.sampled_from(["l2", "l1", "ssim"])), **kw)
    if name == "ssim_loss":
        kw["window_size"] = draw(st.sampled_from([3, 5, 7]))
    call = Call(f"metrics.{name}", fn, kw)
    image = tuple(k for k in ("pred", "target", "x", "mask") if k in kw)
    targets = [k for k in ("pred", "target", "x") if k in kw] + ["mask", "mask_empty"] + \
        (["window_size"] if name == "ssim_loss" else []) + (["name"] if name == "image_loss" else [])
    for t in mutation_targets(draw, targets):
        if t in ("pred", "target", "x"):
            covered_only = draw(st.booleans())
            mutate_value(draw, call, t, group=image, where=mask if covered_only else None,
                         label="covered" if covered_only else "")
        elif t == "mask":
            v, kind, d = mutate_tensor(draw, mask, kinds=("shape", "dtype", "pytype"))
            kw["mask"] = v
            call.mutated(f"mask: {d}", "mask", *(image if kind != "pytype" else ()))
        elif t == "mask_empty":
            kw["mask"] = torch.zeros_like(mask)
            call.mutated("mask: all False", "mask")
        elif t == "window_size":
            kw[t], d = bad_int(draw)
            call.mutated(f"window_size: {d}", t)
        elif t == "name":
            kw[t], d = bad_choice(draw)
            call.mutated(f"name: {d}", t, "loss")
    background_nonfinite(draw, call, ("pred", "target", "x"), mask)
    for n in ("pred", "target", "x"):
        if n in kw:
            kw[n] = grad_leaf(kw[n])
            call.grads[n] = kw[n]
    return call
