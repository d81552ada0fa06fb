"""``grasp hysteresis``: the transmission's motor-angle/force loop with the jaw clamped; ``grasp force-floor``:
what the force path's unseen geometry costs a controller blind to it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import (
    JsonOpt,
    PlantSeedOpt,
    at_least,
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


@commands.command("force-floor")
def force_floor(
    plant: Annotated[str, listing(typer.Option(callback=_plant_choice), preset_help("Plant preset:"))] = "realistic",
    plant_spread: Annotated[
        float, typer.Option("--plant-spread", help="Scale of every parameter's spread (1: the stated uncertainty).")
    ] = 1.0,
    plants: Annotated[
        int,
        typer.Option(
            callback=at_least(0, "plants", maximum=1000),
            help="Also list the geometry factor and holding window of plants 0 … K−1 of --plant-seed (at most 1000).",
        ),
    ] = 0,
    plant_seed: PlantSeedOpt = 0,
    as_json: JsonOpt = False,
) -> None:
    """What the force path's geometry r_p/r_tip, which no proximal signal tells, costs a controller blind to
    it (model.realism.force_path): the least share of the distribution's plants it loses (|F_g − F_ref| beyond
    the grasp's band at every believed force τ·F_ref), that share at τ = 1, and E|G − 1|, the expected floor
    on the mean force error with exact tensions; with --plants, each plant's G and the window of τ that holds it."""
    from grasp_twin.model.realism import force_path
    from grasp_twin.model.realism.randomize import PlantDistribution
    from grasp_twin.model.settings import SettingError
    from grasp_twin.model.task.loop import FORCE_BAND

    try:
        dist = PlantDistribution(plant, plant_spread)
        force_path.check_geometry_randomised(dist)
    except (SettingError, ValueError) as exc:
        fail(str(exc), "--plant-spread")
    nominal = dist.nominal.params
    floor = force_path.force_path_floor(dist, nominal.F_ref, FORCE_BAND)
    best = floor.best_scale
    drawn = dist.samples(plant_seed, plants) if plants else []
    factors = [force_path.geometry_factor(p.params, nominal) for p in drawn]
    windows = [force_path.holding_window(G, floor.band) for G in factors]
    rows = [
        {"plant": k, "G": G, "window": [lo, hi], "held_at_1": lo <= 1.0 <= hi, "held_at_best": lo <= best <= hi}
        for k, (G, (lo, hi)) in enumerate(zip(factors, windows))
    ]
    summary = {"plant": plant, "plant_spread": plant_spread, "force_band_N": FORCE_BAND, "F_ref_N": nominal.F_ref}
    summary |= floor.describe() | ({"plant_seed": plant_seed, "plants": rows} if plants else {})
    if as_json:
        emit_json(summary)
        return
    console.print(
        f"{plant} at spread {plant_spread:g}: ln G in [{floor.log_support[0]:.4f}, {floor.log_support[1]:.4f}]; "
        f"a controller blind to r_p/r_tip loses at least {100 * floor.lost_share:.2f} % of the plants "
        f"(at τ* = {best:.4f}; {100 * floor.lost_share_nominal:.2f} % aiming at F_ref); "
        f"E|G − 1| = {100 * floor.mean_error:.2f} % (the mean force error's floor with exact tensions)"
    )
    for k, (G, (lo, hi)) in enumerate(zip(factors, windows)):
        at_1, at_best = ("held" if lo <= t <= hi else "lost" for t in (1.0, best))
        console.print(
            f"plant {k}: G − 1 = {100 * (G - 1):+.2f} %, holds for τ in [{lo:.4f}, {hi:.4f}] "
            f"({at_1} at τ = 1, {at_best} at τ*)"
        )
