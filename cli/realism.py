"""``grasp hysteresis``: the transmission's motor-angle/force loop with the jaw clamped."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import (
    JsonOpt,
    check_out_dir,
    check_preset,
    console,
    emit_json,
    fail,
    listing,
    preset_help,
)
from .provenance import record_run, write_json

SWEEP_DT = 10e-6
"""Euler step of the friction nodes in the sweep [s] (the model's default for it)."""

commands = typer.Typer()


def _plant_choice(value: str) -> str:
    check_preset(value)
    return value


@commands.command()
def hysteresis(
    out: Annotated[Path, typer.Option(help="Output folder (hysteresis.png, hysteresis.json).")],
    plant: Annotated[str, listing(typer.Option(callback=_plant_choice), preset_help("Plant preset:"))] = "paper",
    amplitude: Annotated[float, typer.Option(help="Motor sweep amplitude around the rest angle [rad].")] = 4.0,
    period: Annotated[
        float,
        typer.Option(
            help="Sweep period, 0.01 to 100 [s] (memory stays bounded; a 100 s sweep takes about half a minute)."
        ),
    ] = 1.0,
    as_json: JsonOpt = False,
) -> None:
    """Slow sinusoidal sweep of both motors with the jaw clamped: distal force against motor
    angle (PNG) and the loop width [N] against the realism reference's 2·T·sinh(μΦ) (JSON)."""
    from grasp_twin.analysis.plots import plot_hysteresis
    from grasp_twin.model.realism.hysteresis import MIN_STEPS_PER_PERIOD, clamped_sweep
    from grasp_twin.model.realism.presets import preset

    if not (amplitude > 0 and amplitude < 100):
        fail(f"must be in (0, 100) [rad], got {amplitude!r}", "--amplitude")
    shortest = MIN_STEPS_PER_PERIOD * SWEEP_DT
    if not (shortest <= period <= 100):  # the loop needs its steps; memory is bounded, time is ~period/10 s
        fail(f"must be in [{shortest:g}, 100] [s], got {period!r}", "--period")
    check_out_dir(out)
    try:
        sweep = clamped_sweep(preset(plant), amplitude=amplitude, period=period, dt=SWEEP_DT)
    except ValueError as exc:
        fail(str(exc), "--amplitude")
    summary = {"plant": plant, "amplitude_rad": amplitude, "period_s": period} | sweep.summary()
    png = plot_hysteresis(sweep, out / "hysteresis.png", title=f"{plant} plant, jaw clamped")
    write_json(out / "hysteresis.json", summary)
    record_run(out, "hysteresis", [out / "hysteresis.json", png])
    if as_json:
        emit_json(summary)
        return
    console.print(
        f"loop width {sweep.loop_width_N:.4g} N on the proximal tension "
        f"(2·T·sinh(μΦ) = {sweep.expected_loop_width_N:.4g} N at T = {sweep.tension_N:.4g} N, "
        f"μΦ = {sweep.mu_phi:.3g}); backlash {sweep.backlash_motor_rad:.3g} rad of motor, "
        f"{sweep.backlash_jaw_rad:.3g} rad of jaw; force loop {sweep.force_width_N:.3g} N wide"
    )
    console.print(f"wrote {png}, {out / 'hysteresis.json'}")
