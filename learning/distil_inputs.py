"""The controller's own inputs a distilled policy may read besides the memoryless "tracking" observation.

``DistilSettings.inputs`` names them; the student's input is the observation o_k followed by the
entries of each, in this order:

* ``"previous_action"``: u_{k−1}, the voltages applied at the previous step, saturated at ±V_max
  [V, 2 entries]; at the episode's start the starting equilibrium's holding voltages (the env's
  V_−1, :func:`start_voltage`);
* ``"error_integrals"``: z_k = [∫(F_g − F_ref), ∫(θ_g − θ_ref)] [N·s, rad·s], zero at the episode's
  start, z_{k+1} = z_k + Δt·e_k with e_k the observation's force and angle errors, frozen on a step
  whose applied voltage saturated (|u_k| = V_max on either motor): the LQR's conditional
  integration as anti-windup (:class:`oracle.lqr.LQRIntegral`).

They are states of the controller, not of the plant: the teacher labels the plant's state, and the
student's input at a visited state is formed from the episode's applied voltages and errors up to
it (:func:`along`), as the policy forms it online (:class:`ControllerState`, used by
:class:`learning.policy.PolicyController`). The closed loop's linearisation carries them as states
(:func:`learning.distil.loop_matrices`; ``PolicyController.linear_law`` for ``grasp analyze``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import Reference
from grasp_twin.model.settings import SettingError
from grasp_twin.model.symbolic.dynamics import T_CONTROL

INPUTS = {
    "previous_action": (("V_1_prev", "V"), ("V_2_prev", "V")),
    "error_integrals": (("force_err_int", "N·s"), ("angle_err_int", "rad·s")),
}
"""Each optional input: (name, unit) of its entries, in the order they follow the observation."""
ERRORS = ("force_err", "angle_err")
"""The observation's entries the integrals integrate, in the order of their entries."""


def check_inputs(inputs: Sequence[str], what: str = "DistilSettings.inputs") -> tuple[str, ...]:
    """``inputs`` as a tuple in the canonical order, or SettingError naming the bad name."""
    if isinstance(inputs, str):  # a name alone would be read as its letters
        raise SettingError(f'{what}: a list of input names, e.g. ["{inputs}"], got the string {inputs!r}')
    names = tuple(inputs)
    for n in names:
        if n not in INPUTS:
            raise SettingError(f"{what}: unknown input {n!r}; known: {', '.join(INPUTS)} (or none: ())")
    if len(set(names)) != len(names):
        raise SettingError(f"{what}: an input named twice in {list(names)}")
    order = tuple(n for n in INPUTS if n in names)
    if order != names:
        raise SettingError(f"{what}: give the inputs in the order {list(order)}, got {list(names)}")
    return names


def input_labels(inputs: Sequence[str]) -> list[tuple[str, str]]:
    """(name, unit) of the entries the inputs append to the observation."""
    return [lab for n in check_inputs(inputs) for lab in INPUTS[n]]


def start_voltage(params: GraspParams, reference: Reference) -> np.ndarray:
    """The holding voltages of the equilibrium an episode starts from (the harness's and the env's
    start: the jaw at θ_ref(0) holding F_ref) [V]: u_{−1}."""
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    return np.asarray(equilibrium(params, theta_g=float(reference(0.0))).u, dtype=float)


def saturated(u: np.ndarray, V_max: float) -> bool:
    """Whether an applied voltage pair is at the bound on either motor (the integration is then frozen)."""
    return bool(np.any(np.abs(np.asarray(u, dtype=float)) >= V_max))


class ControllerState:
    """The inputs' states along an episode, advanced a step at a time (the policy's online form)."""

    def __init__(self, inputs: Sequence[str], V_max: float) -> None:
        self.inputs = check_inputs(inputs)
        self.V_max = float(V_max)
        self.u_prev = np.zeros(2)
        """u_{k−1}, the applied voltages [V]."""
        self.z = np.zeros(2)
        """z_k, the integrals of the force and angle errors [N·s, rad·s]."""

    def reset(self, u_start: np.ndarray) -> None:
        self.u_prev = np.asarray(u_start, dtype=float).copy()
        self.z = np.zeros(2)

    def entries(self) -> np.ndarray:
        """The entries appended to the observation at this step, float64."""
        parts = {"previous_action": self.u_prev, "error_integrals": self.z}
        return np.concatenate([parts[n] for n in self.inputs]) if self.inputs else np.zeros(0)

    def advance(self, errors: np.ndarray, u_applied: np.ndarray) -> None:
        """To the next step: e_k = ``errors`` [N, rad] integrated unless u_k = ``u_applied`` [V] saturated."""
        u = np.asarray(u_applied, dtype=float)
        if not saturated(u, self.V_max):
            self.z = self.z + T_CONTROL * np.asarray(errors, dtype=float)
        self.u_prev = np.clip(u, -self.V_max, self.V_max)


def along(errors: np.ndarray, U: np.ndarray, u_start: np.ndarray, inputs: Sequence[str], V_max: float) -> np.ndarray:
    """The inputs' entries at steps 0 … n − 1 of an episode, shape (n, entries), from its errors e_k (n, 2)
    [N, rad] and applied voltages u_k (n, 2) [V]: what :class:`ControllerState` gives along it."""
    state = ControllerState(inputs, V_max)
    state.reset(u_start)
    rows = []
    for e, u in zip(np.asarray(errors, dtype=float), np.asarray(U, dtype=float), strict=True):
        rows.append(state.entries())
        state.advance(e, u)
    return np.array(rows, dtype=float).reshape(len(rows), len(input_labels(inputs)))


__all__ = ["ERRORS", "INPUTS", "ControllerState", "along", "check_inputs", "input_labels", "saturated", "start_voltage"]
