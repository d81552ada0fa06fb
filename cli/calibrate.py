"""``grasp bench-log`` and ``grasp calibrate``: an instrument's bench log, and the fit of its parameters."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from .common import (
    JsonOpt,
    ParamsOpt,
    PlantParamsOpt,
    PlantPresetOpt,
    PlantSeedOpt,
    PlantSpreadOpt,
    SetOpt,
    at_least,
    check_out_dir,
    check_preset,
    console,
    emit_json,
    fail,
    load_params,
    typed_settings,
    unit_table,
)
from .provenance import record_run, write_json

app = typer.Typer()  # grasp_twin.cli.app merges it into `grasp`


@app.command("bench-log")
def bench_log(
    out: Annotated[Path, typer.Option(help="The bench log to write (CSV).")] = Path("runs/bench/bench.csv"),
    plant_preset: PlantPresetOpt = None,
    plant_index: Annotated[
        int | None,
        typer.Option(
            "--plant-index",
            callback=at_least(0, "–", maximum=999),
            help="Plant k of the randomised plants of --plant-seed around --plant (as `grasp evaluate --plants` "
            "draws them); without it the preset itself.",
        ),
    ] = None,
    plant_seed: PlantSeedOpt = 0,
    plant_spread: PlantSpreadOpt = None,
    plant_params_file: PlantParamsOpt = None,
    params_file: ParamsOpt = None,
    seed: Annotated[
        int, typer.Option(callback=at_least(0, "–"), help="Seed of the sensors' and the fixture's noise.")
    ] = 0,
    settings: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run the scripted bench routine on a simulated instrument and write its bench log: the motor
    encoders and currents through the realistic sensors beside a fixture's jaw angle and load cell.

    The plant is --plant-params, or the --plant preset (default realistic), or with --plant-index plant k
    drawn around it; the routine's PID is designed on --params (default: the paper's). --set takes the
    routine's fields (oracle.bench_routine.BenchRoutine), e.g. --set hold=0.1 --set cycles=2.
    """
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.model.realism.presets import preset, records
    from grasp_twin.model.realism.randomize import NoPlant, PlantDistribution
    from grasp_twin.oracle.bench_routine import BenchRoutine, run_bench

    check_preset(plant_preset)
    if plant_params_file is not None and (plant_preset is not None or plant_index is not None):
        fail("give either --plant-params (one plant of your own) or --plant/--plant-index, not both", "--plant-params")
    if plant_spread is not None and plant_index is None:
        fail("scales the spread of a drawn plant; give --plant-index too", "--plant-spread")
    name = plant_preset or "realistic"
    if plant_params_file is not None:
        plant = Plant(load_params(plant_params_file, "--plant-params"), records("realistic")[1])
    elif plant_index is None:
        plant = preset(name)
    else:
        try:
            dist = PlantDistribution(name, spread_scale=1.0 if plant_spread is None else plant_spread)
            plant = dist.plant(plant_seed, plant_index)
        except (NoPlant, ValueError) as exc:
            fail(str(exc), "--plant-spread" if "spread" in str(exc) else "--plant-index")
    routine = BenchRoutine(**typed_settings(BenchRoutine, settings))
    check_out_dir(out.parent)
    log = run_bench(plant, routine, load_params(params_file), seed=seed)
    log.write_csv(out)
    truth = out.with_suffix(".plant.toml")
    plant.params.to_toml(truth)  # what the bench cannot know, kept apart for studies
    record_run(out.parent, "bench-log", [out, truth])
    summary = {
        "log": str(out),
        "plant_params": str(truth),
        "rows": int(log.t.size),
        "holds": log.holds,
        "duration_s": log.duration,
    }
    if as_json:
        emit_json(summary)
        return
    console.print(
        f"wrote {out} ({log.t.size} rows, {log.holds} holds, {log.duration:.2f} s) and the plant's own "
        f"parameters {truth}"
    )


@app.command()
def calibrate(
    log: Annotated[Path, typer.Option("--log", help="A bench log (CSV; `grasp bench-log` writes one).")],
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/calibrate"),
    fit: Annotated[
        str | None,
        typer.Option(help="Fields of GraspParams to fit, comma-separated (default r_p,r_tip,E,eta,r_s,k_v,tau_c_m)."),
    ] = None,
    params_file: ParamsOpt = None,
    truth: Annotated[
        Path | None,
        typer.Option(
            help="The plant's own parameters (TOML; on the simulator, `grasp bench-log` writes them): the report "
            "adds each combination's error against them."
        ),
    ] = None,
    settings: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Fit an instrument's force path, jaw gearing and motor friction to a bench log, with confidence
    intervals (calibration.json, calibration.md and params.toml under --out).

    The nominal values and priors are --params (default: the paper's) and the parameter table's stated
    tolerances; params.toml is what --params of every model-based command reads.
    """
    from grasp_twin.model.atomic import write_text_atomic
    from grasp_twin.model.estimation.bench_log import BenchLogError, read_bench_log
    from grasp_twin.model.estimation.calibrate import CalibrateSettings, CalibrationError, table
    from grasp_twin.model.estimation.calibrate import calibrate as run_calibrate
    from grasp_twin.model.settings import SettingError

    nominal = load_params(params_file)
    pairs = dict(typed_settings(CalibrateSettings, settings))
    if fit is not None:
        pairs["fit"] = tuple(n.strip() for n in fit.split(",") if n.strip())
    try:
        s = CalibrateSettings(**pairs)
    except SettingError as exc:
        fail(str(exc), "--fit" if fit is not None else "--set")
    try:
        data = read_bench_log(log)
    except BenchLogError as exc:
        fail(str(exc), "--log")
    true = load_params(truth, "--truth") if truth is not None else None
    check_out_dir(out)
    try:
        cal = run_calibrate(data, nominal, s)
    except CalibrationError as exc:
        fail(str(exc), "--log")
    res = cal.to_dict()
    if true is not None:
        res |= cal.errors_against(true)
    write_json(out / "calibration.json", res)
    write_text_atomic(out / "calibration.md", table(cal))
    cal.params.to_toml(out / "params.toml")
    record_run(out, "calibrate", [out / "calibration.json", out / "calibration.md", out / "params.toml"])
    if as_json:
        emit_json(res)
        return
    level = int(round(100 * s.confidence))
    t = unit_table(
        f"calibrated from {log} ({cal.holds} holds, {cal.duration:.2f} s)",
        [
            ("nominal", "SI"),
            ("calibrated", "SI"),
            (f"{level} % low", "SI"),
            (f"{level} % high", "SI"),
            ("σ prior → after", "ln"),
        ],
        label="parameter [unit]",
    )
    for e in cal.fields:
        t.add_row(
            escape(f"{e.name} [{e.unit}]"),
            f"{e.nominal:.4g}",
            f"{e.value:.4g}",
            f"{e.low:.4g}",
            f"{e.high:.4g}",
            f"{e.prior_std:.3g} → {e.posterior_std:.3g}" + ("" if e.learned else " (prior)"),
        )
    console.print(t)
    for g, v in cal.gains.items():
        err = ""
        if true is not None:
            e, e0 = 100 * res["gain_errors"][g], 100 * res["nominal_gain_errors"][g]
            err = f", {e:+.2f} % against the plant (nominal {e0:+.1f} %)"
        console.print(f"{g}: {v['value']:.5g} (nominal {v['nominal']:.5g}, σ {100 * v['rel_std']:.2g} %{err})")
    console.print(f"wrote {out / 'calibration.json'}, {out / 'calibration.md'}, {out / 'params.toml'}")
