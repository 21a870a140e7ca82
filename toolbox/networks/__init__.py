"""Networks over symbolic features, and weights-only artifacts with metadata."""

from toolbox.networks.artifacts import ARTIFACT_ROOT, artifact_metadata, load_artifact, load_network, save_network
from toolbox.networks.bounds import mlp_interval, network_interval, supports_interval
from toolbox.networks.export import mlp_to_casadi, to_casadi
from toolbox.networks.modules import (
    BLOCK_ROWS,
    MLP,
    NetworkSpec,
    OpponentPolicyNetwork,
    PolicyNetwork,
    ScoreNetwork,
    ValueNetwork,
    build_network,
)

__all__ = ["ARTIFACT_ROOT", "BLOCK_ROWS", "artifact_metadata", "load_artifact", "load_network", "save_network", "MLP",
           "NetworkSpec", "OpponentPolicyNetwork", "PolicyNetwork", "ScoreNetwork", "ValueNetwork", "build_network",
           "mlp_interval", "network_interval", "supports_interval", "to_casadi", "mlp_to_casadi"]
