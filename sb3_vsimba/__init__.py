"""sb3-vsimba: V-Simba (a stable, efficient pixel-based SAC) for Stable-Baselines3."""

from sb3_vsimba.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, VSimbaPolicy
from sb3_vsimba.torch_layers import SimbaStateExtractor, VSimbaCombinedExtractor, VSimbaEncoder
from sb3_vsimba.version import __version__
from sb3_vsimba.vsimba_sac import VSimbaSAC

__all__ = [
    "CnnPolicy",
    "MlpPolicy",
    "MultiInputPolicy",
    "SimbaStateExtractor",
    "VSimbaCombinedExtractor",
    "VSimbaEncoder",
    "VSimbaPolicy",
    "VSimbaSAC",
    "__version__",
]
