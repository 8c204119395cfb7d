"""The global policy ``Π(u_k | x) = N(μ^L(x), Σ^L_k)``: a torch MLP mean and a per-step diagonal covariance.

SPEC §9, paper §4.3 (Problem II). The mean network is GPS's: fully connected, 2 hidden layers of
42 ReLU units, linear output, with the input standardised by statistics computed on the first fit
and frozen afterwards (cbfinn/gps ``policy_opt``). By default the mean does not depend on the
step ``k``; the covariance does (SPEC eq. 22 gives one ``Σ^L_k`` per step). With
``step_input=True`` the network also receives ``k / K`` as an extra input,
``μ^L(x̃, k/K)``: a time-invariant map of ``x̃`` cannot reproduce the falling gains of the
local controllers (SPEC §9), so this option lets the mean vary with the step as well.

The policy is a plain callable ``policy(k, obs, rng) -> action``, so it drops into
:func:`emgps_casadi.rollouts.sample_rollouts` like a :class:`LinearGaussianController`. It is not
itself a ``torch.nn.Module`` (whose ``__call__`` is the forward pass); the network is its
:attr:`~GaussianMLPPolicy.network` attribute.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..errors import UsageError, finite_array

DTYPE = torch.float64
"""All tensors are float64: the networks are tiny, and double precision makes full-batch L-BFGS
converge cleanly and save → load round-trip bit for bit."""

FORMAT_VERSION = 1

ACTIVATIONS = {
    "relu": torch.nn.ReLU,
    "tanh": torch.nn.Tanh,
    "elu": torch.nn.ELU,
    "softplus": torch.nn.Softplus,
    "gelu": torch.nn.GELU,
}
"""Hidden-layer activations by name."""

_NUMPY_ACTIVATIONS = {"relu": lambda z: np.maximum(z, 0.0), "tanh": np.tanh}
"""The activations :meth:`GaussianMLPPolicy.mean` evaluates in NumPy (the same function to rounding);
the others go through torch."""

INITIALISATIONS = ("torch", "gps")
"""``"torch"``: PyTorch's default ``U(±1/√fan_in)`` for weights and biases; ``"gps"``: GPS's Caffe
``N(0, 0.01²)`` weights and zero biases (cbfinn/gps ``construct_fc_network``)."""

STD_FLOOR = 1e-3
"""GPS's floor on the input standard deviation: ``scale = 1 / max(std, 1e-3)``."""


def _check_activation(activation: str) -> str:
    if activation not in ACTIVATIONS:
        raise UsageError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    return activation


def _check_init(init: str) -> str:
    if init not in INITIALISATIONS:
        raise UsageError(f"init must be one of {INITIALISATIONS}, got {init!r}")
    return init


def build_mlp(
    n_in: int,
    n_out: int,
    hidden_sizes: Sequence[int],
    activation: str = "relu",
    init: str = "torch",
    generator: torch.Generator | None = None,
) -> torch.nn.Sequential:
    """Return a float64 MLP ``n_in → hidden_sizes → n_out`` with a linear output layer.

    The weights are drawn from ``generator`` (never from torch's global RNG), so building a
    network does not disturb other code's random streams.
    """
    act = ACTIVATIONS[_check_activation(activation)]
    _check_init(init)
    sizes = [int(n_in), *(int(h) for h in hidden_sizes), int(n_out)]
    if any(s < 1 for s in sizes):
        raise UsageError(f"hidden_sizes must be positive integers, got {tuple(hidden_sizes)}")
    layers: list[torch.nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        # skip_init: nn.Linear's own initialisation would draw from (and advance) the global RNG.
        lin = torch.nn.utils.skip_init(torch.nn.Linear, a, b, dtype=DTYPE)
        with torch.no_grad():
            if init == "torch":
                bound = 1.0 / math.sqrt(a)
                lin.weight.copy_((torch.rand(b, a, generator=generator, dtype=DTYPE) * 2 - 1) * bound)
                lin.bias.copy_((torch.rand(b, generator=generator, dtype=DTYPE) * 2 - 1) * bound)
            else:
                lin.weight.copy_(0.01 * torch.randn(b, a, generator=generator, dtype=DTYPE))
                lin.bias.zero_()
        layers.append(lin)
        if i < len(sizes) - 2:
            layers.append(act())
    return torch.nn.Sequential(*layers)


class GaussianMLPPolicy:
    """A Gaussian policy ``N(μ^L(x̃), Σ^L_k)`` with an MLP mean and a per-step diagonal covariance.

    Parameters
    ----------
    nx : int
        Observation dimension (the network input has ``nx + 1`` entries when ``step_input``).
    nu : int
        Action dimension.
    horizon : int
        Number of control steps ``K``; ``Σ^L_k`` is stored for ``k = 0 .. K-1``.
    hidden_sizes : sequence of int
        Widths of the hidden layers (SPEC §9: ``(42, 42)``).
    activation : str
        Hidden activation, a key of :data:`ACTIVATIONS`.
    init : str
        Weight initialisation, one of :data:`INITIALISATIONS`.
    seed : int
        Seed of the weight initialisation.
    initial_variance : float
        ``Σ^L_k = initial_variance · I`` until a fit sets it (GPS's ``init_var = 0.1``).
    step_input : bool
        Append ``k / horizon`` to the observation as a network input (see :meth:`features`);
        :meth:`mean` then needs the step ``k``.

    Attributes
    ----------
    network : torch.nn.Sequential
        The mean network, acting on standardised network inputs.
    n_inputs : int
        Network input dimension: ``nx + 1`` when ``step_input``, else ``nx``.
    input_mean, input_scale : torch.Tensor [n_inputs]
        Standardisation ``(z - input_mean) * input_scale`` of the network inputs ``z``; identity
        until :meth:`freeze_standardisation`.
    variance : torch.Tensor [K, nu]
        Diagonal of ``Σ^L_k``.
    """

    def __init__(
        self,
        nx: int,
        nu: int,
        horizon: int,
        hidden_sizes: Sequence[int] = (42, 42),
        activation: str = "relu",
        init: str = "torch",
        seed: int = 0,
        initial_variance: float = 0.1,
        step_input: bool = False,
    ):
        for name, val in (("nx", nx), ("nu", nu), ("horizon", horizon)):
            if int(val) != val or val < 1:
                raise UsageError(f"{name} must be a positive integer, got {val!r}")
        if not initial_variance > 0:
            raise UsageError(f"initial_variance must be positive, got {initial_variance!r}")
        if not isinstance(step_input, (bool, np.bool_)):
            raise UsageError(f"step_input must be a bool, got {step_input!r}")
        self.nx, self.nu, self.horizon = int(nx), int(nu), int(horizon)
        self.step_input = bool(step_input)
        self.n_inputs = self.nx + int(self.step_input)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.activation = _check_activation(activation)
        self.init = _check_init(init)
        self.seed = int(seed)
        gen = torch.Generator().manual_seed(self.seed)
        self.network = build_mlp(self.n_inputs, nu, self.hidden_sizes, activation, init, gen)
        self.input_mean = torch.zeros(self.n_inputs, dtype=DTYPE)
        self.input_scale = torch.ones(self.n_inputs, dtype=DTYPE)
        self.standardisation_frozen = False
        self.variance = torch.full((self.horizon, self.nu), float(initial_variance), dtype=DTYPE)

    # -- standardisation (GPS: computed on the first update only, then frozen) -----------------
    def freeze_standardisation(self, inputs: np.ndarray) -> None:
        """Set the input standardisation from network inputs ``[N, n_inputs]`` and freeze it (no-op if frozen).

        ``inputs`` are what :meth:`features` returns; with ``step_input`` the ``k / K`` column is
        standardised like the others (GPS's rule, over whatever steps the first fit holds).
        """
        if self.standardisation_frozen:
            return
        x = np.asarray(inputs, dtype=float)
        if x.shape[-1:] != (self.n_inputs,):
            raise UsageError(f"inputs must end in dimension n_inputs = {self.n_inputs}, got shape {x.shape}")
        x = x.reshape(-1, self.n_inputs)
        self.input_mean = torch.as_tensor(x.mean(axis=0), dtype=DTYPE).clone()
        self.input_scale = torch.as_tensor(1.0 / np.maximum(x.std(axis=0), STD_FLOOR), dtype=DTYPE).clone()
        self.standardisation_frozen = True

    # -- covariance ------------------------------------------------------------------------------
    def set_variance(self, variance: np.ndarray) -> None:
        """Set the diagonal of ``Σ^L_k``, ``variance [K, nu]`` (strictly positive)."""
        v = finite_array("variance", variance, shape=(self.horizon, self.nu))
        if np.any(v <= 0):
            raise UsageError("variance: must be strictly positive")
        self.variance = torch.as_tensor(v, dtype=DTYPE).clone()

    @property
    def cov(self) -> np.ndarray:
        """Return the covariances ``Σ^L_k`` (diagonal), shape [K, nu, nu]."""
        v = self.variance.numpy()
        return v[:, :, None] * np.eye(self.nu)

    # -- mean and sampling ------------------------------------------------------------------------
    def features(self, obs: np.ndarray, k=None) -> np.ndarray:
        """Return the network input for observations ``obs [..., nx]`` at steps ``k``.

        Parameters
        ----------
        obs : array [..., nx]
            Measured states ``x̃``.
        k : int or int array, optional
            Step index, broadcastable to ``obs.shape[:-1]``, in ``[0, horizon)``. Required when
            ``step_input``; ignored otherwise.

        Returns
        -------
        array [..., n_inputs]
            ``[obs, k / horizon]`` when ``step_input``; ``obs`` unchanged otherwise.
        """
        x = np.asarray(obs, dtype=float)
        if x.shape[-1:] != (self.nx,):
            raise UsageError(f"obs must end in dimension nx = {self.nx}, got shape {x.shape}")
        if not self.step_input:
            return x
        if k is None:
            raise UsageError("this policy takes the step index k as an input; pass k")
        kk = np.asarray(k)
        if kk.dtype == bool or not (
            np.issubdtype(kk.dtype, np.integer)
            or (np.issubdtype(kk.dtype, np.floating) and np.all(np.isfinite(kk)) and np.all(kk == np.round(kk)))
        ):
            raise UsageError(f"k must hold integers, got {k!r}")
        try:
            kk = np.broadcast_to(kk.astype(int), x.shape[:-1])
        except ValueError:
            raise UsageError(f"k with shape {kk.shape} does not broadcast to obs.shape[:-1] = {x.shape[:-1]}") from None
        if kk.size and (kk.min() < 0 or kk.max() >= self.horizon):
            raise UsageError(f"k must lie in [0, {self.horizon}), got values in [{kk.min()}, {kk.max()}]")
        # k/K in [0, 1): the same scale whatever the horizon (SPEC §9, step-input option).
        return np.concatenate([x, (kk / self.horizon)[..., None]], axis=-1)

    def mean_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """Return ``μ^L`` for a float64 tensor of network inputs ``x [..., n_inputs]``, differentiably.

        ``x`` is already featurised (:meth:`features`); the training code calls this.
        """
        return self.network((x - self.input_mean) * self.input_scale)

    def mean(self, obs: np.ndarray, k=None) -> np.ndarray:
        """Return the mean action ``μ^L(obs[, k/K])``; ``obs [..., nx]`` → ``[..., nu]``.

        ``k`` (int or int array broadcastable to ``obs.shape[:-1]``) is required when
        ``step_input`` and ignored otherwise. Evaluated in NumPy where the activation allows
        (:meth:`_numpy_layers`): a rollout asks for one state at a time, and torch's dispatch
        took about 100 µs of each such call against about 13 µs for the same products in NumPy.
        """
        z = self.features(obs, k)
        layers = self._numpy_layers()
        if layers is None:
            with torch.no_grad():
                return self.mean_tensor(torch.as_tensor(z, dtype=DTYPE)).numpy()
        weights, shift, scale = layers
        act = _NUMPY_ACTIVATIONS[self.activation]
        h = (z - shift) * scale
        for i, (Wt, b) in enumerate(weights):
            h = h @ Wt + b
            if i < len(weights) - 1:
                h = act(h)
        return h

    def _numpy_layers(self):
        """Return ``([(Wᵀ, b) per layer], input_mean, input_scale)`` as NumPy copies, or ``None``
        where the activation has no NumPy twin.

        Re-read whenever a parameter or the standardisation changed: the key holds each tensor's
        identity and torch's version counter, which every in-place update (an optimiser step,
        ``load_state_dict``) advances, so a cached copy is never stale.
        """
        if self.activation not in _NUMPY_ACTIVATIONS:
            return None
        tensors = [*self.network.parameters(), self.input_mean, self.input_scale]
        key = tuple((id(t), t._version) for t in tensors)
        cached = getattr(self, "_numpy_cache", None)
        if cached is None or cached[0] != key:
            linear = [m for m in self.network if isinstance(m, torch.nn.Linear)]
            weights = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy()) for m in linear]
            cached = self._numpy_cache = (key, (weights, self.input_mean.numpy().copy(),
                                                self.input_scale.numpy().copy()))
        return cached[1]

    def act(self, k: int, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Return an action sampled from ``N(μ^L(obs[, k/K]), Σ^L_k)``."""
        if not 0 <= k < self.horizon:
            raise UsageError(f"k must lie in [0, {self.horizon}), got {k}")
        mu = self.mean(obs, k)
        return mu + rng.standard_normal(mu.shape) * np.sqrt(self.variance.numpy()[k])

    def act_batch(self, k: int, obs: np.ndarray, rngs) -> np.ndarray:
        """Return :meth:`act` for each row of ``obs [n, nx]``, row ``i``'s noise drawn with ``rngs[i]``."""
        if not 0 <= k < self.horizon:
            raise UsageError(f"k must lie in [0, {self.horizon}), got {k}")
        mu = self.mean(obs, k)
        eta = np.stack([rng.standard_normal(mu.shape[-1]) for rng in rngs])
        return mu + eta * np.sqrt(self.variance.numpy()[k])

    def __call__(self, k: int, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.act(k, obs, rng)

    def parameters(self):
        """Return the trainable parameters of the mean network."""
        return self.network.parameters()

    # -- persistence -----------------------------------------------------------------------------
    def metadata(self) -> dict:
        """Return the JSON-serialisable description needed to rebuild the policy."""
        return {
            "format_version": FORMAT_VERSION,
            "class": type(self).__name__,
            "nx": self.nx,
            "nu": self.nu,
            "horizon": self.horizon,
            "hidden_sizes": list(self.hidden_sizes),
            "activation": self.activation,
            "init": self.init,
            "seed": self.seed,
            "step_input": self.step_input,
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Return every tensor of the policy: network weights, standardisation and ``Σ^L``."""
        sd = {f"network.{k}": v.detach().clone() for k, v in self.network.state_dict().items()}
        sd["input_mean"] = self.input_mean.clone()
        sd["input_scale"] = self.input_scale.clone()
        sd["variance"] = self.variance.clone()
        sd["standardisation_frozen"] = torch.tensor(self.standardisation_frozen)
        return sd

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Load tensors produced by :meth:`state_dict` (strict: every key must match)."""
        state = dict(state)
        own = {"input_mean", "input_scale", "variance", "standardisation_frozen"}
        missing = own - state.keys()
        if missing:
            raise UsageError(f"state dict lacks {sorted(missing)}")
        net = {k[len("network.") :]: v for k, v in state.items() if k.startswith("network.")}
        extra = set(state) - own - {f"network.{k}" for k in net}
        if extra:
            raise UsageError(f"state dict has unexpected keys {sorted(extra)}")
        for key in ("input_mean", "input_scale"):
            if tuple(state[key].shape) != (self.n_inputs,):
                raise UsageError(
                    f"state dict {key} has shape {tuple(state[key].shape)}, the policy has {self.n_inputs} network inputs"
                )
        self.network.load_state_dict(net, strict=True)
        self.input_mean = state["input_mean"].to(DTYPE).clone()
        self.input_scale = state["input_scale"].to(DTYPE).clone()
        self.standardisation_frozen = bool(state["standardisation_frozen"])
        self.set_variance(state["variance"].numpy())

    @staticmethod
    def metadata_path(path) -> Path:
        """Return where :meth:`save` writes the JSON metadata for weights at ``path``."""
        return Path(path).with_suffix(".json")

    def save(self, path) -> None:
        """Write the ``state_dict`` to ``path`` (``torch.save``) and the metadata to ``path`` with suffix ``.json``.

        Both files are written to a temporary name first and then renamed, so a crash never
        leaves a half-written policy behind.
        """
        path = Path(path)
        meta_path = self.metadata_path(path)
        if meta_path == path:
            raise UsageError(f"path must not end in .json (the metadata goes there): {path}")
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)
        tmp_meta = meta_path.with_name(meta_path.name + ".tmp")
        tmp_meta.write_text(json.dumps(self.metadata(), indent=2) + "\n")
        os.replace(tmp_meta, meta_path)

    @classmethod
    def load(cls, path) -> "GaussianMLPPolicy":
        """Return the policy saved by :meth:`save` at ``path`` (reads ``path`` and its ``.json``)."""
        path = Path(path)
        meta = json.loads(cls.metadata_path(path).read_text())
        if meta.get("format_version") != FORMAT_VERSION:
            raise UsageError(f"unsupported policy format version {meta.get('format_version')!r} in {path}")
        policy = cls(
            nx=meta["nx"],
            nu=meta["nu"],
            horizon=meta["horizon"],
            hidden_sizes=meta["hidden_sizes"],
            activation=meta["activation"],
            init=meta["init"],
            seed=meta["seed"],
            # Files written before the step-input option have no key: they are plain policies.
            step_input=bool(meta.get("step_input", False)),
        )
        policy.load_state_dict(torch.load(path, weights_only=True))
        return policy

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(nx={self.nx}, nu={self.nu}, horizon={self.horizon}, "
            f"hidden_sizes={self.hidden_sizes}, activation={self.activation!r}, step_input={self.step_input})"
        )
