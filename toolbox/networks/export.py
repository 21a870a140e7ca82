"""The networks as CasADi Functions: the same affine layers, activations and squashing, written as native
CasADi expressions (MX, dense weight constants), with the scenario's feature map composed in.

    V(z)        = MLP(φ(z))                                          ValueNetwork      -> output "V"
    h_L(z)      = MLP(φ(z))                                          ScoreNetwork      -> output "h_L"
    π^shield(z) = low + (high − low)(tanh(MLP(φ(z))) + 1)/2          PolicyNetwork     -> output "u_e"
    π_o(z, θ*)  = low + (high − low)(tanh(MLP(φ(z), onehot(θ*))) + 1)/2   OpponentPolicyNetwork -> "u_o"

The weights enter as :class:`casadi.DM` constants (float32 weights are exact in float64), each layer is one
dense ``mtimes`` plus its bias, so the Function evaluates, differentiates and generates C code (no libtorch)
like any other CasADi Function. CasADi computes in float64: the Function equals the torch network cast to
float64 up to rounding (``tests/test_export_casadi.py``: 1e-10 on 10^4 states).

The closed-form "networks" of :class:`~toolbox.symbolic.adapters.LoweredModule` (the corridor's) already are
CasADi Functions; :func:`to_casadi` returns theirs with named inputs and outputs.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import torch
from torch import nn

from toolbox.networks.modules import MLP, OpponentPolicyNetwork, PolicyNetwork, ScoreNetwork, ValueNetwork
from toolbox.symbolic.adapters import LoweredModule

__all__ = ["to_casadi", "mlp_to_casadi", "output_name"]

_DTYPES = ("float64",)


def _check_dtype(dtype: str) -> None:
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {_DTYPES} (CasADi evaluates in float64 only), got {dtype!r}")


def _constant(tensor: torch.Tensor) -> ca.DM:
    """A weight or bias as a dense DM (exact: float32 and float64 values are float64 values)."""
    array = tensor.detach().to(device="cpu", dtype=torch.float64).numpy()
    return ca.DM(array.reshape(array.shape[0], -1) if array.ndim else array)


def _activation(layer: nn.Module, x: ca.MX) -> ca.MX:
    if isinstance(layer, nn.ReLU):
        return x * (x > 0)  # max(x, 0), with NaN kept NaN (CasADi's fmax(NaN, 0) is 0)
    if isinstance(layer, nn.Tanh):
        return ca.tanh(x)
    if isinstance(layer, nn.SiLU):
        return x / (1 + ca.exp(-x))  # x σ(x)
    raise ValueError(f"cannot export a layer of type {type(layer).__name__}; expected Linear, ReLU, Tanh or SiLU")


def _mlp_expression(mlp: MLP, x: ca.MX) -> ca.MX:
    """MLP(x) for a column x (input_dim × 1): dense W x + b per Linear, the activations in between."""
    for layer in mlp.layers:
        if isinstance(layer, nn.Linear):
            x = ca.mtimes(_constant(layer.weight), x) + _constant(layer.bias)
        else:
            x = _activation(layer, x)
    return x


def mlp_to_casadi(mlp: MLP, *, dtype: str = "float64", name: str = "mlp") -> ca.Function:
    """A bare :class:`~toolbox.networks.MLP` as a CasADi Function ``x (input_dim) -> y (output_dim)``.

    Args:
        mlp: the MLP (e.g. ``network.body``).
        dtype: "float64" (CasADi's only numeric type).
        name: the Function's name.

    Returns:
        The Function, input "x", output "y".

    Raises:
        TypeError: if ``mlp`` is not an MLP.
        ValueError: on another dtype, or a layer that is not Linear / ReLU / Tanh / SiLU.
    """
    _check_dtype(dtype)
    if not isinstance(mlp, MLP):
        raise TypeError(f"mlp must be a toolbox.networks.MLP, got {type(mlp).__name__}")
    x = ca.MX.sym("x", mlp.input_layer.in_features)
    return ca.Function(name, [x], [_mlp_expression(mlp, x)], ["x"], ["y"], {"cse": True})


def output_name(network: Any) -> str:
    """The name of the output of ``to_casadi(network)``: "V", "h_L", "u_e" (a policy) or "u_o" (an opponent)."""
    if isinstance(network, OpponentPolicyNetwork):
        return "u_o"
    if isinstance(network, PolicyNetwork):
        return "u_e"
    if isinstance(network, ScoreNetwork):
        return "h_L"
    if isinstance(network, ValueNetwork):
        return "V"
    if isinstance(network, LoweredModule):
        return network.function.name_out(0)
    raise TypeError(f"cannot export a {type(network).__name__}; expected a ValueNetwork, ScoreNetwork, "
                    "PolicyNetwork, OpponentPolicyNetwork or a LoweredModule (closed form)")


def _head(network, phi: ca.MX, true_type: ca.MX | None) -> ca.MX:
    """The output from the features φ (and θ* for an opponent), as the network's forward computes it."""
    spec = network.spec
    if isinstance(network, OpponentPolicyNetwork):
        assert true_type is not None
        onehot = ca.vertcat(*[true_type == k for k in range(spec.n_types)])  # one_hot(θ*)
        raw = _mlp_expression(network.body, ca.vertcat(phi, onehot))
        # θ* outside {0, …, n_types − 1} (torch.one_hot raises): NaN instead of an action
        valid = ca.sum1(onehot) == 1
        raw = raw + ca.if_else(valid, 0, ca.DM.nan())
    else:
        raw = _mlp_expression(network.body, phi)
    if isinstance(network, PolicyNetwork):
        low, high = _constant(network.low), _constant(network.high)
        return low + (high - low) * (ca.tanh(raw) + 1.0) / 2.0  # PolicyNetwork.squash
    return raw[0]


def _feature_input_dim(network) -> int:
    spec = network.spec
    return spec.input_dim - spec.n_types if isinstance(network, OpponentPolicyNetwork) else spec.input_dim


def to_casadi(network: Any, *, dtype: str = "float64", features: bool = True, name: str | None = None
              ) -> ca.Function:
    """The network as a CasADi Function equal to its torch forward (in float64).

    Args:
        network: a :class:`~toolbox.networks.ValueNetwork` (V), :class:`~toolbox.networks.ScoreNetwork` (h_L),
            :class:`~toolbox.networks.PolicyNetwork` (π^shield), :class:`~toolbox.networks.OpponentPolicyNetwork`
            (the adversary), or a :class:`~toolbox.symbolic.adapters.LoweredModule` (a closed form, returned as
            its own Function).
        dtype: "float64" (CasADi's only numeric type); compare against the torch network cast to float64.
        features: True: the input is the state z (n_z) and the feature map φ (``network.casadi_features``) is
            composed in; False: the input is the feature vector φ ("features", ``spec.input_dim`` minus the
            one-hot for an opponent), i.e. the MLP with its squashing alone.
        name: the Function's name (default ``"<kind>_network"``).

    Returns:
        The Function: inputs ("z" or "features") and, for an opponent, "true_type" (the joint type index θ*,
        a scalar; outside 0…n_types−1 the output is NaN); output "V" / "h_L" (scalar), "u_e" or "u_o" (the
        action, m × 1).

    Raises:
        TypeError: if ``network`` is of another type.
        ValueError: on another dtype, a network whose feature map is not a lowered CasADi Function (a torch
            feature map cannot be exported), or a feature Function of the wrong shape.
    """
    _check_dtype(dtype)
    out = output_name(network)
    if isinstance(network, LoweredModule):
        if not features:
            raise ValueError("a closed-form LoweredModule has no feature map to leave out; use features=True")
        f = network.function
        z = ca.MX.sym("z", f.size_in(0))
        return ca.Function(name or f.name(), [z], f.call([z]), ["z"], [out])
    spec = network.spec
    d = _feature_input_dim(network)
    true_type = ca.MX.sym("true_type") if isinstance(network, OpponentPolicyNetwork) else None
    extra = [true_type] if true_type is not None else []
    extra_names = ["true_type"] if true_type is not None else []
    default_name = f"{spec.kind}_network"
    if not features:
        phi = ca.MX.sym("features", d)
        return ca.Function(name or default_name + "_head", [phi, *extra], [_head(network, phi, true_type)],
                           ["features", *extra_names], [out], {"cse": True})
    phi_function = network.casadi_features
    if phi_function is None:
        raise ValueError(f"cannot export {network.describe()}: its feature map "
                         f"({type(network.feature_map).__name__}) is not a lowered CasADi Function, so "
                         "network.casadi_features is None; build the network on a scenario's feature Function "
                         "(e.g. scenario.feature_function(name)), or export the head with features=False")
    if phi_function.n_in() != 1 or phi_function.n_out() < 1:
        raise ValueError(f"the feature Function {phi_function.name()} must take one input (z), got "
                         f"{phi_function.n_in()} inputs and {phi_function.n_out()} outputs")
    if phi_function.numel_out(0) != d:
        raise ValueError(f"the feature Function {phi_function.name()} returns {phi_function.numel_out(0)} "
                         f"features, the network's MLP reads {d}")
    z = ca.MX.sym("z", phi_function.numel_in(0))
    (phi,) = phi_function.call([z])[:1]
    return ca.Function(name or default_name, [z, *extra], [_head(network, ca.vec(phi), true_type)],
                       ["z", *extra_names], [out], {"cse": True})
