"""Settings of the learned model, its losses and its training (frozen dataclasses).

One docstring per field; the command line (``madg train``), JSON config files and the
Python API are all built from these. Defaults are the ones chosen by experiment and
recorded in ``docs/model.md``; the loss weights are the paper's (Sec. V).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import tyro

from madg.errors import InvalidValueError, MadgError


def _flag(name: str) -> Any:
    """A short extra command-line name of a field (``madg train --dynamics known`` for
    ``--model.dynamics known``)."""
    return tyro.conf.arg(aliases=(name,))


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _accepts(t: Any, value: Any) -> bool:
    """Whether ``value`` is of the settings type ``t`` (a Literal, a scalar, a union of
    them, a dataclass); int is accepted where float is asked for, bool never as a
    number."""
    origin = typing.get_origin(t)
    if origin is Literal:
        return value in typing.get_args(t)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(a, value) for a in typing.get_args(t))
    if t is type(None):
        return value is None
    if t is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if t is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    return isinstance(value, t) if isinstance(t, type) else True


def _describe(t: Any) -> str:
    """The settings type ``t`` in words: "one of 'a', 'b'", "float", "bool or 'auto'"."""
    origin = typing.get_origin(t)
    if origin is Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(t)))
    if origin in (typing.Union, types.UnionType):
        parts = []
        for a in typing.get_args(t):
            if typing.get_origin(a) is Literal:
                parts += [repr(v) for v in typing.get_args(a)]
            else:
                parts.append("None" if a is type(None) else getattr(a, "__name__", str(a)))
        return " or ".join(parts)
    return getattr(t, "__name__", str(t))


def check_types(obj: Any, prefix: str = "") -> None:
    """InvalidValueError naming the first field of the settings dataclass ``obj`` whose
    value is not of its declared type (a choice not offered, a string for a number),
    as a config file can give."""
    for f in fields(obj):
        cls: type = type(obj)
        t, value = _hints(cls)[f.name], getattr(obj, f.name)
        if not _accepts(t, value):
            raise InvalidValueError(f"{prefix}{f.name} must be {_describe(t)}, got {value!r}")
        # No setting of training is meaningful as NaN or infinity. (A MadgError, not a
        # ValueError: tyro would catch that inside a nested config and print a box.)
        if isinstance(value, float) and not math.isfinite(value):
            raise MadgError(f"{prefix}{f.name} must be a finite number, got {value}")


Activation = Literal["silu", "softplus", "tanh", "relu"]
EmbeddingOwner = Literal["auto", "episode", "identity", "index"]


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the policy, cost and dynamics networks and of the embeddings."""

    policy: Annotated[Literal["joint", "ego"], _flag("--policy")] = "ego"
    """PolicyNet variant: "joint" maps the joint state and every embedding to every
    control (the paper's Fig. 1, fixed N); "ego" is one network shared by all agents
    (ego state and embedding, the others relative to it pooled), for any N."""
    policy_hidden: int = 128
    """Width of the policy's hidden layers."""
    policy_layers: int = 2
    """Number of hidden layers of the policy."""
    pooling: Literal["mean", "max", "attention"] = "mean"
    """How the ego variants (policy, pooled cost context) combine the other agents."""
    cost_hidden: int = 64
    """Width of CostNet's hidden layers."""
    cost_layers: int = 2
    """Number of hidden layers of CostNet (>= 1)."""
    cost_form: Literal["quadratic", "mlp"] = "quadratic"
    """CostNet's form: a learned quadratic in the ego control (state- and
    embedding-dependent minimiser and curvature) plus a bounded smooth residual, or a
    plain smooth MLP of all inputs (see madg.learn.networks.CostNet)."""
    cost_residual: float = 0.0
    """Bound A of the quadratic form's non-quadratic residual (0: none, the default: a
    residual lets the curvature at the policy's control go negative, which the entropy
    term then exploits)."""
    cost_control_prior: float = 0.0
    """CostNet adds this times 1/2 ||u||^2 (controls in units of the data's standard
    deviation); useful for the "mlp" form (an initially convex cost)."""
    cost_context: Literal["joint", "pooled"] = "joint"
    """CostNet's view of the others: the whole joint state (the paper, fixed N) or the
    others relative to the ego agent, pooled (any N)."""
    dynamics: Annotated[Literal["learned", "known"], _flag("--dynamics")] = "learned"
    """"learned": DynamicsNet; "known": the data's dynamics model from madg.game
    (double_integrator or unicycle) instead, no parameters."""
    dynamics_hidden: int = 128
    """Width of DynamicsNet's hidden layers."""
    dynamics_layers: int = 2
    """Number of hidden layers of DynamicsNet."""
    dynamics_residual: bool = True
    """DynamicsNet predicts the normalised state increment (True) or the next state."""
    activation: Activation = "silu"
    """Activation of the policy and dynamics networks."""
    cost_activation: Activation = "silu"
    """Activation of CostNet; must be smooth ("relu" has a zero control Hessian and is
    only offered to reproduce the paper's prototype)."""
    layer_norm: bool = False
    """LayerNorm after each hidden layer of the policy and dynamics networks."""
    embedding_dim: int = 8
    """Size of each agent's private cost embedding."""
    embedding: Annotated[EmbeddingOwner, _flag("--embedding")] = "auto"
    """What an embedding belongs to: each agent of each training episode ("episode"),
    each agent identity of the data's agent_ids ("identity"), each agent index shared
    by all episodes ("index", the paper's prototype); "auto": identity when the data
    has agent_ids, else episode."""
    control_dim: Annotated[int | None, _flag("--control-dim")] = None
    """Control size when the data has no controls and unknown dynamics (latent controls
    of the DynamicsNet; None: 2, one per planar position coordinate); otherwise taken
    from the data."""

    def __post_init__(self) -> None:
        check_types(self, "model.")
        if self.control_dim is not None and self.control_dim < 1:
            raise InvalidValueError(f"model.control_dim must be >= 1, got {self.control_dim}")
        for name in ("policy_hidden", "cost_hidden", "dynamics_hidden", "embedding_dim"):
            if getattr(self, name) < 1:
                raise MadgError(f"model.{name} must be >= 1, got {getattr(self, name)}")
        if self.cost_layers < 1:
            raise MadgError(f"model.cost_layers must be >= 1, got {self.cost_layers}")
        if self.policy_layers < 0 or self.dynamics_layers < 0:
            raise MadgError("model.policy_layers and model.dynamics_layers must be >= 0")


@dataclass(frozen=True)
class LossConfig:
    """Weights and options of the loss terms (total = sum of weight * term)."""

    dynamics: Annotated[float, _flag("--w-dynamics")] = 1.0
    """Weight of the dynamics loss (paper: 1.0)."""
    entropy: Annotated[float, _flag("--w-entropy")] = 0.1
    """Weight of the ECE entropy term, the log-determinant of CostNet's control Hessian
    (paper: 0.1). entropy / ece is the ECE temperature tau."""
    ece: Annotated[float, _flag("--w-ece")] = 0.1
    """Weight of the ECE cost term (paper: 0.1)."""
    acceleration: Annotated[float, _flag("--w-acceleration")] = 0.1
    """Weight of the acceleration loss (paper: 0.1)."""
    embedding: Annotated[float, _flag("--w-embedding")] = 0.1
    """Weight of the embedding loss (||e|| - 1)^2 (paper: 0.1)."""
    correction: float = 1.0
    """Weight (as a multiple of ``ece``) of the Laplace correction term: with 1 the ECE
    terms plus the correction are the importance-sampled negative log-likelihood of
    the demonstrations (guided cost learning with the policy's ECE Gaussian as the
    sampler), so the cost cannot fall away from the data unseen; 0 gives the paper's
    pure Laplace ECE loss."""
    correction_samples: int = 8
    """Samples per agent and step of the correction's importance sampler."""
    correction_scale: float = 1.5
    """The sampler's standard deviation as a multiple of the Laplace one (wider
    proposals see more of the cost)."""
    logdet: Annotated[Literal["diagonal", "exact"], _flag("--logdet")] = "diagonal"
    """log det of the Hessian: sum of the log diagonal (fast, the paper's) or of the log
    eigenvalues (exact)."""
    hessian_floor: float = 1e-3
    """Curvatures (normalised control units) are passed through floor*softplus(h/floor)
    before the log, so a non-convex CostNet gets a finite, convexifying gradient."""
    hessian_max: float = 1e4
    """Curvatures above this are clipped in the log-determinant (bounds the entropy
    term when demonstrations are noise-free)."""
    newton_radius: float = 3.0
    """Trust region (normalised control units: data standard deviations) of the Newton
    step that estimates the cost's minimiser from the policy's control."""
    rollout_steps: Annotated[int, _flag("--rollout-steps")] = 1
    """Length L of the windows: the dynamics loss compares an L-step rollout of policy
    and dynamics with the data (1: one-step prediction)."""
    recorded_dynamics: bool = True
    """Also train DynamicsNet on the recorded controls (when the data has them)."""

    def __post_init__(self) -> None:
        check_types(self, "loss.")
        for name in ("dynamics", "entropy", "ece", "acceleration", "embedding"):
            if getattr(self, name) < 0:
                raise MadgError(f"loss.{name} weight must be >= 0, got {getattr(self, name)}")
        if self.rollout_steps < 1:
            raise MadgError(f"loss.rollout_steps must be >= 1, got {self.rollout_steps}")
        if self.correction < 0 or self.correction_samples < 1 or self.correction_scale <= 0:
            raise MadgError("need loss.correction >= 0, correction_samples >= 1, "
                            "correction_scale > 0")
        if not 0 < self.hessian_floor < self.hessian_max:
            raise MadgError("need 0 < loss.hessian_floor < loss.hessian_max")

    @property
    def weights(self) -> dict[str, float]:
        """The weight of each term, by term name."""
        w = {k: float(getattr(self, k)) for k in TERMS if k != "correction"}
        w["correction"] = float(self.ece * self.correction)
        return w


#: Names of the loss terms: the paper's (Sec. III), then the Laplace correction.
TERMS = ("dynamics", "acceleration", "embedding", "ece", "entropy", "correction")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written to the run's settings.json)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    """The networks."""
    loss: LossConfig = field(default_factory=LossConfig)
    """The loss terms."""
    epochs: int = 100
    """Most passes over the training windows (the cosine schedule spans them)."""
    batch_size: int = 512
    """Windows per optimiser step (the global batch under DDP)."""
    optimizer: Literal["adamw", "adam"] = "adamw"
    """Optimiser of networks and embeddings."""
    lr: float = 3e-3
    """Peak learning rate."""
    embedding_lr: float = 10.0
    """Learning rate of the embedding table as a multiple of lr (each row only gets a
    gradient from its own episode's windows, a small share of each batch)."""
    weight_decay: float = 1e-4
    """AdamW weight decay of the network weights (not biases, not embeddings)."""
    schedule: Literal["cosine", "constant"] = "cosine"
    """Learning-rate schedule: linear warm-up then cosine decay to lr * lr_final over
    all epochs, or constant."""
    warmup_epochs: float = 1.0
    """Linear warm-up length in epochs (cosine schedule)."""
    lr_final: float = 0.05
    """Final learning rate as a fraction of lr (cosine schedule)."""
    grad_clip: float = 1.0
    """Clip the global gradient norm to this (0: off)."""
    patience: int = 20
    """Stop after this many epochs without a validation improvement (0: never)."""
    min_delta: float = 1e-3
    """Relative improvement of the validation metric that counts."""
    early_stopping_metric: str = "val_ade"
    """Validation column that selects the best checkpoint and drives early stopping
    (val_ade: rollout error of held-out agents after adaptation; or val_total,
    val_dynamics, ...)."""
    val_observed: int = 10
    """Validation protocol: steps k of each validation episode observed; the embeddings
    of agents not seen in training are fitted on them, the losses and the rollout
    error (val_ade, val_fde) are measured on the rest."""
    val_every: int = 1
    """Validate every this many epochs (and after the last); patience still counts
    epochs. The study's data-size variants, whose epochs are scaled up to match the
    gradient steps of the full data, validate as often in gradient steps as the full
    run (validation costs as much on any training size)."""
    val_adapt_steps: int = 50
    """Adam steps fitting the validation embeddings each epoch (from the mean embedding,
    as for new agents at test time)."""
    val_adapt_lr: float = 0.05
    """Learning rate of the validation embeddings."""
    adapt_terms: Literal["all", "prediction"] = "all"
    """Loss new agents' embeddings are fitted with (validation, Fig. 5, ``madg adapt``):
    the training loss ("all") or its prediction terms only (no ECE terms)."""
    seed: int = 0
    """Seed of initialisation and batch order (same seed, same numbers)."""
    device: str = "cpu"
    """Training device ("cpu", "cuda", "cuda:1", ...)."""
    dtype: Literal["float32", "float64"] = "float32"
    """Parameter and data precision."""
    figure_episodes: int = 4
    """Held-out episodes written to predictions.pt for Fig. 5."""

    def __post_init__(self) -> None:
        check_types(self)
        if self.epochs < 1:
            raise MadgError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise MadgError(f"batch_size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            raise MadgError(f"lr must be > 0, got {self.lr}")
        if self.val_observed < 1:
            raise MadgError(f"val_observed must be >= 1, got {self.val_observed}")
        if self.val_every < 1:
            raise MadgError(f"val_every must be >= 1, got {self.val_every}")
        if self.patience < 0 or self.val_adapt_steps < 0 or self.grad_clip < 0:
            raise MadgError("patience, val_adapt_steps and grad_clip must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Rebuild from :meth:`to_dict` output (unknown keys are an error)."""
        return _from_dict(cls, data)


T = TypeVar("T")


def _from_dict(cls: type[T], data: Mapping[str, Any]) -> T:
    known = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise MadgError(f"unknown {cls.__name__} settings: {', '.join(unknown)}")
    kw: dict[str, Any] = {}
    for k, v in data.items():
        sub = {"model": ModelConfig, "loss": LossConfig}.get(k) if cls is TrainConfig else None
        kw[k] = _from_dict(sub, v) if sub is not None and isinstance(v, Mapping) else v
    try:
        return cls(**kw)
    except TypeError as e:
        raise MadgError(f"bad {cls.__name__} settings: {e}") from e


def merge(config: TrainConfig, overrides: Mapping[str, Any]) -> TrainConfig:
    """``config`` with ``overrides`` applied; nested ``model`` / ``loss`` dicts update
    only the keys they name."""
    top = dict(overrides)
    model = top.pop("model", None)
    loss = top.pop("loss", None)
    out = _from_dict(TrainConfig, {**_shallow(config), **top})
    if model:
        out = replace(out, model=_from_dict(ModelConfig, {**_shallow(config.model), **model}))
    if loss:
        out = replace(out, loss=_from_dict(LossConfig, {**_shallow(config.loss), **loss}))
    return out


def _shallow(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


def load_config_file(path: Path) -> dict[str, Any]:
    """A JSON file of settings overrides (see :func:`merge`)."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise
    except (OSError, ValueError) as e:
        raise MadgError(f"cannot read config {path}: {e}") from e
    if not isinstance(data, dict):
        raise MadgError(f"config {path} must hold a JSON object")
    return data
