"""What a GPS baseline carries from one iteration to the next, per condition, and its checkpoint file."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..controllers import LinearGaussianController
from ..files import save_npz
from ..inference import TVLGModel


@dataclass
class ConditionState:
    """The local controller of one condition and the step-size memory of its C-step."""

    controller: LinearGaussianController
    """``p_i``: the local controller that samples this iteration (and is handed to EM at the end)."""
    step_mult: np.ndarray
    """The KL step multiplier (a scalar array for GPS:MD, [K] for GPS:iLQG, unused by GPS:PI)."""
    eta: np.ndarray
    """The dual variable(s) of the last KL-LQR solve, the next search's start."""
    previous: dict | None = None
    """GPS:MD's ``laplace`` rule: the last iteration's ``model``, policy ``linearization`` and
    C-step ``controller``."""


def _controller_arrays(prefix: str, ctl: LinearGaussianController) -> dict:
    return {f"{prefix}F": ctl.F, f"{prefix}e": ctl.e, f"{prefix}chol": ctl.chol}


def _controller(data, prefix: str) -> LinearGaussianController:
    return LinearGaussianController(F=data[f"{prefix}F"], e=data[f"{prefix}e"], chol=data[f"{prefix}chol"])


MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(TVLGModel))


def save_states(path, states: list[ConditionState]) -> None:
    """Write the per-condition states to ``path`` (npz, atomically)."""
    arrays = {"n": np.array(len(states))}
    for j, st in enumerate(states):
        arrays.update(_controller_arrays(f"c{j}_", st.controller))
        arrays[f"c{j}_step_mult"], arrays[f"c{j}_eta"] = np.asarray(st.step_mult), np.asarray(st.eta)
        if st.previous is not None:
            for name in ("linearization", "controller"):
                arrays.update(_controller_arrays(f"c{j}_prev_{name}_", st.previous[name]))
            for name in MODEL_FIELDS:
                arrays[f"c{j}_prev_model_{name}"] = np.asarray(getattr(st.previous["model"], name))
    save_npz(path, **arrays)


def load_states(path) -> list[ConditionState]:
    """Read the states written by :func:`save_states`."""
    with np.load(path) as data:
        out = []
        for j in range(int(data["n"])):
            previous = None
            if f"c{j}_prev_controller_F" in data.files:
                previous = {name: _controller(data, f"c{j}_prev_{name}_") for name in ("linearization", "controller")}
                previous["model"] = TVLGModel(**{name: data[f"c{j}_prev_model_{name}"] for name in MODEL_FIELDS})
            out.append(ConditionState(_controller(data, f"c{j}_"), data[f"c{j}_step_mult"].copy(),
                                      data[f"c{j}_eta"].copy(), previous))
        return out


def model_dynamics(model: TVLGModel):
    """Return ``(A, B, c, W, m1, P1)`` of a fitted model's state channel, the KL-LQR's inputs."""
    nx = model.nx
    return model.Ad, model.Bd, model.cd, model.Sigma_P[:, :nx, :nx], model.x1_mean, model.x1_cov
