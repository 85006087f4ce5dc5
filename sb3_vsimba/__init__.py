"""sb3-vsimba: V-Simba (a stable, efficient pixel-based SAC) for Stable-Baselines3."""

from sb3_vsimba.version import __version__

__all__ = ["__version__"]
