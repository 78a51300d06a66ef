"""ssao_torch: differentiable screen-space ambient occlusion in PyTorch.

Pipeline (data flows one way): :mod:`~ssao_torch.scenes`/:mod:`~ssao_torch.mesh` +
:mod:`~ssao_torch.camera` (+ :mod:`~ssao_torch.guard`) → :mod:`~ssao_torch.raster` (G-buffer) →
:mod:`~ssao_torch.ssao` or :mod:`~ssao_torch.gtao` (:mod:`~ssao_torch.raymarch`: the yardstick) →
:mod:`~ssao_torch.blur` → :mod:`~ssao_torch.shading`; :mod:`~ssao_torch.reference` ray-traces the
ground truth that the :mod:`~ssao_torch.fit` package tunes SSAO against. Conventions: :mod:`~ssao_torch.conventions`.

Note: ``ssao_torch.ssao`` and ``ssao_torch.gtao`` are the functions; the modules are
``importlib.import_module("ssao_torch.ssao")`` (and ``…gtao``)
(``from ssao_torch.ssao import ...`` works as usual).
"""
from .blur import (BilateralBlur, Blur4Tap, BoxBlur4x4, TemporalAccumulation, bilateral_blur, blur_4tap,
                   box_blur_4x4, temporal_accumulate)
from .camera import Camera
from .gbuffer import GBuffer
from .fit import ExperimentConfig, FitResult, load_config, run_fit
from .gtao import GTAO, GTAOSettings, gtao
from .guard import GuardBand, guard_band, with_guard_band
from .kernel import KERNEL_PATTERNS, hemisphere_kernel, make_kernel, noise_tile, pattern_kernel, sphere_kernel
from .mesh import Mesh, ground_plane, load_mesh, merge_meshes
from .raster import Fragments, Rasterizer, interpolate, rasterize, rasterize_fragments
from .images import write_reference_outputs
from .reference import ReferenceAO, make_tracer, reference_ao
from .scenes import Scene, bundled_scenes, load_scene
from .shading import BlinnPhongShading, PointLights, random_lights, render_shaded_frame, shade, tone_map
from .settings import SSAOSettings
from .ssao import SSAO, position_from_depth, ssao
from .raymarch import RaymarchSettings, raymarch_ao
from .cache import cached_reference_ao

__all__ = [
    # scene input
    "Camera", "Mesh", "load_mesh", "ground_plane", "merge_meshes", "Scene", "load_scene", "bundled_scenes",
    # rasterization
    "GBuffer", "Fragments", "rasterize", "rasterize_fragments", "interpolate", "Rasterizer",
    # SSAO
    "ssao", "SSAO", "SSAOSettings", "hemisphere_kernel", "sphere_kernel", "make_kernel", "pattern_kernel",
    "KERNEL_PATTERNS", "noise_tile", "position_from_depth",
    # GTAO (XeGTAO's main pass), the guard band, the ray-marched yardstick
    "gtao", "GTAO", "GTAOSettings", "guard_band", "with_guard_band", "GuardBand", "raymarch_ao", "RaymarchSettings",
    # ray-traced reference
    "reference_ao", "ReferenceAO", "make_tracer", "cached_reference_ao", "write_reference_outputs",
    # fitting
    "load_config", "ExperimentConfig", "run_fit", "FitResult",
    # blur
    "blur_4tap", "box_blur_4x4", "bilateral_blur", "temporal_accumulate",
    "Blur4Tap", "BoxBlur4x4", "BilateralBlur", "TemporalAccumulation",
    # shading
    "PointLights", "random_lights", "shade", "render_shaded_frame", "tone_map", "BlinnPhongShading",
]
__version__ = "0.1.0"
