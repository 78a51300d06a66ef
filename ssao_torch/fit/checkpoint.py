"""``checkpoint.pt``: the fit's resumable state, plain data and tensors only.

Written atomically (:func:`save_checkpoint`); loaded with ``torch.load(weights_only=True)`` and
checked (format version, config fingerprint, fields) before use (:func:`load_checkpoint`):
anything else is a :class:`CheckpointError`.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from types import MappingProxyType

import torch

from .._io import atomic_write
from .config import ExperimentConfig
from .params import ParamSpace

__all__ = ["CheckpointError", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "save_checkpoint", "load_checkpoint",
           "fit_fingerprint"]

log = logging.getLogger("ssao_torch.fit")


class CheckpointError(ValueError):
    """A ``checkpoint.pt`` that cannot be resumed from: unreadable (truncated, empty, not a torch
    file), holding Python objects other than tensors/numbers/strings/lists/dicts (refused
    unexecuted), not an ssao_torch fit checkpoint, another format version, another config, or
    malformed fields. The message is one line naming the file and what is wrong."""


#: ``checkpoint.pt`` identification: ``{"format": CHECKPOINT_FORMAT, "format_version":
#: CHECKPOINT_VERSION, "fingerprint": ..., ...}``, plain data and tensors only (loaded with
#: ``torch.load(weights_only=True)``). Version 1 (no ``format`` key) was loaded with
#: ``weights_only=False`` and is refused.
CHECKPOINT_FORMAT = "ssao_torch.fit.checkpoint"
CHECKPOINT_VERSION = 2


def save_checkpoint(path: Path | None, state: dict) -> None:
    if path is None:
        return
    state = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **state}
    atomic_write(path, lambda p: torch.save(state, p))


def fit_fingerprint(cfg: ExperimentConfig) -> dict:
    d = cfg.to_dict()
    d.pop("name", None)
    d["fit"].pop("checkpoint_every", None)
    if d["fit"].get("residual_dtype") == "auto":  # the default: checkpoints from before the key resume
        d["fit"].pop("residual_dtype")
    if d["fit"].get("pixel_fraction") == 1.0:  # likewise
        d["fit"].pop("pixel_fraction")
    if d["fit"].get("kernel_reg") == 0.0:  # likewise
        d["fit"].pop("kernel_reg")
    # no effect on the other optimisers; "unit" is LM as before the key existed (those checkpoints resume)
    if d["fit"].get("optimizer") != "levenberg_marquardt" or d["fit"].get("lm_damping") == "unit":
        d["fit"].pop("lm_damping", None)
    return d


def _one_line(exc: BaseException, limit: int = 160) -> str:
    text = " ".join(str(exc).split())
    if "Weights only load failed" in text:  # torch's restricted unpickler said no
        i = text.find("Unsupported global")
        if i >= 0:
            what = text[i:].split(" was not an allowed global")[0]
            return f"it holds a Python object other than tensors and plain data ({what}), refused without unpickling it"
        i = text.find("WeightsUnpickler error:")
        j = text.find(" Check the documentation", i)
        text = "unpickling error: " + (text[i + 23:j].strip() if i >= 0 and j > i else "not a pickle")
        return text if len(text) <= limit else text[: limit - 1] + "…"
    text = text.split(". ")[0]  # the first sentence
    text = f"{type(exc).__name__}: {text}" if text else f"{type(exc).__name__}: empty or truncated file"
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_theta(v, n: int, finite: bool = True) -> bool:
    return isinstance(v, list) and len(v) == n and all(_is_num(x) and (math.isfinite(x) or not finite) for x in v)


_HISTORY_KEYS = MappingProxyType({"eval": _is_int, "time_s": _is_num, "loss": _is_num, "tau": _is_num,
                 "kind": lambda v: isinstance(v, str), "step": _is_int})


def load_checkpoint(path: Path, cfg: ExperimentConfig, space: ParamSpace | None = None) -> dict | None:
    """The state in ``path`` if it is a checkpoint of this config, ``None`` if there is none.

    The file is loaded with ``torch.load(weights_only=True)`` (tensors and plain data only: a
    pickled class or function is refused *before* anything in it runs), then checked in this
    order before any other field is used: a dict, ``format``/``format_version``, the config
    fingerprint, the field types. Anything wrong raises :class:`CheckpointError`.
    """
    space = space or ParamSpace.from_config(cfg)
    if not path.exists():
        log.info("no checkpoint at %s: starting from scratch", path)
        return None

    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"checkpoint {path}: {what}")

    if not path.is_file():
        raise bad("expected a file, got a folder")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, empty, garbage, pickled objects, ...
        raise bad(f"not a readable fit checkpoint ({_one_line(e)}); delete it or resume=False") from None
    if not isinstance(state, dict):
        raise bad(f"expected a dict, got {type(state).__name__}; not a fit checkpoint")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise bad(f"not an ssao_torch fit checkpoint of format version {CHECKPOINT_VERSION} (old format or another "
                  f"file: no format {CHECKPOINT_FORMAT!r}); delete it or resume=False")
    if state.get("format_version") != CHECKPOINT_VERSION:
        raise bad(f"format version {state.get('format_version')!r}, expected {CHECKPOINT_VERSION}; delete it or "
                  f"resume=False")
    if state.get("fingerprint") != fit_fingerprint(cfg):
        raise bad("was written by a different config; use another RUN_DIR or resume=False")
    P = space.size
    if not _is_theta(state.get("theta"), P):
        raise bad(f"field 'theta': expected a list of {P} finite numbers")
    if not _is_int(state.get("step")) or state["step"] < 0:
        raise bad("field 'step': expected an int >= 0")
    if not _is_num(state.get("wall_time_s", 0.0)) or not state.get("wall_time_s", 0.0) >= 0:
        raise bad("field 'wall_time_s': expected a number >= 0")
    hist = state.get("history")
    if not isinstance(hist, list):
        raise bad("field 'history': expected a list")
    for i, h in enumerate(hist):
        if (not isinstance(h, dict) or not _is_theta(h.get("theta"), P, finite=False)
                or not all(k in h and ok(h[k]) for k, ok in _HISTORY_KEYS.items())):
            raise bad(f"field 'history[{i}]': expected a dict with {sorted(_HISTORY_KEYS) + ['theta']}")
    msgs = state.get("messages", [])
    if not isinstance(msgs, list) or not all(isinstance(m, dict) for m in msgs):
        raise bad("field 'messages': expected a list of dicts")
    adam = state.get("adam_state")
    if adam is not None:
        try:  # the structure Adam.load_state_dict accepts, with (P,) moments
            torch.optim.Adam([torch.nn.Parameter(torch.zeros(P, dtype=torch.float64))]).load_state_dict(adam)
            for st in adam["state"].values():
                if any(st[k].shape != (P,) for k in ("exp_avg", "exp_avg_sq")):
                    raise ValueError(f"moments of shape {tuple(st['exp_avg'].shape)}, expected ({P},)")
        except Exception as e:
            raise bad(f"field 'adam_state': not an Adam state for {P} parameters ({_one_line(e)})") from None
    log.info("resuming from %s (step %s, %d evaluations)", path, state["step"], len(hist))
    return state
