"""The grasper's physical parameters: one frozen record, SI units, validated once.

Defaults and sources are the project's model reference (``docs/reference/model.md``,
its parameter table): the da Vinci Xi drive's constants are not public, so they come from
the da Vinci Research Kit (Classic/Si instruments), datasheets, and engineering estimates
marked "est.".

Derived quantities (tendon area, stiffness and mass, lumped inertias) are properties, so
they can never disagree with the fields they come from.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import tomli_w

from .atomic import write_text_atomic


def _param(
    default: float,
    unit: str,
    source: str,
    *,
    min_: float = 0.0,
    strict: bool = True,
    max_: float | None = None,
    max_strict: bool = False,
) -> Any:
    return field(
        default=default,
        metadata={"unit": unit, "source": source, "min": min_, "strict": strict, "max": max_, "max_strict": max_strict},
    )


class ParameterError(ValueError):
    """A parameter value, key or type that the model refuses."""


@dataclass(frozen=True)
class GraspParams:
    """Parameters of the two-motor, two-tendon, one-jaw grasper (symbols as in the paper)."""

    R: float = _param(8.1, "Ω", "est. from a Maxon RE 25 winding scaled to k_t (low–med)")
    """Armature resistance [Ω]."""
    L: float = _param(0.84e-3, "H", "est., same scaling as R (low–med)")
    """Armature inductance [H]."""
    k_v: float = _param(0.0438, "N·m/A", "dVRK io-config generator, Classic instrument axes (high)")
    """Back-EMF constant, equal to the torque constant k_t [N·m/A = V·s/rad]."""
    J_r: float = _param(1.2e-6, "kg·m²", "RE 25 rotor plus gearhead share (med)")
    """Rotor and gearbox inertia, motor side [kg·m²]."""
    b_m: float = _param(1e-6, "N·m·s/rad", "est. from no-load current (low)", strict=False)
    """Motor viscous friction [N·m·s/rad]."""
    tau_c_m: float = _param(0.5e-3, "N·m", "est. from no-load current (low)", strict=False)
    """Motor Coulomb friction torque [N·m]."""
    gear_ratio: float = _param(11.71, "–", "dVRK io-config generator, motor turns per disk turn (high)")
    """Gearbox ratio τ, motor turns per spool turn [–]."""
    eta: float = _param(0.80, "–", "est. planetary gearhead + capstans (low)", max_=1.0)
    """Gearbox efficiency η, in (0, 1] [–]."""
    r_s: float = _param(1.95e-3, "m", "est. from dVRK large needle driver coupling r_s/r_p = 1.2177 (low)")
    """Spool radius [m]."""
    V_max: float = _param(24.0, "V", "dVRK controller motor supply (high)")
    """Actuator saturation: voltages are clipped to [−V_max, V_max] [V]."""
    E: float = _param(193e9, "Pa", "AISI 304 stainless (high)")
    """Young's modulus of the tendon [Pa]."""
    d_w: float = _param(0.46e-3, "m", "est., 0.018 in wire rope (low)")
    """Tendon (wire rope) diameter [m]."""
    fill: float = _param(0.55, "–", "7×19 rope geometry (med)", max_=1.0)
    """Metallic fill factor of the rope cross-section, in (0, 1] [–]."""
    alpha: float = _param(0.51, "–", "from 7×19 stainless rope stretch data (med)", max_=1.0)
    """Geometric compliance factor of the rope, in (0, 1] [–]."""
    L_w: float = _param(0.50, "m", "instrument shaft length (low: real tendons are part hypotube)")
    """Tendon length [m]."""
    rho: float = _param(8000.0, "kg/m³", "304 stainless (high)")
    """Tendon density [kg/m³]."""
    r_p: float = _param(1.6e-3, "m", "est. from the 8 mm wrist (low)")
    """Jaw pulley radius [m]."""
    J_g: float = _param(2e-8, "kg·m²", "est., ~0.3 g finger, 10 mm long (low)")
    """Jaw inertia about its axis [kg·m²]."""
    b_g: float = _param(1e-5, "N·m·s/rad", "est. (low)", strict=False)
    """Jaw viscous friction [N·m·s/rad]."""
    tau_c_g: float = _param(
        3e-3, "N·m", "est. (low; tension-proportional friction is a known refinement)", strict=False
    )
    """Jaw Coulomb friction torque [N·m]."""
    r_tip: float = _param(10e-3, "m", "dVRK large needle driver, yaw axis to tip (med–high)")
    """Distance from the jaw axis to the tip [m]."""
    F_ref: float = _param(12.57, "N", "the paper")
    """Grasp force to hold [N]."""

    # --- transmission realism: read only where a ModelOptions switch turns the effect on ---
    T0: float = _param(
        0.0,
        "N",
        "est.: the encoder zero is taken at the unloaded tendon; a pre-tension "
        "only moves that zero unless a tendon slackens (low)",
        strict=False,
    )
    """Pre-tension: tendon tension at θ_m = 0, θ_g = 0 (slack and friction-node options) [N]."""
    mu_t: float = _param(
        0.016,
        "–",
        "effective value chosen so that μΦ = 0.05 at Φ = π, the low end that the "
        "published grip-torque estimation error suggests (O'Neill et al., RA-L 3(4) 2018; "
        "realism reference §2; sliding contact alone would give 0.04–0.3) (low)",
        strict=False,
    )
    """Tendon-path friction coefficient μ of the capstan law (friction-node option) [–]."""
    wrap_angle: float = _param(
        math.pi, "rad", "low end of π–2π for an EndoWrist-like path (realism reference §2) (low)", strict=False
    )
    """Total wrap angle Φ of each tendon's path; E = exp(μ·Φ) (friction-node option) [rad]."""
    node_split: float = _param(
        0.5, "–", "the prototype's s = 0.5 (realism reference §2) (low)", max_=1.0, max_strict=True
    )
    """Fraction s of the tendon length before the friction node: k_p = k_w/s, k_d = k_w/(1 − s) [–]."""
    node_time: float = _param(
        50e-6, "s", "inside the stable band 20–200 µs (realism reference §2); not physical (med)", min_=1e-6
    )
    """Friction node time constant b/(k_p + E·k_d) that sets its damping b; explicit Euler at
    Δt = 2 µs needs > Δt/2 = 1 µs, and above ~200 µs the node lags the plant [s]."""
    asym_k_w: float = _param(
        0.0,
        "–",
        "manufacturing tolerance of a few % (realism reference §3) (low)",
        min_=-0.5,
        max_=0.5,
        max_strict=True,
    )
    """Per-side deviation δ of the tendon stiffness: k_w,1 = k_w·(1 + δ), k_w,2 = k_w·(1 − δ)
    (asymmetry option) [–]."""
    asym_r_s: float = _param(
        0.0,
        "–",
        "manufacturing tolerance of a few % (realism reference §3) (low)",
        min_=-0.5,
        max_=0.5,
        max_strict=True,
    )
    """Per-side deviation δ of the spool radius: r_s,1 = r_s·(1 + δ), r_s,2 = r_s·(1 − δ)
    (asymmetry option) [–]."""
    asym_k_v: float = _param(
        0.0,
        "–",
        "motor constant tolerance of a few % (realism reference §3) (low)",
        min_=-0.5,
        max_=0.5,
        max_strict=True,
    )
    """Per-side deviation δ of the motor constant k_v = k_t: side 1 ×(1 + δ), side 2 ×(1 − δ)
    (asymmetry option) [–]."""
    asym_R: float = _param(
        0.0,
        "–",
        "winding resistance tolerance of a few % (realism reference §3) (low)",
        min_=-0.5,
        max_=0.5,
        max_strict=True,
    )
    """Per-side deviation δ of the armature resistance: side 1 ×(1 + δ), side 2 ×(1 − δ)
    (asymmetry option) [–]."""
    eta_b: float = _param(
        0.60,
        "–",
        "est.: back-driven efficiency below the forward η, as for planetary gearheads (realism reference §3) (low)",
        max_=1.0,
    )
    """Back-driven gearbox efficiency η_b, used when the tendon drives the motor (directional
    gearbox option); forward drive keeps η [–]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            unit = f.metadata["unit"]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(
                    f"parameter {f.name!r} must be a real number [{unit}], got {type(value).__name__} {value!r}"
                )
            if not math.isfinite(value):
                raise ParameterError(f"parameter {f.name!r} must be finite [{unit}], got {value!r}")
            lo, strict, hi = f.metadata["min"], f.metadata["strict"], f.metadata["max"]
            if (strict and not value > lo) or (not strict and not value >= lo):
                rel = ">" if strict else "≥"
                raise ParameterError(f"parameter {f.name!r} must be {rel} {lo:g} [{unit}], got {value!r}")
            hi_strict = f.metadata.get("max_strict", False)
            if hi is not None and (value >= hi if hi_strict else value > hi):
                rel = "<" if hi_strict else "≤"
                raise ParameterError(f"parameter {f.name!r} must be {rel} {hi:g} [{unit}], got {value!r}")
            object.__setattr__(self, f.name, float(value))

    # --- derived quantities -------------------------------------------------------------
    @property
    def k_t(self) -> float:
        """Torque constant, k_t = k_v [N·m/A]."""
        return self.k_v

    @property
    def A_w(self) -> float:
        """Effective tendon cross-section, A = fill·π·d_w²/4 [m²]."""
        return self.fill * math.pi * self.d_w**2 / 4.0

    @property
    def k_w(self) -> float:
        """Tendon axial stiffness, k_w = E·A·α/L_w [N/m]."""
        return self.E * self.A_w * self.alpha / self.L_w

    @property
    def m_w(self) -> float:
        """Tendon mass, m_w = ρ·A·L_w [kg]."""
        return self.rho * self.A_w * self.L_w

    @property
    def J_m(self) -> float:
        """Motor-side inertia with half a tendon's mass, J_r + ½·m_w·(r_s/τ)² [kg·m²]."""
        return self.J_r + 0.5 * self.m_w * (self.r_s / self.gear_ratio) ** 2

    @property
    def J_G(self) -> float:
        """Jaw-side inertia with half of each tendon's mass, J_g + m_w·r_p² [kg·m²]."""
        return self.J_g + self.m_w * self.r_p**2

    @property
    def mu_phi(self) -> float:
        """Capstan exponent μ·Φ of each tendon's path [–]."""
        return self.mu_t * self.wrap_angle

    DERIVED = ("k_t", "A_w", "k_w", "m_w", "J_m", "J_G", "mu_phi")
    DERIVED_UNITS = {
        "k_t": "N·m/A",
        "A_w": "m²",
        "k_w": "N/m",
        "m_w": "kg",
        "J_m": "kg·m²",
        "J_G": "kg·m²",
        "mu_phi": "–",
    }

    # --- I/O ----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def replace(self, **changes: float) -> GraspParams:
        unknown = set(changes) - set(self.to_dict())
        if unknown:
            raise ParameterError(f"unknown parameter(s) {sorted(unknown)}; known: {', '.join(self.to_dict())}")
        return replace(self, **changes)

    def digest(self) -> str:
        """Stable hash of the values, used to key generated-code caches."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def unit(cls, name: str) -> str:
        if name in cls.DERIVED_UNITS:
            return cls.DERIVED_UNITS[name]
        unit: str = {f.name: f.metadata["unit"] for f in fields(cls)}[name]
        return unit

    @classmethod
    def table(cls) -> list[tuple[str, str, str]]:
        """(name, unit, source) for every field."""
        return [(f.name, f.metadata["unit"], f.metadata["source"]) for f in fields(cls)]

    @classmethod
    def from_toml(cls, path: str | Path) -> GraspParams:
        """Read a flat TOML table ``name = value`` (SI units); missing keys keep their default."""
        path = Path(path)
        try:
            text = path.read_bytes().decode("utf-8")
        except UnicodeDecodeError as exc:  # TOML is UTF-8 by definition
            raise ParameterError(f"{path}: not a UTF-8 text file (byte {exc.start}), so not TOML") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ParameterError(f"{path}: not valid TOML: {exc}") from None
        known = {f.name for f in fields(cls)}
        for key in data:
            if key not in known:
                raise ParameterError(
                    f"unknown parameter {key!r} ({_where(path, text, key)}); known: {', '.join(sorted(known))}"
                )
        try:
            return cls(**data)
        except ParameterError as exc:
            bad = re.match(r"parameter '(\w+)'", str(exc))
            where = _where(path, text, bad.group(1)) if bad else str(path)
            raise ParameterError(f"{exc} ({where})") from None

    def to_toml(self, path: str | Path) -> None:
        write_text_atomic(path, tomli_w.dumps(self.to_dict()))


def _where(path: Path, text: str, key: str) -> str:
    for lineno, line in enumerate(text.splitlines(), 1):
        if re.match(rf"\s*{re.escape(key)}\s*=", line):
            return f"file {path}, line {lineno}"
    return f"file {path}"
