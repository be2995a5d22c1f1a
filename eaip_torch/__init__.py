"""eaip_torch: Environment-adaptive Interaction Primitives (EaIPs) in PyTorch.

The method is "Environment-adaptive Interaction Primitives for Human-Robot Motor Skill
Learning": DMPs (eqs 1-4), Interaction Primitives (eqs 5-14) and their extension with
environment parameters (eqs 15-19). Importing this package loads neither Hydra nor Lightning.
"""

from .dmp import DMP, derivatives, resample
from .environment import (
    EnvironmentLikelihood,
    LinearEnvironmentLikelihood,
    MLPEnvironmentLikelihood,
    register_likelihood,
)
from .gaussian import (
    ConditionedGaussian,
    GaussianPosterior,
    condition_gaussian,
    condition_latent,
    log_marginal_likelihood,
)
from .mixture import MixtureIP, MixturePrediction, MixtureStream
from .phase import PhaseEstimate, dtw_distance, estimate_phase
from .primitives import EnvironmentAdaptiveIP, InteractionPrimitive, Prediction
from .streaming import StreamingPredictor

__version__ = "0.1.0"

__all__ = [
    "DMP",
    "ConditionedGaussian",
    "EnvironmentAdaptiveIP",
    "EnvironmentLikelihood",
    "GaussianPosterior",
    "InteractionPrimitive",
    "LinearEnvironmentLikelihood",
    "MLPEnvironmentLikelihood",
    "MixtureIP",
    "MixturePrediction",
    "MixtureStream",
    "PhaseEstimate",
    "Prediction",
    "StreamingPredictor",
    "condition_gaussian",
    "condition_latent",
    "derivatives",
    "dtw_distance",
    "estimate_phase",
    "log_marginal_likelihood",
    "register_likelihood",
    "resample",
]
