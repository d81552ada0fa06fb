"""``grasp analyze``: closed-loop eigenvalues and modal margins of controllers, side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    EstimatorOpt,
    JsonOpt,
    ObservationOpt,
    ParamsOpt,
    PlantPresetOpt,
    SeedOpt,
    SensorsOpt,
    SetOpt,
    at_least,
    check_out_dir,
    console,
    emit_json,
    fail,
    listing,
    load_params,
    loop_parts,
    path_controller,
    plant_errors,
    typed_settings,
    unit_table,
)
from .common import controllers as registered_controllers
from .provenance import record_run, write_json

commands = typer.Typer()

LINEAR_LAWS = ("lqr", "pid", "policy", "residual")


def _spec(name: str, pairs: list[str] | None):
    from grasp_twin.oracle.registry import ControllerSpec, _classes

    base, fixed = path_controller(name, "CONTROLLER")
    if base == "residual" and "path" not in fixed:
        fail("the residual needs its folder: residual:PATH", "CONTROLLER")
    if base not in LINEAR_LAWS:
        fail(
            f"{name!r} has no linear law to analyse; choose {', '.join(LINEAR_LAWS)}, policy:PATH or residual:PATH",
            "CONTROLLER",
        )
    cls = _classes(base)[0]
    settings = typed_settings(cls, pairs, fixed, where="--set" if pairs else "CONTROLLER")
    return ControllerSpec(base, dict(fixed.items()) | settings)


def _cell(v: float | None, fmt: str = ".3g") -> str:
    """A margin or frequency of the JSON record; null there is no crossover (∞)."""
    return "∞" if v is None else format(v, fmt)


def _num(v: float | None, fmt: str = ".3g") -> str:
    return "–" if v is None else format(v, fmt)


@commands.command()
def analyze(
    controllers: Annotated[
        list[str],
        listing(
            typer.Argument(),
            lambda: (
                f"One or more of the controllers with a linear law: {registered_controllers().listing(LINEAR_LAWS)}."
            ),
        ),
    ],
    seed: SeedOpt = 0,
    points: Annotated[
        int,
        typer.Option(
            callback=at_least(1, "points", maximum=100),
            help="Operating points: θ_ref of the seed's reference at K instants "
            "evenly over 3 s, the reference held there (at most 100).",
        ),
    ] = 5,
    gain_margin: Annotated[float, typer.Option(help="Flag a modal loop whose gain margin is below this [dB].")] = 6.0,
    phase_margin: Annotated[
        float, typer.Option(help="Flag a modal loop whose phase margin is below this [deg].")
    ] = 30.0,
    settings: SetOpt = None,
    params_file: ParamsOpt = None,
    plant_preset: PlantPresetOpt = None,
    sensors: SensorsOpt = "ideal",
    observation: ObservationOpt = "full",
    estimator: EstimatorOpt = "none",
    out: Annotated[Path | None, typer.Option(help="Folder for analysis.json.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Linearise each controller with its estimator, the sensors and the plant at rest points along a
    reference; closed-loop eigenvalues, spectral radius, and the gain and phase margins of the force
    (common-mode) and jaw (differential-mode) loops broken at the plant input. Flags instability and
    margins below the thresholds. Coulomb friction is excluded, as `grasp linearize` excludes it."""
    from grasp_twin.oracle.registry import make_controller
    from grasp_twin.oracle.stability import NoRestPoint, Thresholds, Undetectable, operating_points
    from grasp_twin.oracle.stability import analyze as run_analysis

    if len(set(controllers)) != len(controllers):
        fail(f"each controller once: {' '.join(controllers)} names one twice", "CONTROLLERS")
    if settings and len(controllers) > 1:
        fail("--set applies to one controller; give one CONTROLLER with it", "--set")
    try:
        thresholds = Thresholds(gain_margin=gain_margin, phase_margin=phase_margin)
    except ValueError as exc:
        fail(str(exc), "--gain-margin/--phase-margin")
    specs = [_spec(c, settings) for c in controllers]
    design = load_params(params_file)
    thetas = operating_points(seed, points)
    parts = loop_parts(design, "sign", None, None, plant_preset, None, 0, None, sensors, observation, estimator, thetas)
    if out is not None:
        check_out_dir(out)
    results: dict[str, Any] = {}
    with plant_errors():
        for name, spec in zip(controllers, specs):
            ctrl = make_controller(spec, design)
            rows = []
            for theta in thetas:  # a point where the loop has no rest is flagged, the others still analysed
                try:
                    res = run_analysis(
                        ctrl, [theta], parts.plants[0], design, parts.sensors, parts.estimator, thresholds
                    )
                except NoRestPoint as exc:
                    rows.append(_no_rest(theta, str(exc)))
                    continue
                except Undetectable as exc:
                    fail(str(exc), "--estimator")
                except TypeError as exc:  # a controller without a linear law (e.g. a residual holding its correction)
                    fail(str(exc), name)
                rows.append(res[0].summary())
            results[name] = rows
    record = {
        "seed": seed,
        "thetas_rad": thetas,
        "thresholds": {"gain_margin_dB": gain_margin, "phase_margin_deg": phase_margin},
        "loop": parts.describe(),
        "coulomb": "excluded (viscous friction only)",
        "controllers": results,
        "flagged": {n: sum(bool(r["flags"]) for r in rs) for n, rs in results.items()},
    }
    if out is not None:
        write_json(out / "analysis.json", record)
        record_run(out, "analyze", [out / "analysis.json"])
    if as_json:
        emit_json(record)
        return
    table = unit_table(
        f"Closed loop at rest points of reference {seed} ({parts.preset} plant, {sensors} sensors, "
        f"{observation} observation, estimator {estimator}); flagged: GM < {gain_margin:g} dB, "
        f"PM < {phase_margin:g}°, ρ ≥ 1",
        [
            ("θ_ref", "rad"),
            ("ρ", "–"),
            ("ζ min", "–"),
            ("ω_n at ζ min", "rad/s"),
            ("GM common", "dB"),
            ("PM common", "deg"),
            ("GM diff", "dB"),
            ("PM diff", "deg"),
        ],
        label="controller",
    )
    table.add_column("flags")
    for name, rows in results.items():
        for r in rows:
            if "no rest" in r["codes"]:
                table.add_row(name, f"{r['theta_rad']:+.3f}", *["–"] * 7, "no rest")
                continue
            m = r["margins"]
            table.add_row(
                name,
                f"{r['theta_rad']:+.3f}",
                f"{r['spectral_radius']:.4f}",
                _num(r["least_damped"]["damping"]),
                _num(r["least_damped"]["frequency_rad_s"], ".4g"),
                _cell(m["common"]["gain_dB"]),
                _cell(m["common"]["phase_deg"]),
                _cell(m["differential"]["gain_dB"]),
                _cell(m["differential"]["phase_deg"]),
                ", ".join(r["codes"]) or "ok",
            )
    console.print(table)
    console.print(
        "flags: no rest (the loop holds no rest near the point: a limit cycle or a drift), unstable (ρ > 1), "
        "marginal (ρ = 1: an integrator the plant cannot reach), GM/PM MODE (gain/phase margin below the "
        "threshold), GM↓ MODE (a gain decrease within the gain threshold destabilises); the sentences are in "
        "--json"
    )
    if out is not None:
        console.print(f"wrote {out / 'analysis.json'}")


def _no_rest(theta: float, why: str) -> dict[str, Any]:
    """A point's record where the loop has no rest to linearise at (its figures null, the reason flagged)."""
    return {
        "theta_rad": theta,
        "spectral_radius": None,
        "least_damped": None,
        "margins": None,
        "poles": [],
        "flags": [f"no rest: {why}"],
        "codes": ["no rest"],
    }
