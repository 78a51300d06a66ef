"""Prototype for ``experiments/kernel_variance.py --learn-noise`` (issue 12): fit the ``(4, 4, 3)``
rotation-noise tile together with the learned kernel, without a fit-parameter feature in the library.

The tile is parametrised by 16 angles ``φ`` (one per tile entry)::

    noise[i, j] = (cos φ_ij, sin φ_ij, 0)

started from the configured tile's angles (``atan2(y, x)``: :func:`ssao_torch.ssao.ssao` normalises
each tile vector, so the start renders the configured tile up to rounding). The 16 angles are
appended to the fitter's θ (after the scalars, the kernel and the weights) by
:class:`NoiseParamSpace`, a wrapper of :class:`ssao_torch.fit.params.ParamSpace` with its interface.

:func:`fitting_noise` is a context manager that, while it is active, makes
:func:`ssao_torch.fit.optimizers.fit` (Adam/LBFGS) use that space and makes the fit's forward model
(:func:`ssao_torch.fit.model.render` / ``render_bands``) pass the decoded tile to
:func:`~ssao_torch.ssao.ssao` (it patches two module globals, restored on exit): the prototype's
way in, to measure whether fitting the tile helps before it becomes a ``[fit] params`` entry.
The fitted tile comes back in ``FitOutcome.values["noise"]`` (``4 × 4`` lists of 3 floats);
:func:`with_noise` puts a tile into a config's fixed SSAO settings (for evaluating the fitted tile, and
as the start of a second stage).
"""
from __future__ import annotations

import contextlib
import dataclasses

import torch

from ssao_torch.fit import model as _model
from ssao_torch.fit import optimizers as _optimizers
from ssao_torch.fit.params import ParamSpace

__all__ = ["NOISE_ANGLES", "encode_noise", "decode_noise", "NoiseParamSpace", "fitting_noise", "with_noise"]

#: the tile's 16 angles, one per entry
NOISE_ANGLES = 16


def encode_noise(noise) -> torch.Tensor:
    """``(4, 4, 3)`` tile → ``(16,)`` angles ``atan2(y, x)`` (float64; the z components are ignored,
    as they are 0 in every generated tile)."""
    n = torch.as_tensor(noise, dtype=torch.float64)
    if n.shape != (4, 4, 3):
        raise ValueError(f"noise: expected shape (4, 4, 3), got {tuple(n.shape)}")
    return torch.atan2(n[..., 1], n[..., 0]).reshape(-1)


def decode_noise(phi: torch.Tensor) -> torch.Tensor:
    """``(16,)`` angles → ``(4, 4, 3)`` tile ``(cos φ, sin φ, 0)`` (unit vectors; differentiable)."""
    p = phi.reshape(4, 4)
    return torch.stack((torch.cos(p), torch.sin(p), torch.zeros_like(p)), dim=-1)


@dataclasses.dataclass(frozen=True, eq=False)
class NoiseParamSpace:
    """``base``'s parameters plus the 16 noise angles (the last block of θ), started from ``noise0``."""

    base: ParamSpace
    noise0: torch.Tensor

    @property
    def fitted(self):
        return tuple(self.base.fitted) + ("noise",)

    @property
    def start(self):
        return {**self.base.start, "noise": self.noise0}

    @property
    def kernel_shape(self):
        return self.base.kernel_shape

    @property
    def scalars(self):
        return self.base.scalars

    @property
    def samples(self):
        return self.base.samples

    def layout(self) -> dict:
        lay = dict(self.base.layout())
        n = self.base.size
        lay["noise"] = slice(n, n + NOISE_ANGLES)
        return lay

    @property
    def size(self) -> int:
        return self.base.size + NOISE_ANGLES

    def theta0(self, dtype=torch.float32, device=None) -> torch.Tensor:
        return torch.cat((self.base.theta0(dtype=torch.float64), encode_noise(self.noise0))).to(dtype=dtype,
                                                                                                 device=device)

    def values(self, theta: torch.Tensor) -> dict:
        if not isinstance(theta, torch.Tensor) or theta.shape != (self.size,):
            got = tuple(theta.shape) if isinstance(theta, torch.Tensor) else type(theta).__name__
            raise ValueError(f"theta: expected shape ({self.size},) for parameters {list(self.fitted)}, got {got}")
        n = self.base.size
        out = self.base.values(theta[:n])
        out["noise"] = decode_noise(theta[n:])
        return out

    def values_float(self, theta) -> dict:
        t = torch.as_tensor(theta, dtype=torch.float64)
        return {k: float(v) if v.dim() == 0 else v.detach().cpu().tolist() for k, v in self.values(t).items()}

    @staticmethod
    def from_config(cfg) -> "NoiseParamSpace":
        return NoiseParamSpace(ParamSpace.from_config(cfg), cfg.ssao.settings.noise_tensor(dtype=torch.float64))


class _NoiseSettings(ParamSpace):
    """:class:`ParamSpace` whose :meth:`settings` also applies ``values["noise"]`` (a ``(4, 4, 3)``
    tensor) to the fixed settings; stands in for ``ParamSpace`` in :mod:`ssao_torch.fit.model`."""

    @staticmethod
    def settings(values, distance, fixed):
        s = ParamSpace.settings(values, distance, fixed)
        nz = values.get("noise")
        if nz is not None:
            s = s.replace(noise=torch.as_tensor(nz, dtype=distance.dtype, device=distance.device))
        return s


@contextlib.contextmanager
def fitting_noise(enabled: bool = True):
    """While active (and ``enabled``), :func:`ssao_torch.fit.optimizers.fit` also fits the noise
    tile (classic SSAO with Adam/LBFGS only; the configured tile is the start)."""
    if not enabled:
        yield
        return
    old_space, old_ps = _optimizers.space_from_config, _model.ParamSpace

    def space_from_config(cfg):
        if getattr(cfg.ssao, "method", "ssao") != "ssao" or cfg.fit.optimizer not in ("adam", "lbfgs"):
            raise ValueError("--learn-noise: the noise tile is fitted for classic SSAO by adam/lbfgs only")
        return NoiseParamSpace.from_config(cfg)

    _optimizers.space_from_config, _model.ParamSpace = space_from_config, _NoiseSettings
    try:
        yield
    finally:
        _optimizers.space_from_config, _model.ParamSpace = old_space, old_ps


def with_noise(cfg, noise):
    """``cfg`` with ``noise`` (``(4, 4, 3)``, nested lists or a tensor) as its explicit
    ``SSAOSettings.noise`` (float64; ``None``: ``cfg`` unchanged)."""
    if noise is None:
        return cfg
    s = cfg.ssao.settings.replace(noise=torch.as_tensor(noise, dtype=torch.float64))
    return dataclasses.replace(cfg, ssao=dataclasses.replace(cfg.ssao, settings=s))


# ------------------------------------------------------------------------------------- analysis
def paired(path, recipe: str | None = None) -> str:
    """Markdown: the ``--validate`` rows of ``path`` (a ``kernel_variance.py`` results file), per
    row-band draw ``#s<n>``: each case's validation MAE ÷ the seed-0 3-constant fit, without and
    with ``+noise`` (the same recipe and draw otherwise), the mean over the cases and its paired
    difference; then the mean, standard deviation and standard error of those differences over the
    draws, the per-case mean differences and the mean ``|Δφ|`` the fitted tiles moved from the
    start (``recipe``: the recipe without ``+noise`` and ``#s<n>``; default: the only one)."""
    import json
    import math
    import statistics as st
    from pathlib import Path

    from ssao_torch.kernel import noise_tile

    rows = [json.loads(x) for x in Path(path).read_text().splitlines() if x.strip()]
    rows = [r for r in rows if r.get("split") == "validate"]
    base = {(r["scene"], r["distance"]): r for r in rows if r["kind"] == "random" and r.get("seed") == 0}
    per: dict = {}
    for r in rows:
        if r["kind"] != "learned":
            continue
        rec, _, draw = r["recipe"].partition("#s")
        noise = rec.endswith("+noise")
        rec = rec.removesuffix("+noise")
        if recipe is not None and rec != recipe:
            continue
        per.setdefault(rec, {}).setdefault((noise, int(draw or 0)), {})[(r["scene"], r["distance"])] = r
    if len(per) != 1:
        raise ValueError(f"{path}: expected one recipe (pass recipe=), got {sorted(per)}")
    (rec, per), = per.items()
    cases = sorted(base)
    draws = sorted({d for nz, d in per if (not nz, d) in per and all(c in per[(nz, d)] for c in cases)})
    ratio = lambda r: r["mae_test"] / base[(r["scene"], r["distance"])]["mae_test"]
    head = " | ".join(f"{s} {d}" for s, d in cases)
    lines = [f"recipe `{rec}` (± `+noise`), validation MAE ÷ seed-0 3-constant fit", "",
             f"| draw | {head} | mean | +noise: {head} | mean | difference |", "|---|" + "---|" * (2 * len(cases) + 3)]
    diffs, byc, moved = [], {c: [] for c in cases}, []
    t0 = torch.atan2(*noise_tile(0, dtype=torch.float64)[..., [1, 0]].unbind(-1))
    for d in draws:
        a, b = per[(False, d)], per[(True, d)]
        ra, rb = [ratio(a[c]) for c in cases], [ratio(b[c]) for c in cases]
        diffs.append(st.mean(rb) - st.mean(ra))
        for c, x, y in zip(cases, ra, rb):
            byc[c].append(y - x)
        for c in cases:
            t = torch.tensor(b[c]["noise"], dtype=torch.float64)
            dphi = torch.remainder(torch.atan2(t[..., 1], t[..., 0]) - t0 + math.pi, 2 * math.pi) - math.pi
            moved.append(float(dphi.abs().mean()))
        lines.append(f"| {d} | " + " | ".join(f"{x:.3f}" for x in ra) + f" | {st.mean(ra):.3f} | "
                     + " | ".join(f"{x:.3f}" for x in rb) + f" | {st.mean(rb):.3f} | {diffs[-1]:+.3f} |")
    n = len(diffs)
    sd = st.stdev(diffs) if n > 1 else float("nan")
    mean = {nz: st.mean(st.mean(ratio(per[(nz, d)][c]) for c in cases) for d in draws) for nz in (False, True)}
    lines += ["", f"mean over {n} draws: without {mean[False]:.3f}, with +noise {mean[True]:.3f}; paired difference "
              f"{st.mean(diffs):+.4f} (sd {sd:.4f}, s.e. {sd / math.sqrt(n):.4f}); per case: "
              + ", ".join(f"{c[0]} {st.mean(v):+.4f}" for c, v in byc.items())
              + f"; mean |Δφ| of the fitted tiles {st.mean(moved):.3f} rad ({min(moved):.3f} … {max(moved):.3f})"]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent.parent))
    for p in sys.argv[1:]:
        print(paired(p))
        print()
