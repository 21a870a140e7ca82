"""Value, policy and classifier networks over symbolic features of the information state."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable, cast

import torch
from torch import nn

from toolbox.symbolic.adapters import casadi_function

__all__ = ["BLOCK_ROWS", "NetworkSpec", "MLP", "ValueNetwork", "PolicyNetwork", "OpponentPolicyNetwork",
           "ScoreNetwork", "build_network"]

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}

BLOCK_ROWS = 256
"""Rows of the canonical blocks in which every `MLP` is evaluated (see `MLP.forward`).

A BLAS matrix product may round a row differently depending on how many rows it is multiplied with
(measured: 1-ulp differences of V between a batch of 2999 rows and sub-batches of the same rows). Run
through blocks of exactly this many rows, a row's value no longer depends on the batch it came in, so
certificates are bit-identical for any shard size, worker count and executor (``tests/test_determinism.py``).
256 rows cost about the same as one large product on large batches (``benchmarks/bench_blocks.py``)."""


@dataclass(frozen=True)
class NetworkSpec:
    """What a shipped network is: enough to rebuild it before loading its weights.

    Attributes:
        kind: "value" | "policy" | "opponent_policy" | "score".
        features: name of the scenario's feature Function the network reads (e.g. "belief_features").
        input_dim: size of the feature vector (plus n_types for "opponent_policy").
        output_dim: 1 for value and score, the control dimension for policies.
        width: hidden width.
        depth: number of hidden layers.
        activation: "relu" | "tanh" | "silu".
        action_low: lower corner of the action box (policies only).
        action_high: upper corner of the action box (policies only).
        n_types: number of joint types (opponent policies only).
    """

    kind: str
    features: str
    input_dim: int
    output_dim: int
    width: int = 128
    depth: int = 3
    activation: str = "relu"
    action_low: tuple[float, ...] = ()
    action_high: tuple[float, ...] = ()
    n_types: int = 0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in ("value", "policy", "opponent_policy", "score"):
            raise ValueError(f"kind must be value|policy|opponent_policy|score, got {self.kind!r}")
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}")
        if self.width <= 0 or self.depth <= 0:
            raise ValueError("width and depth must be positive")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkSpec":
        d = dict(d)
        d["action_low"] = tuple(d.get("action_low", ()))
        d["action_high"] = tuple(d.get("action_high", ()))
        return cls(**d)


class MLP(nn.Module):
    """Fully connected network: input → (width, activation) × depth → output, evaluated in canonical row blocks.

    Args:
        input_dim: size of the input.
        output_dim: size of the output.
        width: hidden width.
        depth: number of hidden layers.
        activation: "relu" | "tanh" | "silu".
        block_rows: rows per canonical block (default `BLOCK_ROWS`); ``None`` multiplies the whole batch at
            once, which is not bit-reproducible across batch sizes.

    Attributes:
        block_rows: as above; may be changed on a built network (e.g. ``None`` to benchmark against).
    """

    def __init__(self, input_dim: int, output_dim: int, width: int, depth: int, activation: str = "relu",
                 block_rows: int | None = BLOCK_ROWS):
        super().__init__()
        layers: list[nn.Module] = []
        d = input_dim
        for _ in range(depth):
            layers += [nn.Linear(d, width), _ACTIVATIONS[activation]()]
            d = width
        layers.append(nn.Linear(d, output_dim))
        self.layers = nn.Sequential(*layers)
        if block_rows is not None and (isinstance(block_rows, bool) or not isinstance(block_rows, int)
                                       or block_rows <= 0):
            raise ValueError(f"block_rows must be a positive integer or None, got {block_rows!r}")
        self.block_rows = block_rows

    @property
    def input_layer(self) -> nn.Linear:
        """The first affine layer (``layers[0]``); its weight's dtype is the network's."""
        return cast(nn.Linear, self.layers[0])  # built as a Linear in __init__ (Sequential indexes as Module)

    @property
    def output_layer(self) -> nn.Linear:
        """The last affine layer (``layers[-1]``)."""
        return cast(nn.Linear, self.layers[-1])

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the weights (of the first layer)."""
        return self.input_layer.weight.dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(…, input_dim) -> (…, output_dim), each row bit-identical whatever the batch it is in.

        The rows are copied, row-major, into ⌈B / block_rows⌉ blocks of exactly ``block_rows`` rows (the last
        one padded with zeros), each block goes through the layers on its own, and the padding is dropped.
        Every matrix product therefore has the same shape and memory layout, whatever B and the input's
        strides. Gradients flow through as usual.
        """
        rows = getattr(self, "block_rows", BLOCK_ROWS)  # networks pickled before block_rows existed
        if rows is None:
            return self.layers(x)
        lead, width = x.shape[:-1], x.shape[-1]
        n = lead.numel()
        if n == 0:
            return self.layers(x)
        blocks = -(-n // rows)
        buffer = x.new_zeros(blocks * rows, width)
        buffer[:n] = x.reshape(n, width)
        out = torch.cat([self.layers(buffer[i * rows:(i + 1) * rows]) for i in range(blocks)])
        return out[:n].reshape(*lead, out.shape[-1])


    def few_rows(self, x: torch.Tensor) -> torch.Tensor:
        """``self.layers(x)`` for a few rows, with ``Linear`` layers and activations called as functions.

        This skips ``nn.Module``'s per-call overhead (tens of µs per call at one row). It does not use
        the canonical blocks of :meth:`forward`, so a row may differ from :meth:`forward`'s by rounding.
        The one-state fast path (:mod:`toolbox.filters.online`) uses it. Layers of another type are
        called as modules.
        """
        plan = self.__dict__.get("_few_rows_plan")
        if plan is None or plan[0] is not self.layers:  # built once per layer stack
            steps = tuple(layer if type(layer) is nn.Linear else _ACTIVATION_FUNCTIONS.get(type(layer), layer)
                          for layer in self.layers)
            plan = (self.layers, steps)
            self.__dict__["_few_rows_plan"] = plan
        for step in plan[1]:
            x = torch.nn.functional.linear(x, step.weight, step.bias) if type(step) is nn.Linear else step(x)
        return x


_ACTIVATION_FUNCTIONS: dict[type, Callable[[torch.Tensor], torch.Tensor]] = {
    nn.ReLU: torch.relu, nn.Tanh: torch.tanh, nn.SiLU: torch.nn.functional.silu}


class _FeatureNetwork(nn.Module):
    body: "MLP"
    _features: Callable[[torch.Tensor], torch.Tensor]

    def __init__(self, spec: NetworkSpec, features: Callable[[torch.Tensor], torch.Tensor]):
        super().__init__()
        self.spec = spec
        self._features = features
        self.body = MLP(spec.input_dim, spec.output_dim, spec.width, spec.depth, spec.activation)

    def features(self, states: torch.Tensor) -> torch.Tensor:
        return self._features(states)

    @property
    def feature_map(self) -> Callable[[torch.Tensor], torch.Tensor]:
        """φ, the feature callable the network reads (to build another network on the same features)."""
        return self._features

    @property
    def casadi_features(self):
        """The CasADi Function behind φ when φ is a lowered CasADi Function (the scenarios' feature maps),
        else None; the one-state fast path (:mod:`toolbox.filters.online`) evaluates it in CasADi."""
        return casadi_function(self._features)

    def describe(self) -> str:
        s = self.spec
        return f"{s.kind} MLP {s.depth}×{s.width} {s.activation} on {s.features}"


class ValueNetwork(_FeatureNetwork):
    """V(z): (…, n) -> (…). V ≥ δ is the learned safe set Ω_δ."""

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.head(self._features(states)).to(states.dtype)

    def head(self, features: torch.Tensor) -> torch.Tensor:
        """V from precomputed features φ(z): (…, input_dim) -> (…), in the network's dtype (value iteration
        assembles φ from parts, :mod:`toolbox.symbolic.separable`)."""
        return self.body(features.to(self.body.dtype))[..., 0]

    def head_from_parts(self, pair: torch.Tensor, opponent: torch.Tensor, separable) -> torch.Tensor:
        """V from φ given in the two parts of ``separable`` (:class:`~toolbox.symbolic.separable.SeparableFeatures`):
        ``pair`` (P, I, d_p) per (opponent candidate, ego candidate) and ``opponent`` (P, d_o) once per
        opponent candidate. Returns (P, I) in the network's dtype.

        The parts are concatenated as they come and the first layer's columns are permuted to match, so φ is
        never reordered; the rows run through the layers in blocks of ``body.block_rows``. Equal to
        :meth:`head` on the assembled φ up to float rounding (the first layer sums in another order), so
        value iteration uses it and the certified filters do not.
        """
        first = self.body.input_layer
        dtype = first.weight.dtype
        P, I = pair.shape[:2]
        x = torch.cat([pair.to(dtype), opponent.to(dtype)[:, None, :].expand(-1, I, -1)], dim=-1).reshape(P * I, -1)
        weight = first.weight.index_select(1, separable.order.to(first.weight.device))
        rows = self.body.block_rows or max(P * I, 1)
        rest = self.body.layers[1:]
        out = [rest(torch.nn.functional.linear(x[i:i + rows], weight, first.bias)) for i in range(0, P * I, rows)]
        return (torch.cat(out) if out else x.new_zeros(0, 1))[..., 0].reshape(P, I)


class ScoreNetwork(_FeatureNetwork):
    """h_L(z): a logit, ≥ 0 where inference is predicted to hold (paper Sec. 4.2)."""

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return self.body(self._features(states).to(self.body.dtype))[..., 0].to(states.dtype)


class PolicyNetwork(_FeatureNetwork):
    """π(z): actions squashed into the box [action_low, action_high]."""

    low: torch.Tensor  # buffers (register_buffer), declared for type checkers
    high: torch.Tensor

    def __init__(self, spec: NetworkSpec, features):
        super().__init__(spec, features)
        self.register_buffer("low", torch.tensor(spec.action_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(spec.action_high, dtype=torch.float32))

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        return self.low + (self.high - self.low) * (torch.tanh(raw) + 1.0) / 2.0

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        raw = self.body(self._features(states).to(self.low.dtype))
        return self.squash(raw).to(states.dtype)


class OpponentPolicyNetwork(PolicyNetwork):
    """π_o(z, θ*): the opponent's action from the information state and its one-hot true type."""

    # it takes the true types too: an opponent policy is not called where a PolicyNetwork is, but it shares
    # the squashed MLP (and pickled networks keep the class hierarchy)
    def forward(self, states: torch.Tensor, true_types: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        onehot = torch.nn.functional.one_hot(true_types.long(), self.spec.n_types).to(self.low.dtype)
        raw = self.body(torch.cat([self._features(states).to(self.low.dtype), onehot], dim=-1))
        return self.squash(raw).to(states.dtype)


def build_network(spec: NetworkSpec, features: Callable[[torch.Tensor], torch.Tensor]) -> nn.Module:
    """The module for ``spec``, reading ``features(states)``."""
    cls = {"value": ValueNetwork, "policy": PolicyNetwork, "opponent_policy": OpponentPolicyNetwork,
           "score": ScoreNetwork}[spec.kind]
    return cls(spec, features)
