"""``grasp identify``: fit friction and stiffness to a logged run of proximal signals."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from .common import (
    JsonOpt,
    ParamsOpt,
    SetOpt,
    check_out_dir,
    console,
    emit_json,
    fail,
    load_params,
    typed_settings,
    unit_table,
)
from .provenance import record_run, write_json

app = typer.Typer()  # grasp_twin.cli.app merges it into `grasp`


def _fit_names(text: str) -> tuple[str, ...]:
    from grasp_twin.model.symbolic.coefficients import PARAM_NAMES

    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        fail(f"name at least one parameter, e.g. tau_c_m,b_m,E; got {text!r}", "--fit")
    unknown = [n for n in names if n not in PARAM_NAMES]
    if unknown:
        fail(f"unknown parameter(s) {', '.join(unknown)}; fields are {', '.join(PARAM_NAMES)}", "--fit")
    if len(set(names)) != len(names):
        fail(f"a parameter is named twice in {text!r}", "--fit")
    return names


@app.command()
def identify(
    log: Annotated[
        Path,
        typer.Option(
            "--log",
            help="trajectory.csv of a run (grasp simulate); only the motor "
            "angles, velocities, currents and voltages are read.",
        ),
    ],
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("runs/identify"),
    fit: Annotated[
        str,
        typer.Option(
            help="Fields of GraspParams to fit, comma-separated (E carries the tendon stiffness k_w = E·A·α/L_w)."
        ),
    ] = "tau_c_m,b_m,E",
    params_file: ParamsOpt = None,
    settings: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Least-squares fit of motor friction and tendon stiffness to proximal signals, with confidence
    intervals and an identifiability report (identify.json, identify.md, params.toml under --out).

    The nominal values are --params (default: the paper's); the fit estimates relative factors around them.
    """
    from grasp_twin.model.atomic import write_text_atomic
    from grasp_twin.model.estimation.identify import IdentifySettings, LogError, read_log, table
    from grasp_twin.model.estimation.identify import identify as run_identify

    names = _fit_names(fit)
    nominal = load_params(params_file)
    zero = [n for n in names if getattr(nominal, n) == 0.0]
    if zero:
        fail(
            f"{', '.join(zero)} = 0 in the nominal parameters: the fit scales nominal values; give a nonzero start",
            "--fit",
        )
    s = IdentifySettings(**typed_settings(IdentifySettings, settings))
    try:
        data = read_log(log, min_rows=2 * s.min_window + 1)
    except LogError as exc:
        fail(str(exc), "--log")
    check_out_dir(out)
    try:
        res = run_identify(data, nominal, names, s)
    except LogError as exc:
        fail(str(exc), "--log")
    write_json(out / "identify.json", res.to_dict())
    write_text_atomic(out / "identify.md", table(res))
    res.params.to_toml(out / "params.toml")
    record_run(out, "identify", [out / "identify.json", out / "identify.md", out / "params.toml"])
    if as_json:
        emit_json(res.to_dict())
        return
    level = int(round(100 * s.confidence))
    t = unit_table(
        f"identified from {log}",
        [("nominal", "SI"), ("estimate", "SI"), (f"{level} % low", "SI"), (f"{level} % high", "SI"), ("factor", "–")],
        label="parameter [unit]",
    )
    for e in res.estimates:
        cells = (f"{e.low:.4g}", f"{e.high:.4g}") if e.identifiable else ("not identifiable", "")
        t.add_row(escape(f"{e.name} [{e.unit}]"), f"{e.nominal:.4g}", f"{e.value:.4g}", *cells, f"{e.factor:.4f}")
    console.print(t)
    rep = res.report
    for u in rep["identifiability"]["unidentifiable"]:
        console.print(f"not separable: {', '.join(u['parameters'])} ({u['why']})")
    for c in rep["identifiability"]["correlated"]:
        console.print(f"correlated: {' and '.join(c['parameters'])} (ρ = {c['correlation']:.3f})")
    console.print(f"not seen by the proximal common mode: {', '.join(rep['sensitivity']['not_seen'])}")
    d = rep["data"]
    console.print(
        f"{d['in_windows']} of {d['intervals']} intervals used in {d['windows']} windows; wrote "
        f"{out / 'identify.json'}, {out / 'identify.md'}, {out / 'params.toml'}"
    )
