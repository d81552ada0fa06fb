"""State, input and output names with units, as data.

Everything that labels a signal (CSV headers, plot axes, ``info`` keys, python-control
signal names, the observation table) reads these tuples, so a name is spelled once.
The bounds are physical plausibility limits: a state outside them means the simulation
has diverged (see :class:`model.sim.simulate.SimulationDiverged`), and the observation
space of the environment is built from them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Signal:
    name: str
    """Identifier used in code, CSV headers and ``info`` dicts."""
    unit: str
    """SI unit, as printed in tables and plot labels."""
    description: str
    """One line of meaning."""
    bound: float
    """Physical plausibility bound: |value| beyond it is divergence, not physics [unit]."""

    @property
    def label(self) -> str:
        return f"{self.name} [{self.unit}]"


STATES: tuple[Signal, ...] = (
    Signal("theta_m1", "rad", "motor 1 angle (motor side of the gearbox)", 2.0e3),
    Signal("omega_m1", "rad/s", "motor 1 angular velocity", 2.0e3),
    Signal("theta_m2", "rad", "motor 2 angle (motor side of the gearbox)", 2.0e3),
    Signal("omega_m2", "rad/s", "motor 2 angular velocity", 2.0e3),
    Signal("theta_g", "rad", "jaw angle", 3.2),
    Signal("omega_g", "rad/s", "jaw angular velocity", 1.0e4),
    Signal("I_1", "A", "motor 1 armature current", 20.0),
    Signal("I_2", "A", "motor 2 armature current", 20.0),
)

INPUTS: tuple[Signal, ...] = (
    Signal("V_1", "V", "motor 1 voltage, saturated at ±V_max", 24.0),
    Signal("V_2", "V", "motor 2 voltage, saturated at ±V_max", 24.0),
)

OUTPUTS: tuple[Signal, ...] = (
    Signal("F_s1", "N", "tendon 1 tension", 1.0e4),
    Signal("F_s2", "N", "tendon 2 tension", 1.0e4),
    Signal("F_g", "N", "grasp force at the jaw tip", 1.0e4),
)

#: States an option adds (appended after STATES, in this order, when the option is on).
CURRENT_FILTER_STATES: tuple[Signal, ...] = (
    Signal("I_f1", "A", "motor 1 current after the current sensor's low-pass filter", 20.0),
    Signal("I_f2", "A", "motor 2 current after the current sensor's low-pass filter", 20.0),
)

#: States of the tendon-path friction option (``ModelOptions.tendon_friction``): the position
#: of each tendon's massless friction node along the tendon (realism reference §2), appended after
#: any current-filter states.
FRICTION_NODE_STATES: tuple[Signal, ...] = (
    Signal("q_1", "m", "tendon 1 friction node position (proximal displacement frame)", 0.5),
    Signal("q_2", "m", "tendon 2 friction node position (proximal displacement frame)", 0.5),
)

#: Every state an option can add, for whatever labels states by name (CSV readers and writers).
OPTION_STATES: tuple[Signal, ...] = CURRENT_FILTER_STATES + FRICTION_NODE_STATES

#: Measurement channels y = h(x), in the order of ``GraspModel.measure``. Proximal channels
#: are measured at the motors (encoders, current sensors); distal ones need a sensor at the
#: jaw or a model of the transmission — a sensorless controller must not read them.
MEASUREMENTS: tuple[Signal, ...] = (
    Signal("theta_m1", "rad", "motor 1 encoder angle", 2.0e3),
    Signal("theta_m2", "rad", "motor 2 encoder angle", 2.0e3),
    Signal("omega_m1", "rad/s", "motor 1 velocity", 2.0e3),
    Signal("omega_m2", "rad/s", "motor 2 velocity", 2.0e3),
    Signal("I_1", "A", "motor 1 current sensor", 20.0),
    Signal("I_2", "A", "motor 2 current sensor", 20.0),
    Signal("theta_g", "rad", "jaw angle (distal)", 3.2),
    Signal("omega_g", "rad/s", "jaw velocity (distal)", 1.0e4),
    Signal("F_g", "N", "grasp force at the jaw tip (distal)", 1.0e4),
)
MEASUREMENT_NAMES: tuple[str, ...] = tuple(s.name for s in MEASUREMENTS)
DISTAL: frozenset[str] = frozenset({"theta_g", "omega_g", "F_g"})
PROXIMAL_MEASUREMENTS: tuple[str, ...] = tuple(n for n in MEASUREMENT_NAMES if n not in DISTAL)

STATE_NAMES: tuple[str, ...] = tuple(s.name for s in STATES)
#: Position of each output of ``GraspModel.outputs`` (y = [F_s1, F_s2, F_g]), by name.
OUTPUT = {s.name: i for i, s in enumerate(OUTPUTS)}
INPUT_NAMES: tuple[str, ...] = tuple(s.name for s in INPUTS)
OUTPUT_NAMES: tuple[str, ...] = tuple(s.name for s in OUTPUTS)


def trajectory_columns(states: tuple[Signal, ...] = STATES) -> tuple[tuple[str, str], ...]:
    """Columns of ``trajectory.csv``: time, state at t (the plant's states, in order), voltages
    applied from t to t + T_c, grasp force and jaw reference at t."""
    return (
        (("t", "s"),)
        + tuple((s.name, s.unit) for s in states)
        + tuple((s.name, s.unit) for s in INPUTS)
        + (("F_g", "N"), ("theta_ref", "rad"))
    )


#: The columns for the paper's eight states (a model with added states has more: see trajectory_columns).
TRAJECTORY_COLUMNS: tuple[tuple[str, str], ...] = trajectory_columns()


def state_index(name: str) -> int:
    """Index of a state by name; raises KeyError naming the valid ones."""
    try:
        return STATE_NAMES.index(name)
    except ValueError:
        raise KeyError(f"unknown state {name!r}; states are {', '.join(STATE_NAMES)}") from None
