"""The paper's comparison architectures as VSimbaSAC policies (Figure 2; appendix "Metric analysis"): DrQ-v2's
networks and IMPALA's encoder with DrQ-v2's predictors, trained by the same SAC as V-Simba."""

from sb3_vsimba.baselines.drqv2 import DrQv2Actor, DrQv2Encoder, DrQv2Policy, DrQv2QNetworks
from sb3_vsimba.baselines.impala import ImpalaEncoder, ImpalaPolicy

__all__ = [
    "DrQv2Actor",
    "DrQv2Encoder",
    "DrQv2Policy",
    "DrQv2QNetworks",
    "ImpalaEncoder",
    "ImpalaPolicy",
]
