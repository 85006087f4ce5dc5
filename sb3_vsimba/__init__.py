"""sb3-vsimba: V-Simba (a stable, efficient pixel-based SAC) for Stable-Baselines3.

Importing the package registers the ``vsimba/...`` environment ids (see ``sb3_vsimba.envs.PAPER_TASKS``).
"""

from sb3_vsimba import envs
from sb3_vsimba.buffers import FrameStackReplayBuffer
from sb3_vsimba.callbacks import DiagnosticsCallback, VSimbaEvalCallback
from sb3_vsimba.checkpoints import ResumableCheckpointCallback, load_checkpoint, resume
from sb3_vsimba.env_util import VSimbaEnv, heuristic_discount, make_vsimba_env
from sb3_vsimba.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, VSimbaPolicy
from sb3_vsimba.torch_layers import SimbaStateExtractor, VSimbaCombinedExtractor, VSimbaEncoder
from sb3_vsimba.vec_env import VecPaddedFrameStack, VecPixelObservation, VecReturnScaling
from sb3_vsimba.version import __version__
from sb3_vsimba.vsimba_sac import VSimbaSAC

__all__ = [
    "CnnPolicy",
    "DiagnosticsCallback",
    "FrameStackReplayBuffer",
    "MlpPolicy",
    "MultiInputPolicy",
    "ResumableCheckpointCallback",
    "SimbaStateExtractor",
    "VSimbaCombinedExtractor",
    "VSimbaEncoder",
    "VSimbaEnv",
    "VSimbaEvalCallback",
    "VSimbaPolicy",
    "VSimbaSAC",
    "VecPaddedFrameStack",
    "VecPixelObservation",
    "VecReturnScaling",
    "__version__",
    "envs",
    "heuristic_discount",
    "load_checkpoint",
    "make_vsimba_env",
    "resume",
]
