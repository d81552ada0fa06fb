"""Named plants: a preset is a parameter record and the structural options that go with it.

* ``paper`` (the default): the paper's model as the model reference writes it — linear
  tendons, symmetric sides, the gearbox dividing by η in both directions. Every figure
  of the project before the sensorless work is of this plant.
* ``realistic``: every transmission option on (realism reference §2–3): a friction node per
  tendon with slack, per-side asymmetry of a few %, the directional gearbox. The
  capstan exponent is μΦ = 0.016·π ≈ 0.050: the low end of the realism reference's range, which the
  published grip-torque estimation error (4.42 mN·m RMSE, O'Neill et al., RA-L 3(4):3027,
  2018) suggests, the sliding-contact figures (μ 0.04–0.3 over Φ = π–2π) being far above
  what such an estimate could reach. At the holding tension T ≈ 78.6 N that is a stick
  band ΔT = 2·T·sinh(μΦ) ≈ 7.9 N, i.e. ≈ 1.3 rad of motor travel and a jaw-referred
  backlash ΔT/(k_p·r_p) ≈ 0.14 rad ≈ 8° (realism reference §2 table; ``grasp hysteresis``
  measures it). The asymmetry is a fixed draw of +3 % stiffness, −2 % spool radius,
  +2 % motor constant and −3 % resistance on side 1 (the opposite on side 2); randomised
  plants around a preset are drawn by :mod:`model.realism.randomize`.

The randomised plants, the env and the command line read the names from :data:`PRESETS`,
so a preset registered there is available everywhere without other changes.
"""

from __future__ import annotations

from ..params import GraspParams
from ..registry import Entry, Registry
from ..symbolic.dynamics import ModelOptions
from .plant import Plant


def preset_entry(name: str, description: str, params: GraspParams, options: ModelOptions) -> Entry:
    """The entry of a preset (``PRESETS.register(preset_entry(…))`` adds one)."""
    return Entry(name, Plant, description, defaults={"params": params, "options": options})


PRESETS = Registry(
    "plant preset",
    [
        preset_entry("paper", "the paper's model: linear tendons, symmetric sides", GraspParams(), ModelOptions()),
        preset_entry(
            "realistic",
            "every transmission option: tendon friction and slack, asymmetry, directional gearbox",
            GraspParams(asym_k_w=0.03, asym_r_s=-0.02, asym_k_v=0.02, asym_R=-0.03),
            ModelOptions(tendon_slack=True, tendon_friction=True, asymmetry=True, gearbox="directional"),
        ),
    ],
)
"""Preset name → entry: the factory ``Plant`` and its ``defaults`` ``params`` and ``options`` (:func:`records`)."""


def records(name: str) -> tuple[GraspParams, ModelOptions]:
    """The (parameters, structural options) of a named preset; ValueError naming the presets for an unknown name."""
    d = PRESETS.entry(name).defaults
    return d["params"], d["options"]


def preset(name: str) -> Plant:
    """The plant of a named preset; ValueError naming the presets for an unknown name."""
    e = PRESETS.entry(name)
    return e.load_factory()(**e.defaults)


__all__ = ["PRESETS", "preset", "preset_entry", "records"]
