"""The fitting side: tune SSAO's radius, bias, power (optionally strength, the kernel and per-sample
weights) or GTAO's settings to the ray-traced reference.

One concept per module:

* :mod:`~ssao_torch.fit.config` — the experiment config (TOML, strictly validated): :func:`load_config`;
* :mod:`~ssao_torch.fit.dataset` — training/test views (G-buffers + cached references);
* :mod:`~ssao_torch.fit.params` — the parametrisation ``θ`` ↔ relative settings (incl. a learned
  kernel and per-sample weights), the baseline; :mod:`~ssao_torch.fit.gtao_params` the same for GTAO;
* :mod:`~ssao_torch.fit.model` — the forward model: :func:`render`, :func:`objective`, :func:`residual`;
* :mod:`~ssao_torch.fit.optimizers` — :func:`fit`: the run state :class:`FitRun` with Adam, LBFGS and
  the optimistix solvers (through :mod:`~ssao_torch.fit.bridge`, compiled once per :class:`BridgeCache`);
* :mod:`~ssao_torch.fit.evaluation` — hard-algorithm metrics and loss traces;
* :mod:`~ssao_torch.fit.checkpoint` — ``checkpoint.pt``;
* :mod:`~ssao_torch.fit.run` — :func:`run_fit`: the whole pipeline into a run folder;
* :mod:`~ssao_torch.fit.distributed` — torchrun/torch.distributed: sharded views, the sharded
  objective (rank 0 drives, the other ranks serve), the sharded reference fill;
* :mod:`~ssao_torch.fit.report` — panels, loss curve, ``report.md``;
* :mod:`~ssao_torch.fit.metrics` — masked losses and metrics;
* :mod:`~ssao_torch.fit.bridge` — torch residual → JAX → optimistix (imported on use: needs jax).
"""
from .checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, CheckpointError
from .config import (BRIDGE_OPTIMIZERS, OPTIMIZERS, TORCH_OPTIMIZERS, ExperimentConfig, config_from_dict,
                     load_config)
from .dataset import Dataset, InMemoryViews, StreamedViews, ViewSet, build_dataset, build_views, plan_views
from .distributed import DistContext, DistributedSetupError, ShardedObjective, fill_reference_cache, init_distributed
from .gtao_params import GTAOParamSpace
from .evaluation import evaluate_params, hard_loss_trace, time_to_within
from .model import L1_DELTA, apply_blur, fixed_settings, objective, render, residual
from .optimizers import BridgeCache, FitOutcome, FitRun, fit, tau_at, tau_stages
from .params import INIT_GRID, PARAM_NAMES, THETA_MAX, ParamSpace, baseline_params, decode_params, encode_params
from .run import RUN_FILES, FitResult, RunFolderError, run_fit

__all__ = [
    # config and data
    "ExperimentConfig", "load_config", "config_from_dict", "OPTIMIZERS", "TORCH_OPTIMIZERS", "BRIDGE_OPTIMIZERS",
    "Dataset", "ViewSet", "build_dataset", "plan_views", "build_views", "StreamedViews", "InMemoryViews",
    # many processes (torchrun)
    "DistContext", "DistributedSetupError", "ShardedObjective", "fill_reference_cache", "init_distributed",
    # parametrisation and model
    "PARAM_NAMES", "INIT_GRID", "THETA_MAX", "baseline_params", "encode_params", "decode_params", "ParamSpace",
    "GTAOParamSpace",
    "L1_DELTA", "apply_blur", "fixed_settings", "render", "objective", "residual",
    # optimisation
    "tau_at", "tau_stages", "FitOutcome", "FitRun", "BridgeCache", "fit",
    "CheckpointError", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION",
    # evaluation and the run
    "evaluate_params", "hard_loss_trace", "time_to_within", "FitResult", "RunFolderError", "RUN_FILES", "run_fit",
]
