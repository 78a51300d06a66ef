"""ssao_torch: differentiable screen-space ambient occlusion in PyTorch.

Pipeline (data flows one way): :mod:`~ssao_torch.scenes`/:mod:`~ssao_torch.mesh` +
:mod:`~ssao_torch.camera` → :mod:`~ssao_torch.raster` (G-buffer) → :mod:`~ssao_torch.ssao` →
:mod:`~ssao_torch.blur` → :mod:`~ssao_torch.shading`; :mod:`~ssao_torch.reference` ray-traces the
ground truth that :mod:`~ssao_torch.fit` tunes SSAO against. Conventions: :mod:`~ssao_torch.conventions`.
"""
from .camera import Camera
from .gbuffer import GBuffer
from .mesh import Mesh, ground_plane, load_mesh, merge_meshes
from .scenes import Scene, bundled_scenes, load_scene

__all__ = [
    "Camera",
    "GBuffer",
    "Mesh",
    "load_mesh",
    "ground_plane",
    "merge_meshes",
    "Scene",
    "load_scene",
    "bundled_scenes",
]
__version__ = "0.1.0"
