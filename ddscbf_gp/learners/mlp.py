"""The paper's baseline learner: an MLP fitted to the Δ estimates by mean-squared error.

The paper (§IV) states a network with hidden layers 100 and 30, MSE and 500 epochs; it does not
state the activation, optimiser settings or batch size. Our choices (documented in ``fit_info``):
**ReLU** activations (the common default; ``activation="tanh"`` is available), **Adam** with
lr = 1e-3, **minibatches of 32** (Keras' default batch size) reshuffled every epoch with a seeded
``torch.Generator``, inputs and targets standardised by their mean and SD, float64, and
PyTorch's default ``nn.Linear`` initialisation law (U(±1/√fan_in) for weights and biases) drawn
from the seeded generator — so the same seed gives bit-identical models. The MLP has no
uncertainty: ``predict`` returns ``Prediction(mean, sd=None)``.
"""

from __future__ import annotations

import math
import time

import torch
from torch import Tensor, nn

from ..errors import ConfigError, ModelError
from ..provenance import plain
from .base import (
    FILE_VERSION,
    Prediction,
    check_hash,
    check_model_version,
    check_query,
    data_hash,
    fit_threads,
    load_dict,
    save_atomic,
    validate_training_data,
)

__all__ = ["MLPModel", "fit_mlp", "ACTIVATIONS"]

ACTIVATIONS = ("relu", "tanh")
_FORMAT_MLP = "ddscbf_gp.MLPModel"


def _build_net(n: int, hidden: tuple[int, ...], activation: str) -> nn.Sequential:
    """The network with PyTorch's default init, drawn inside ``fork_rng`` (the global RNG is left
    untouched; :func:`_init_net` then re-draws every parameter from the seeded generator)."""
    act = nn.ReLU if activation == "relu" else nn.Tanh
    layers: list[nn.Module] = []
    width = n
    with torch.random.fork_rng(devices=[]):
        for h in hidden:
            layers += [nn.Linear(width, h, dtype=torch.float64), act()]
            width = h
        layers.append(nn.Linear(width, 1, dtype=torch.float64))
    return nn.Sequential(*layers)


def _init_net(net: nn.Sequential, gen: torch.Generator) -> None:
    """PyTorch's default Linear law, U(−1/√fan_in, 1/√fan_in) for weight and bias, from ``gen``."""
    with torch.no_grad():
        for m in net:
            if isinstance(m, nn.Linear):
                bound = 1.0 / math.sqrt(m.in_features)
                m.weight.uniform_(-bound, bound, generator=gen)
                m.bias.uniform_(-bound, bound, generator=gen)


class MLPModel:
    """A fitted MLP (use :func:`fit_mlp`). ``predict(x (B, n)) -> Prediction(mean (B,), sd=None)``;
    ``mean(x)`` is differentiable. Attributes: ``n``, ``N``, ``hidden``, ``activation``,
    ``data_hash``, ``fit_seconds``, ``fit_info``."""

    is_sparse = False

    def __init__(
        self,
        *,
        net,
        n,
        N,
        hidden,
        activation,
        x_mean,
        x_scale,
        y_mean,
        y_scale,
        data_hash,
        fit_seconds,
        fit_info,
    ):
        self._net = net
        self.n, self.N = int(n), int(N)
        self.hidden, self.activation = tuple(int(h) for h in hidden), activation
        self.x_mean, self.x_scale = x_mean, x_scale
        self.y_mean, self.y_scale = float(y_mean), float(y_scale)
        self.data_hash = data_hash
        self.fit_seconds = float(fit_seconds)
        self.fit_info = dict(fit_info)
        for p in self._net.parameters():
            p.requires_grad_(False)

    def __repr__(self) -> str:
        return (
            f"MLPModel(hidden={list(self.hidden)}, activation={self.activation!r}, n={self.n}, N={self.N}, "
            f"fit_seconds={self.fit_seconds:.3g})"
        )

    @property
    def hyperparameters(self) -> dict:
        return {
            "hidden": list(self.hidden),
            "activation": self.activation,
            "x_mean": self.x_mean.tolist(),
            "x_scale": self.x_scale.tolist(),
            "y_mean": self.y_mean,
            "y_scale": self.y_scale,
        }

    def mean(self, x: Tensor) -> Tensor:
        """Network output Δ̂(x) ``(B,)`` at ``x (B, n)``, differentiable through autograd."""
        xx, dt = check_query(x, self.n)
        out = self._net((xx - self.x_mean) / self.x_scale).squeeze(-1)
        return (self.y_mean + self.y_scale * out).to(dt)

    def predict(self, x: Tensor) -> Prediction:
        """``Prediction(mean (B,), sd=None)`` at ``x (B, n)`` (no uncertainty)."""
        with torch.no_grad():
            return Prediction(mean=self.mean(x), sd=None)

    def __call__(self, x: Tensor) -> Prediction:
        return self.predict(x)

    def summary(self) -> dict:
        return {
            "learner": "mlp",
            "n": self.n,
            "N": self.N,
            "data_hash": self.data_hash,
            "fit_seconds": self.fit_seconds,
            "hyperparameters": self.hyperparameters,
            "fit_info": self.fit_info,
        }

    to_dict = summary

    def save(self, path) -> None:
        """Write the model as a plain dict of tensors/primitives (``torch.save``)."""
        from .. import __version__

        d = {
            "format": _FORMAT_MLP,
            "version": FILE_VERSION,
            "ddscbf_gp_version": __version__,
            "n": self.n,
            "N": self.N,
            "hidden": list(self.hidden),
            "activation": self.activation,
            "state": {k: v.clone() for k, v in self._net.state_dict().items()},
            "x_mean": self.x_mean.clone(),
            "x_scale": self.x_scale.clone(),
            "y_mean": self.y_mean,
            "y_scale": self.y_scale,
            "data_hash": self.data_hash,
            "fit_seconds": self.fit_seconds,
            "fit_info": plain(self.fit_info, keep_tensors=True),
        }
        save_atomic(d, path)

    @classmethod
    def load(cls, path, *, data_hash: str | None) -> MLPModel:
        """Load a model saved by :meth:`save`; a different ``data_hash`` raises :class:`ModelError`."""
        d = load_dict(path, _FORMAT_MLP)
        check_model_version(
            path,
            d,
            (
                "n",
                "N",
                "hidden",
                "activation",
                "state",
                "x_mean",
                "x_scale",
                "y_mean",
                "y_scale",
                "data_hash",
                "fit_seconds",
                "fit_info",
            ),
        )
        check_hash(d["data_hash"], data_hash, path)
        net = _build_net(int(d["n"]), tuple(d["hidden"]), d["activation"])
        net.load_state_dict(d["state"])
        return cls(
            net=net,
            n=d["n"],
            N=d["N"],
            hidden=tuple(d["hidden"]),
            activation=d["activation"],
            x_mean=d["x_mean"],
            x_scale=d["x_scale"],
            y_mean=d["y_mean"],
            y_scale=d["y_scale"],
            data_hash=d["data_hash"],
            fit_seconds=d["fit_seconds"],
            fit_info=d["fit_info"],
        )


def fit_mlp(
    X: Tensor,
    y: Tensor,
    *,
    se: Tensor | None = None,
    hidden: tuple[int, ...] = (100, 30),
    epochs: int = 500,
    lr: float = 1e-3,
    batch_size: int = 32,
    activation: str = "relu",
    seed: int = 0,
    threads: int | None = None,
) -> MLPModel:
    """Fit the paper's MLP baseline to ``y (N,)`` at ``X (N, n)`` by MSE (Adam, minibatches).

    ``se (N,)`` is optional and **not used for training** (the paper's loss is unweighted MSE); when
    given it enters :attr:`MLPModel.data_hash` so that the hash matches ``data_hash(X, y, se)`` of
    the dataset, as for the GP. Same validation errors as :func:`~ddscbf_gp.learners.gp.fit_gp`.
    ``threads``: intra-op threads during training (default 1; see ``fit_threads``).
    """
    if activation not in ACTIVATIONS:
        raise ConfigError(f"activation: got {activation!r}, choose one of {ACTIVATIONS}")
    hidden = tuple(int(h) for h in hidden)
    if not hidden or any(h < 1 for h in hidden):
        raise ConfigError(f"hidden: got {hidden!r}, need one or more positive layer widths")
    for name, v in (("epochs", epochs), ("batch_size", batch_size)):
        if not isinstance(v, int) or v < 1:
            raise ConfigError(f"{name}: got {v!r}, need an integer >= 1")
    if not (lr > 0):
        raise ConfigError(f"lr: got {lr!r}, need > 0")
    X, y, se = validate_training_data(X, y, se, need_se=False)
    with fit_threads(threads) as nthreads:
        model = _fit_mlp(
            X,
            y,
            se,
            hidden=hidden,
            epochs=epochs,
            lr=lr,
            batch_size=batch_size,
            activation=activation,
            seed=seed,
        )
    model.fit_info["threads"] = nthreads
    return model


def _fit_mlp(X, y, se, *, hidden, epochs, lr, batch_size, activation, seed) -> MLPModel:
    t0 = time.perf_counter()
    N, n = X.shape
    x_mean, x_scale = X.mean(dim=0), X.std(dim=0)
    if (x_scale <= 0).any():  # pragma: no cover - validate_training_data rejects constant inputs
        raise ModelError("X: an input dimension is constant; its scale cannot be standardised")
    y_mean, y_scale = float(y.mean()), float(y.std())
    Xn, yn = (X - x_mean) / x_scale, (y - y_mean) / y_scale
    gen = torch.Generator().manual_seed(int(seed))
    net = _build_net(n, hidden, activation)
    _init_net(net, gen)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    bs = min(batch_size, N)
    for _ in range(epochs):
        perm = torch.randperm(N, generator=gen)
        for s in range(0, N, bs):
            idx = perm[s : s + bs]
            opt.zero_grad(set_to_none=True)
            loss = torch.mean((net(Xn[idx]).squeeze(-1) - yn[idx]) ** 2)
            loss.backward()
            opt.step()
    with torch.no_grad():
        final = float(torch.mean((net(Xn).squeeze(-1) - yn) ** 2))
    if not math.isfinite(final):
        raise ModelError(f"MLP training diverged (final MSE {final}); lower lr")
    info = {
        "optimizer": "adam",
        "lr": lr,
        "epochs": epochs,
        "batch_size": bs,
        "loss": "mse",
        "activation": activation,
        "hidden": list(hidden),
        "seed": int(seed),
        "final_mse_standardised": final,
        "se_used_for_training": False,
    }
    return MLPModel(
        net=net,
        n=n,
        N=N,
        hidden=hidden,
        activation=activation,
        x_mean=x_mean,
        x_scale=x_scale,
        y_mean=y_mean,
        y_scale=y_scale,
        data_hash=data_hash(X, y, se),
        fit_seconds=time.perf_counter() - t0,
        fit_info=info,
    )
