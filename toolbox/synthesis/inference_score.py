"""The inference-score classifier h_L (paper Sec. 4.2): predicts from z_0 whether inference will hold.

Labels come from closed-loop rollouts: 1 iff u_o,t ∈ Û(z_t) for every t ∈ [0, T]. The data is drawn
from its own named streams (`toolbox.streams`), disjoint from any calibration set.

The optional label cache is keyed by `label_cache_key`: a SHA-256 of everything that made the labels
(seed, N, shard size, the scenario's declaration fingerprint, the filter's description and network hashes,
the opponent's hash, and a hash of the labelling code). A cache made by anything else is relabelled,
never reused; an edit of the scenario's dynamics, margin or prior is one.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from toolbox.streams import generator, torch_seed
from toolbox.networks.artifacts import network_hash
from toolbox.networks.modules import NetworkSpec, ScoreNetwork
from toolbox.rollout.closed_loop import rollout
from toolbox.scenarios.base import InitialStates, InteractionScenario
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.keys import scenario_identity

__all__ = ["InferenceScoreSettings", "label_inference", "train_inference_score", "classification_report",
           "label_cache_key"]

# Packages whose code decides a label (the closed loop and everything below it), hashed into the cache key.
_LABELLING_PACKAGES = ("symbolic", "dynamics", "belief", "scenarios", "networks", "filters", "rollout")


@dataclass(frozen=True)
class InferenceScoreSettings:
    """Settings of :func:`train_inference_score`.

    Attributes:
        n_train: labelled initial states for training.
        n_test: held-out labelled initial states for the reported rates.
        width, depth: the classifier's MLP.
        epochs: passes over the training set.
        batch_size: minibatch size.
        learning_rate: Adam step size.
        shard_size: rollouts per batch when labelling.
        seed: seeds the data streams (distinct from calibration seeds by construction).
        features: the scenario feature set h_L reads.
        validation_fraction: share of the training states held out to choose the decision threshold.
        rejection_per_failure: the threshold rejects the validation states with the highest predicted
            failure probability, as many as this multiple of the validation inference-failure rate (the
            paper's classifier rejected about twice its failure rate). A plain 0.5 threshold rejects
            nothing when failures are rare and weakly predictable.
    """

    n_train: int = 30000
    n_test: int = 10000
    width: int = 128
    depth: int = 3
    epochs: int = 30
    batch_size: int = 1024
    learning_rate: float = 1e-3
    shard_size: int = 5000
    seed: int = 0
    validation_fraction: float = 0.2
    features: str = "inference_features"
    rejection_per_failure: float = 1.5


def label_inference(scenario: InteractionScenario, safety_filter, opponent, initial: InitialStates,
                    *, shard_size: int = 5000, progress: bool = True) -> torch.Tensor:
    """(N,) bool: inference held along the whole closed-loop rollout from each z_0."""
    from tqdm.auto import tqdm

    labels = []
    with tqdm(total=len(initial), desc="labelling h_L data", unit="traj", disable=not progress) as bar:
        for start in range(0, len(initial), shard_size):
            part = initial.subset(slice(start, start + shard_size))
            result = rollout(scenario, safety_filter, opponent, part)
            labels.append(~result.inference_failed)
            bar.update(len(part))
    return torch.cat(labels)


def _labelling_code_hash() -> str:
    """SHA-256 of the source files that decide a label: the layers up to the rollouts, and this module."""
    root = Path(__file__).resolve().parent.parent
    files = sorted(p for package in _LABELLING_PACKAGES for p in (root / package).rglob("*.py"))
    digest = hashlib.sha256()
    for path in [*files, Path(__file__).resolve()]:
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _module_identity(module) -> dict:
    if module is None:
        return {"kind": "none"}
    identity = {"kind": type(module).__name__}
    if hasattr(module, "describe"):
        identity["describe"] = str(module.describe())
    if isinstance(module, torch.nn.Module):
        identity["hash"] = network_hash(module)
    return identity


def label_cache_key(scenario: InteractionScenario, safety_filter, opponent,
                    settings: "InferenceScoreSettings") -> tuple[str, dict]:
    """The key of a label cache: (SHA-256 hex, the JSON-able description it hashes).

    Everything that made the labels enters it: the seed and sizes of the labelled sets, the shard
    size, the scenario (name, declaration fingerprint, horizon, dtype), the filter (description, level,
    and the hashes of its value and fallback networks), the opponent (its network hash), and the hash of
    the labelling code (`_LABELLING_PACKAGES` and this module).

    Args:
        scenario: the system the rollouts run in.
        safety_filter: the filter in the loop (or None).
        opponent: the opponent policy.
        settings: the h_L settings (seed, n_train, n_test, shard_size are used).

    Raises:
        ValueError: the scenario's declaration fingerprint cannot be computed
            (:func:`~toolbox.synthesis.keys.scenario_fingerprint`).
    """
    description = {
        "labelling_code": _labelling_code_hash(),
        "seed": int(settings.seed), "n_train": int(settings.n_train), "n_test": int(settings.n_test),
        "shard_size": int(settings.shard_size),
        "scenario": {**scenario_identity(scenario), "horizon": int(scenario.horizon), "dtype": str(scenario.dtype)},
        "filter": None if safety_filter is None else {
            "describe": str(safety_filter.describe()) if hasattr(safety_filter, "describe") else
            type(safety_filter).__name__,
            "level": getattr(safety_filter, "level", None),
            "value": _module_identity(getattr(safety_filter, "value", None)),
            "fallback": _module_identity(getattr(safety_filter, "fallback", None))},
        "opponent": _module_identity(opponent),
    }
    text = json.dumps(description, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest(), description


def classification_report(scores: torch.Tensor, held: torch.Tensor) -> dict:
    """Rejection rate P(h_L < 0), misclassification rate, and the failure rate kept inside {h_L ≥ 0}."""
    accept = scores >= 0
    return {
        "rejection_rate": float((~accept).float().mean()),
        "misclassification_rate": float((accept != held).float().mean()),
        "inference_failure_rate": float((~held).float().mean()),
        "inference_failure_rate_in_trusted_region": float((~held[accept]).float().mean()) if bool(accept.any())
        else float("nan"),
        "n": int(held.numel()),
    }


def train_inference_score(scenario: InteractionScenario, safety_filter, opponent,
                          settings: InferenceScoreSettings = InferenceScoreSettings(), *, progress: bool = True,
                          log: Callable[[str], None] = print, label_cache=None) -> tuple[ScoreNetwork, dict]:
    """Label rollouts, fit h_L with a logistic loss, choose its threshold on a validation split, and
    report rates on the held-out test set. ``label_cache`` (a .safetensors path) keeps the labels.

    The feature set is looked up (and evaluated once) before any rollout is labelled, so a scenario without
    it fails in a second, not after the labelling.

    Raises:
        ValueError: a scenario without the training capability or without ``settings.features``.
    """
    from tqdm.auto import tqdm

    feat = require(scenario, Trainable, purpose="train_inference_score").feature_function(settings.features)
    in_dim = int(feat(torch.zeros(1, scenario.state_dim, dtype=scenario.dtype)).shape[-1])
    torch.manual_seed(torch_seed(settings.seed, "inference_init"))
    start = time.perf_counter()
    train = scenario.sample_initial_states(settings.n_train, generator(settings.seed, "inference_train"))
    test = scenario.sample_initial_states(settings.n_test, generator(settings.seed, "inference_test"))
    y_train_test = _cached_labels(label_cache, scenario, safety_filter, opponent, settings, log)
    if y_train_test is None:
        y_train = label_inference(scenario, safety_filter, opponent, train, shard_size=settings.shard_size,
                                  progress=progress)
        y_test = label_inference(scenario, safety_filter, opponent, test, shard_size=settings.shard_size,
                                 progress=progress)
        if label_cache is not None:
            _save_labels(label_cache, y_train, y_test, scenario, safety_filter, opponent, settings)
    else:
        y_train, y_test = y_train_test
    spec = NetworkSpec(kind="score", features=settings.features, input_dim=in_dim, output_dim=1,
                       width=settings.width, depth=settings.depth)
    net = ScoreNetwork(spec, feat)
    n_val = int(round(settings.validation_fraction * settings.n_train))
    n_fit = settings.n_train - n_val
    with torch.no_grad():
        x_all = feat(train.states)
    x_train, x_val = x_all[:n_fit], x_all[n_fit:]
    y_fit, y_val = y_train[:n_fit], y_train[n_fit:]
    opt = torch.optim.Adam(net.body.parameters(), lr=settings.learning_rate)
    gen = torch.Generator().manual_seed(torch_seed(settings.seed, "inference_torch"))
    target = y_fit.to(x_train.dtype)
    steps = max(1, n_fit // settings.batch_size)
    for _ in tqdm(range(settings.epochs), desc="fitting h_L", disable=not progress):
        perm = torch.randperm(n_fit, generator=gen)
        for s in range(steps):
            idx = perm[s * settings.batch_size:(s + 1) * settings.batch_size]
            logits = net.body(x_train[idx])[:, 0]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, target[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    net.eval().requires_grad_(False)
    with torch.no_grad():
        # threshold: reject the validation states with the highest predicted failure probability, as many as
        # rejection_per_failure × the validation failure rate; h_L = logit − τ, folded into the last bias
        logits_val = net.body(x_val)[:, 0]
        fail_rate = float((~y_val).float().mean()) if n_val else 0.0
        reject = min(0.5, settings.rejection_per_failure * fail_rate)
        tau = float(torch.quantile(logits_val, reject)) if n_val and reject > 0 else 0.0
        net.body.output_layer.bias.sub_(tau)
        report = {"test": classification_report(net(test.states), y_test),
                  "validation": classification_report(net(train.states[n_fit:]), y_val),
                  "fit": classification_report(net(train.states[:n_fit]), y_fit),
                  "threshold_logit": tau, "target_rejection_rate": reject,
                  "wall_time_s": round(time.perf_counter() - start, 1)}
    log(f"h_L: {report['test']}")
    return net, report


def _cached_labels(label_cache, scenario, safety_filter, opponent, settings, log):
    """The cached (train, test) labels if the cache exists and its key matches, else None (logged)."""
    if label_cache is None or not Path(label_cache).exists():
        return None
    from safetensors import safe_open
    from safetensors.torch import load_file

    key, description = label_cache_key(scenario, safety_filter, opponent, settings)
    with safe_open(str(label_cache), framework="pt") as f:
        saved_key = (f.metadata() or {}).get("label_cache_key")
        saved_description = json.loads((f.metadata() or {}).get("label_cache_description", "null"))
    if saved_key != key:
        changed = sorted(k for k in description if not isinstance(saved_description, dict)
                         or saved_description.get(k) != json.loads(json.dumps(description[k], default=str)))
        log(f"label cache {label_cache} was made by other inputs (differs in: {', '.join(changed) or 'key'}); "
            f"relabelling")
        return None
    saved = load_file(str(label_cache))
    y_train, y_test = saved["train"].bool(), saved["test"].bool()
    if len(y_train) != settings.n_train or len(y_test) != settings.n_test:  # guarded by the key; never trusted
        raise ValueError(f"label cache {label_cache} holds {len(y_train)}/{len(y_test)} labels, expected "
                         f"{settings.n_train}/{settings.n_test}")
    return y_train, y_test


def _save_labels(label_cache, y_train, y_test, scenario, safety_filter, opponent, settings) -> None:
    from safetensors.torch import save_file

    key, description = label_cache_key(scenario, safety_filter, opponent, settings)
    Path(label_cache).parent.mkdir(parents=True, exist_ok=True)
    save_file({"train": y_train.to(torch.uint8), "test": y_test.to(torch.uint8)}, str(label_cache),
              metadata={"label_cache_key": key,
                        "label_cache_description": json.dumps(description, sort_keys=True, default=str)})
