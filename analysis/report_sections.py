"""The report's sections, each read from the runs of the ``grasp`` commands it shows.

:func:`find_runs` finds the runs under the runs folder by their manifests (:mod:`model.manifest`),
each checked against its files, and groups them by kind; every reader takes that index and
returns a :class:`~analysis.report.Section` of the runs of its kinds. What it cannot find
becomes a "not run yet" line with the command that makes it. A folder whose manifest is missing
(a run from before manifests) or does not verify, and a file that is not valid JSON or not of
the expected shape, is named in a line of the section, never fatal. Plain data only: nothing
here imports the oracles or the learning code.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from grasp_twin.model.manifest import MANIFEST, REMADE, Manifest, ManifestError, read_manifest

from .report import Figure, Section, Table, count, git_commit, made_by, num, seeds_text, shipped, smoke
from .scaling import COLUMNS, scaling_rows

MAX_JSON_BYTES = 5_000_000
"""Larger JSON files are not opened while looking for benchmark results."""

RESULTS = {
    "demo": "controllers.json",
    "simulate": "metrics.json",
    "sweep-pareto": "pareto.json",
    "sweep-horizon": "horizon.json",
    "evaluate": "evaluation.json",
    "analyze": "analysis.json",
    "hysteresis": "hysteresis.json",
    "sweep-friction": "friction.json",
    "study-scaling": "scaling.json",
}
"""The file of each kind of run the report reads. Only to read a run its manifest names, and to say
which folders hold such a file without a manifest (runs from before manifests); never to find runs."""


@dataclass
class RunIndex:
    """The runs under a runs folder, found by their manifests and verified."""

    runs: dict[str, list[tuple[Path, Manifest]]] = field(default_factory=dict)
    """``{kind: [(folder, manifest)]}``, folders in path order."""
    refused: dict[str | None, list[str]] = field(default_factory=dict)
    """``{kind (None: not known): [why the folder was left out]}``."""
    covered: set[Path] = field(default_factory=set)
    """Every file a verified manifest names (resolved), and the manifests themselves."""

    def files(self, kind: str, name: str | None = None) -> list[Path]:
        """The files named ``name`` (default: the kind's :data:`RESULTS` file) of the runs of ``kind``,
        as their manifests name them (in subfolders too: ``plant-k/metrics.json``)."""
        name = name or RESULTS[kind]
        return [
            folder / rel for folder, m in self.runs.get(kind, []) for rel in sorted(m.files) if Path(rel).name == name
        ]

    def left_out(self, *kinds: str | None) -> list[str]:
        """The lines of the folders of these kinds left out, for their section."""
        return [f"left out {line}" for k in kinds for line in self.refused.get(k, [])]


def find_runs(runs: Path, skip: Path) -> RunIndex:
    """Every folder under ``runs`` (``skip`` excepted: the report's own) with a manifest that
    verifies; the others, and folders holding a run's file without a manifest, as refused lines."""
    skip, index = skip.resolve(), RunIndex()
    for path in sorted(runs.rglob(MANIFEST)):
        if skip in path.resolve().parents or not path.is_file():
            continue
        try:
            m = read_manifest(path.parent)
        except ManifestError as exc:
            try:  # the kind of a manifest that does not verify, to say so in its section
                kind = json.loads(path.read_text()).get("kind")
            except (OSError, UnicodeDecodeError, ValueError, AttributeError):
                kind = None
            why = str(exc).removeprefix(f"{path.parent}: ")  # the line names the folder once
            index.refused.setdefault(kind if kind in RESULTS else None, []).append(f"`{path.parent}`: {why}")
            continue
        index.runs.setdefault(m.kind, []).append((path.parent, m))
        index.covered |= {(path.parent / rel).resolve() for rel in m.files} | {path.resolve()}
    refused_folders = {Path(line.split("`")[1]).resolve() for lines in index.refused.values() for line in lines}
    verified = {folder.resolve(): m.kind for runs_of in index.runs.values() for folder, m in runs_of}
    for kind, name in RESULTS.items():
        for f in sorted(runs.rglob(name)):
            r = f.resolve()
            if not f.is_file() or skip in r.parents or r in index.covered or refused_folders & set(r.parents):
                continue
            owner = next((verified[p] for p in r.parents if p in verified), None)
            index.refused.setdefault(kind, []).append(
                f"`{f}`: not named by the manifest of its {owner!r} run, so not read"
                if owner
                else f"`{f.parent}`: no {MANIFEST}: {REMADE}"
            )
    return index


def _load(path: Path, section: Section, keys: Iterable[str] = ()) -> Any:
    """The JSON of ``path``, or None with a line in ``section`` saying why it was left out."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        section.blocks.append(f"left out `{path}`: not readable JSON ({type(exc).__name__})")
        return None
    missing = [k for k in keys if not isinstance(data, dict) or k not in data]
    if missing:
        section.blocks.append(f"left out `{path}`: no {', '.join(missing)}")
        return None
    return data


def _figure(section: Section, png: Path, title: str, lines: list[str], small: bool = False) -> None:
    if png.is_file() and png.stat().st_size > 0:
        section.blocks.append(Figure(title, png, lines, small))
    else:
        section.blocks.append(f"no figure `{png}` beside its JSON")


METRICS = [
    "force err mean [% of F_ref]",
    "force err max [N]",
    "angle err [% of stroke]",
    "angle err mean [rad]",
    "survived [episodes]",
    "compute median [ms]",
    "compute p99 [ms]",
]


def _pair(v: Any, scale: float = 1.0) -> str:
    """An evaluation's ``{"mean", "worst"}`` as ``mean / worst``, a count as ``k/n``, else the number."""
    if isinstance(v, dict) and "mean" in v:
        return "–" if v["mean"] is None else f"{num(v['mean'], scale)} / {num(v['worst'], scale)}"
    if isinstance(v, dict) and "count" in v:
        return f"{v['count']}/{v['of']}"
    if isinstance(v, bool):
        return f"{int(v)}/1"
    return num(v, scale)


def _metric_cells(m: dict[str, Any]) -> list[str]:
    return [
        _pair(m.get(k))
        for k in ("force_err_mean_pct", "force_err_max_N", "angle_err_pct", "angle_err_mean_rad", "survived")
    ] + [_pair(m.get(k), 1e3) for k in ("compute_median_s", "compute_p99_s")]


# --- trajectory following -------------------------------------------------------------------
def trajectories(index: RunIndex) -> Section:
    s = Section("trajectories", "Trajectory following: oracles, baselines and the learned policy")
    s.blocks += index.left_out("demo", "simulate")
    for f in index.files("demo"):
        rows = _load(f, s)
        if not isinstance(rows, dict) or not rows or not all(isinstance(r, dict) for r in rows.values()):
            continue
        steps = {r.get("steps") for r in rows.values()}
        rebuilt = f"grasp demo --out {f.parent}" + (f" --steps {steps.pop()}" if len(steps) == 1 else "")
        lines, label = made_by(f, rebuilt), smoke(f)
        _figure(s, f.parent / "controllers.png", f"every controller on one reference ({f.parent}){label}", lines)
        s.blocks.append(
            Table(
                f"every controller on one reference ({f.parent}); a single episode each{label}",
                ["controller"] + METRICS,
                [[n] + _metric_cells(r) for n, r in rows.items()],
                lines,
            )
        )
    episodes = []
    for f in index.files("simulate"):
        try:
            m = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            continue
        if not (isinstance(m, dict) and all(k in m for k in ("controller", "seed", "steps"))):
            continue
        rebuilt = (
            f"grasp simulate --controller {m['controller']} --seed {m['seed']} --steps {m['steps']}"
            + (f" --friction {m['friction']}" if m.get("friction", "sign") != "sign" else "")
            + f" --out {f.parent}"
        )
        episodes.append((f, m, made_by(f, rebuilt)))
        _figure(
            s, f.parent / "episode.png", f"{m['controller']}, reference {m['seed']} ({f.parent})", made_by(f, rebuilt)
        )
    if episodes:
        s.blocks.append(
            Table(
                "single episodes (`grasp simulate`)",
                ["run", "controller", "seed"] + METRICS,
                [[str(f.parent), m["controller"], str(m["seed"])] + _metric_cells(m) for f, m, _ in episodes],
                [line for *_, ls in episodes for line in ls],
            )
        )
    if not any(isinstance(b, (Table, Figure)) for b in s.blocks):
        s.missing.append("grasp demo  (or: grasp simulate --controller cmaes --out runs/simulate/cmaes)")
    return s


# --- the CMA-ES studies ---------------------------------------------------------------------
# the full sweeps: minutes of the oracle at its budget (10-20 ms a step an episode), which is why
# `grasp demo` shows shipped full runs of them (measured with --workers 2 on 2 cores also busy with others)
PARETO_COST = "its defaults: 9 weights × 2 references × 1000 steps, ~4 min"
HORIZON_COST = "its defaults: H = 1 … 10 × 2 references × 1000 steps, ~2 min"


def budget_text(res: dict[str, Any]) -> str:
    """The oracle and search budget a sweep's figures are of, as its JSON records them."""
    st = res.get("settings")
    if not isinstance(st, dict):
        return "oracle and budget not recorded"
    return f"{res.get('oracle', 'cmaes')}, λ = {num(st.get('popsize'))}, ≤ {num(st.get('generations'))} generations" + (
        f", H = {num(st['horizon'])}" if "horizon" in st else ""
    )


def _oracle_option(res: dict[str, Any]) -> str:
    return f" --oracle {res['oracle']}" if res.get("oracle", "cmaes") != "cmaes" else ""


def pareto(index: RunIndex) -> Section:
    s = Section("pareto", "The Pareto curve of the CMA-ES oracle and its knee")
    s.blocks += index.left_out("sweep-pareto")
    for f in index.files("sweep-pareto"):
        res = _load(f, s, ("front", "knee", "seeds", "steps"))
        if res is None or not res["front"]:
            continue
        w = [r["w_F"] for r in res["front"]]
        rebuilt = (
            f"grasp sweep pareto --weights {w[0]:g}:{w[-1]:g}:{len(w)} --seeds {seeds_text(res['seeds'])} "
            f"--steps {res['steps']}{_oracle_option(res)} --out {f.parent}"
        )
        lines, label = made_by(f, rebuilt), smoke(f) + shipped(f)
        knee = res["knee"].get("w_F")
        _figure(
            s,
            f.parent / "pareto.png",
            f"Pareto front over w_F (w_θ = {res.get('w_theta', 1.0)}), knee ★ at w_F = {num(knee)} 1/N{label}",
            lines,
        )
        refs = count(len(res["seeds"]), "reference")
        s.blocks.append(
            Table(
                f"Pareto front ({budget_text(res)}; {refs} × {res['steps']} steps); knee at "
                f"w_F = {num(knee)} 1/N{label}",
                [
                    "w_F [1/N]",
                    "Σ angle err [rad·steps]",
                    "Σ force err [N·steps]",
                    "angle err [% of stroke]",
                    "force err max [N]",
                    "survived [share]",
                    "knee",
                ],
                [
                    [
                        num(r["w_F"]),
                        num(r["angle_err_sum_rad"]),
                        num(r["force_err_sum_N"]),
                        num(r["angle_err_pct"]),
                        num(r["force_err_max_N"]),
                        num(r["survived"]),
                        "★" if r["w_F"] == knee else "–",
                    ]
                    for r in res["front"]
                ],
                lines,
            )
        )
    if not any(isinstance(b, Table) for b in s.blocks):
        s.missing.append(f"grasp sweep pareto --oracle cmaes-fast --out runs/sweep/pareto  ({PARETO_COST})")
    return s


def horizon(index: RunIndex) -> Section:
    s = Section("horizon", "The horizon study of the CMA-ES oracle")
    s.blocks += index.left_out("sweep-horizon")
    for f in index.files("sweep-horizon"):
        res = _load(f, s, ("rows", "seeds", "steps"))
        if res is None or not res["rows"]:
            continue
        hs = ",".join(str(r["horizon"]) for r in res["rows"])
        lines = made_by(
            f,
            f"grasp sweep horizon --horizons {hs} --seeds {seeds_text(res['seeds'])} "
            f"--steps {res['steps']}{_oracle_option(res)} --out {f.parent}",
        )
        label = smoke(f) + shipped(f)
        _figure(
            s, f.parent / "horizon.png", f"angle error against the horizon H (labels: compute per step){label}", lines
        )
        refs = count(len(res["seeds"]), "reference")
        s.blocks.append(
            Table(
                f"CMA-ES against the horizon ({budget_text(res)}; {refs} × {res['steps']} steps){label}",
                [
                    "H [control steps]",
                    "angle err [% of stroke]",
                    "force err mean [% of F_ref]",
                    "force err max [N]",
                    "compute median [ms]",
                ],
                [
                    [
                        str(r["horizon"]),
                        num(r["angle_err_pct"]),
                        num(r["force_err_mean_pct"]),
                        num(r["force_err_max_N"]),
                        num(r["compute_median_s"], 1e3),
                    ]
                    for r in res["rows"]
                ],
                lines,
            )
        )
    if not any(isinstance(b, Table) for b in s.blocks):
        s.missing.append(f"grasp sweep horizon --oracle cmaes-fast --out runs/sweep/horizon  ({HORIZON_COST})")
    return s


# --- evaluations: the comparison tables and the estimator's errors ----------------------------
EVAL_KEYS = ("controller", "steps", "per_reference", "table")


def setup_of(res: dict[str, Any]) -> tuple:
    """What an evaluation ran on (plant preset and plants, sensors and channels, estimator,
    friction, references, steps): evaluations with the same setup share a table."""
    plants = res.get("plants") or {}
    dist = plants.get("distribution") or {}
    sensors = res.get("sensors") or {}
    est = (res.get("estimator") or {}).get("name")
    seeds = tuple(dict.fromkeys(r.get("seed") for r in res["per_reference"]))
    return (
        res.get("plant_preset") or "paper",
        plants.get("count"),
        plants.get("seed"),
        dist.get("spread_scale"),
        sensors.get("name", "ideal"),
        sensors.get("channels", "all"),
        est,
        res.get("friction", "sign"),
        res["steps"],
        seeds,
    )


def setup_text(key: tuple) -> str:
    preset, n_plants, seed, spread, sensors, channels, est, friction, steps, seeds = key
    plant = f"{preset} plant" + (
        f", {n_plants} randomised plants (plant seed {seed}, spread × {num(spread)})" if n_plants else ""
    )
    chan = "proximal channels only" if channels == "proximal" else f"{channels} channels"
    return (
        f"{plant}; {sensors} sensors, {chan}; estimator {est or 'none (the measured state)'}; "
        f"{count(len(seeds), 'reference')} ({seeds_text(list(seeds))}) × {steps} steps; {friction} friction"
    )


def evaluate_command(res: dict[str, Any], folder: Path) -> str:
    """The ``grasp evaluate`` command line that repeats an evaluation, from what it records."""
    preset, n_plants, seed, spread, sensors, channels, est, friction, steps, seeds = setup_of(res)
    settings = dict(res.get("settings") or {})
    name = res["controller"] + (f":{settings.pop('path')}" if "path" in settings else "")
    args = [f"--controller {name}", f"--seeds {seeds_text(list(seeds))}", f"--steps {steps}"]
    args += [f"--friction {friction}"] if friction != "sign" else []
    args += [f"--set {k}={v}" for k, v in settings.items()]
    args += [f"--plant {preset}"] if preset != "paper" or n_plants else []
    args += (
        [f"--plants {n_plants} --plant-seed {seed}"]
        + ([f"--plant-spread {spread:g}"] if spread not in (None, 1.0) else [])
        if n_plants
        else []
    )
    args += [f"--sensors {sensors}"] if sensors != "ideal" else []
    args += ["--observation proximal"] if channels == "proximal" else []
    args += [f"--estimator {est}"] if est else []
    return "grasp evaluate " + " ".join(args) + f" --out {folder}"


def _label(res: dict[str, Any]) -> str:
    settings = dict(res.get("settings") or {})
    path = settings.pop("path", None)
    extra = [f"{k}={v}" for k, v in settings.items()] + ([Path(path).name] if path else [])
    return res["controller"] + (f" ({', '.join(extra)})" if extra else "")


def read_evaluations(index: RunIndex, notes: Section) -> dict[tuple, list[tuple[Path, dict[str, Any]]]]:
    groups: dict[tuple, list[tuple[Path, dict[str, Any]]]] = {}
    notes.blocks += index.left_out("evaluate")
    for f in index.files("evaluate"):
        res = _load(f, notes, EVAL_KEYS)
        if res is None or not res["per_reference"]:
            continue
        groups.setdefault(setup_of(res), []).append((f, res))
    return groups


def _smoke_of(members: list[tuple[Path, dict[str, Any]]]) -> str:
    """The smoke-run label of a table of evaluations: that of its first smoke member, else ""."""
    return next((smoke(f) for f, _ in members if smoke(f)), "")


def _eval_table(key: tuple, members: list[tuple[Path, dict[str, Any]]]) -> list[Table | Figure]:
    labels = [_label(r) for _, r in members]
    rows = [
        [lab + (f" [{f.parent.name}]" if labels.count(lab) > 1 else "") + (" (smoke run)" if smoke(f) else "")]
        + _metric_cells(r["table"])
        for lab, (f, r) in zip(labels, members)
    ]
    lines = [f"{lab}: " + made_by(f, evaluate_command(r, f.parent))[0] for lab, (f, r) in zip(labels, members)]
    return [
        Table(
            setup_text(key) + " — mean / worst over the references" + _smoke_of(members),
            ["controller"] + METRICS,
            rows,
            lines,
        )
    ]


def comparisons(groups: dict[tuple, list], notes: Section) -> tuple[Section, Section]:
    paper = Section("paper", "Comparison on the paper's model")
    real = Section("realistic", "Comparison on the realistic preset (full and proximal-only observation)")
    ordered = sorted(groups.items(), key=lambda kv: (kv[0][0] != "paper", kv[0][5] == "proximal", str(kv[0])))
    for key, members in ordered:
        target = paper if key[0] == "paper" else real
        target.blocks += _eval_table(key, members)
        for f, res in members:
            _figure(
                target,
                f.parent / "evaluation.png",
                f"{_label(res)}: each reference's errors ({f.parent}){smoke(f)}",
                made_by(f, evaluate_command(res, f.parent)),
                small=True,
            )
    paper.blocks[:0] = notes.blocks
    if not any(k[0] == "paper" for k in groups):
        paper.missing.append("grasp evaluate --controller lqr  (and pid, mpc, cmaes, policy: one folder each)")
    real_keys = [k for k in groups if k[0] != "paper"]
    base = "grasp evaluate --controller lqr --plant realistic --plants 5 --plant-spread 0.25 --seeds 1000:1020"
    if not any(k[5] != "proximal" for k in real_keys):
        real.missing.append(f"{base} --out runs/realistic/full/lqr")
    if not any(k[5] == "proximal" for k in real_keys):
        real.missing.append(
            f"{base} --sensors realistic --observation proximal --estimator ekf --out runs/realistic/proximal/lqr"
        )
    return paper, real


EST_KEYS = ("est_theta_g_err_mean_rad", "est_theta_g_err_max_rad", "est_F_g_err_mean_N", "est_F_g_err_max_N")
EST_GRIP_KEYS = (
    "est_grip_torque_err_mean_mNm",
    "est_grip_torque_err_rms_mNm",
    "est_tension_err_mean_N",
    "est_tension_err_max_N",
)


def estimator_errors(groups: dict[tuple, list]) -> Section:
    s = Section("estimator", "The estimator's errors against the true plant")
    for key, members in sorted(groups.items(), key=lambda kv: str(kv[0])):
        have = [(f, r) for f, r in members if all(k in r["table"] for k in EST_KEYS)]
        if not have:
            continue
        s.blocks.append(
            Table(
                setup_text(key) + " — mean / worst over the references" + _smoke_of(have),
                ["controller", "θ̂_g err mean [mrad]", "θ̂_g err max [mrad]", "F̂_g err mean [N]", "F̂_g err max [N]"]
                + ["τ̂_grip err mean [mN·m]", "τ̂_grip err rms [mN·m]", "T̂ err mean [N]", "T̂ err max [N]"],
                [
                    [
                        _label(r),
                        _pair(r["table"][EST_KEYS[0]], 1e3),
                        _pair(r["table"][EST_KEYS[1]], 1e3),
                        _pair(r["table"][EST_KEYS[2]]),
                        _pair(r["table"][EST_KEYS[3]]),
                    ]
                    # the grip-torque and tension errors: "–" in an evaluation from before them
                    + [_pair(r["table"].get(k)) for k in EST_GRIP_KEYS]
                    for _, r in have
                ],
                [f"{_label(r)}: " + made_by(f, evaluate_command(r, f.parent))[0] for f, r in have],
            )
        )
    if not s.blocks:
        s.missing.append(
            "grasp evaluate --controller lqr --plant realistic --sensors realistic --observation proximal "
            "--estimator ekf --out runs/realistic/proximal/lqr"
        )
    return s


# --- the linearised modes (computed, not read) ---------------------------------------------------
def linear_modes() -> Section:
    s = Section("modes", "Linearised modes at the equilibrium holding F_ref (θ_g = 0; Coulomb terms excluded)")
    from grasp_twin.model.realism.presets import PRESETS, preset  # noqa: PLC0415 (the model and CasADi: only here)
    from grasp_twin.model.symbolic.linearize import linearize, modes  # noqa: PLC0415 (as above)

    commit = git_commit()
    for name in PRESETS:
        try:
            plant = preset(name)
            ms = modes(linearize(plant.params, theta_g=0.0, options=plant.options))
        except Exception as exc:  # noqa: BLE001 (a preset with no equilibrium is a line of the report, not a crash)
            s.blocks.append(f"{name}: not linearised ({type(exc).__name__}: {exc})")
            continue
        cmd = (
            "grasp linearize --theta 0 --json"
            if name == "paper"
            else 'python -c "from grasp_twin.model.realism.presets import preset; '
            "from grasp_twin.model.symbolic.linearize import linearize, modes; "
            f"p = preset('{name}'); print(modes(linearize(p.params, options=p.options)))\""
        )
        rows = [
            [
                str(i + 1),
                (f"{m.eigenvalue.real:.4g} {'+' if m.eigenvalue.imag >= 0 else '−'} {abs(m.eigenvalue.imag):.4g}j"),
                num(m.frequency, digits=4),
                "–" if m.damping != m.damping else num(m.damping),
            ]
            for i, m in enumerate(ms)
        ]
        s.blocks.append(
            Table(
                f"{name} preset ({len(ms)} states)",
                ["mode", "eigenvalue [1/s]", "ω_n [rad/s]", "ζ [–]"],
                rows,
                [
                    (
                        f"computed by model/symbolic/linearize.py `modes` when the report was built: `{cmd}`; "
                        f"commit `{commit or 'unknown'}`"
                    )
                ],
            )
        )
    return s


# --- closed-loop analysis (``grasp analyze``) -------------------------------------------------
ANALYZE_FILES = ("analysis.json", "analyze.json")
"""What ``grasp analyze CONTROLLER… --out DIR`` writes (``analysis.json``; ``analyze.json`` accepted too)."""


def _scalar(v: Any) -> bool:
    return v is None or isinstance(v, (str, int, float, bool))


def _cell(v: Any) -> str:
    if isinstance(v, list) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
        return f"{v[0]:.4g} {'+' if v[1] >= 0 else '−'} {abs(v[1]):.4g}j"  # a complex number as [re, im]
    if isinstance(v, list) and len(v) <= 6 and all(_scalar(x) for x in v):
        return ", ".join(num(x) for x in v) or "–"
    return num(v) if _scalar(v) else json.dumps(v)[:60]


def generic_tables(obj: Any, title: str, depth: int = 0) -> list[tuple[str, list[str], list[list[str]]]]:
    """Tables of a JSON document of unknown layout: every list of flat records, and every mapping
    of names to flat records, becomes one table (``title`` is its path in the document)."""
    out: list[tuple[str, list[str], list[list[str]]]] = []
    if depth > 4:
        return out

    def flat(r: Any) -> bool:
        return (
            isinstance(r, dict)
            and bool(r)
            and sum(_scalar(v) or (isinstance(v, list) and len(v) <= 6) for v in r.values()) >= max(1, len(r) // 2)
        )

    def cols_of(records: Iterable[dict]) -> list[str]:
        return list(dict.fromkeys(k for r in records for k, v in r.items() if _scalar(v) or isinstance(v, list)))

    if isinstance(obj, list) and obj and all(flat(r) for r in obj):
        cols = cols_of(obj)
        out.append((title, cols, [[_cell(r.get(c)) for c in cols] for r in obj]))
    elif isinstance(obj, dict):
        if len(obj) > 1 and all(flat(v) for v in obj.values()):
            cols = cols_of(obj.values())
            out.append((title, ["name"] + cols, [[k] + [_cell(r.get(c)) for c in cols] for k, r in obj.items()]))
        for k, v in obj.items():
            if isinstance(v, (dict, list)):
                out += generic_tables(v, f"{title} › {k}", depth + 1)
    return [t for t in out if t[2] and t[1]]


def _margin(v: Any) -> str:
    return "∞" if v is None else num(v)  # null in the record: the loop has no such crossover


def _analyze_blocks(f: Path, res: dict[str, Any]) -> list[Table | str] | None:
    """The table of ``grasp analyze``'s record (None if ``res`` is not one): a row per controller and
    operating point, the closed loop's spectral radius, least damping and the modal loops' margins."""
    ctrls = res.get("controllers")
    if not (isinstance(ctrls, dict) and ctrls and all(isinstance(v, list) for v in ctrls.values())):
        return None
    th = res.get("thresholds") or {}
    loop = res.get("loop") or {}
    sensors, est = loop.get("sensors") or {}, (loop.get("estimator") or {}).get("name")
    args = [
        *ctrls,
        f"--seed {res.get('seed', 0)}",
        f"--points {len(res.get('thetas_rad') or []) or 5}",
        f"--gain-margin {th.get('gain_margin_dB', 6.0):g}",
        f"--phase-margin {th.get('phase_margin_deg', 30.0):g}",
    ]
    args += [f"--plant {loop['preset']}"] if loop.get("preset", "paper") != "paper" else []
    args += [f"--sensors {sensors['name']}"] if sensors.get("name", "ideal") != "ideal" else []
    args += ["--observation proximal"] if sensors.get("channels") == "proximal" else []
    args += [f"--estimator {est}"] if est else []
    lines = made_by(f, "grasp analyze " + " ".join(args) + f" --out {f.parent}")
    rows, flagged = [], []
    try:
        for name, points in ctrls.items():
            for r in points:
                if "no rest" in (r.get("codes") or []):  # nothing to linearise at: no figures, the flag
                    rows.append([name, num(r.get("theta_rad")), *["–"] * 7, "no rest"])
                    flagged += [f"{name} at θ_ref = {num(r.get('theta_rad'))} rad: {s}" for s in r.get("flags") or []]
                    continue
                m, least = r.get("margins") or {}, r.get("least_damped") or {}
                com, dif = m.get("common") or {}, m.get("differential") or {}
                rows.append(
                    [
                        name,
                        num(r.get("theta_rad")),
                        num(r.get("spectral_radius"), digits=5),
                        num(least.get("damping")),
                        num(least.get("frequency_rad_s"), digits=4),
                        _margin(com.get("gain_dB")),
                        _margin(com.get("phase_deg")),
                        _margin(dif.get("gain_dB")),
                        _margin(dif.get("phase_deg")),
                        ", ".join(r.get("codes") or []) or "ok",
                    ]
                )
                flagged += [f"{name} at θ_ref = {num(r.get('theta_rad'))} rad: {s}" for s in r.get("flags") or []]
    except (AttributeError, TypeError):
        return None
    title = (
        f"closed loop at rest points of reference {res.get('seed')} ({loop.get('preset', 'paper')} plant, "
        f"{sensors.get('name', 'ideal')} sensors, {sensors.get('channels', 'all')} channels, estimator "
        f"{est or 'none'}); flagged: GM < {num(th.get('gain_margin_dB'))} dB, PM < "
        f"{num(th.get('phase_margin_deg'))}°, ρ ≥ 1"
    )
    cols = [
        "controller",
        "θ_ref [rad]",
        "ρ [–]",
        "ζ min [–]",
        "ω_n at ζ min [rad/s]",
        "GM common [dB]",
        "PM common [deg]",
        "GM differential [dB]",
        "PM differential [deg]",
        "flags",
    ]
    blocks: list[Table | str] = [Table(title, cols, rows, lines)] if rows else []
    blocks += [f"flagged: {line}" for line in flagged]
    return blocks


def closed_loop(index: RunIndex) -> Section:
    s = Section("analysis", "Closed-loop analysis: eigenvalues, damping, gain and phase margins")
    s.blocks += index.left_out("analyze")
    for name in ANALYZE_FILES:
        for f in index.files("analyze", name):
            res = _load(f, s)
            if res is None:
                continue
            blocks = _analyze_blocks(f, res) if isinstance(res, dict) else None
            if blocks is None:  # another layout: every table in it
                lines = made_by(f, None)
                blocks = [Table(t, c, r, lines) for t, c, r in generic_tables(res, f.parent.name)]
            s.blocks += blocks
            for png in sorted(f.parent.glob("*.png")):
                _figure(s, png, f"{png.stem} ({f.parent})", made_by(f, None))
    if not any(isinstance(b, (Table, Figure)) for b in s.blocks):
        s.missing.append("grasp analyze lqr pid policy --out runs/analyze  (writes analysis.json)")
    return s


# --- the transmission: hysteresis and the friction sweep ----------------------------------------
def hysteresis(index: RunIndex) -> Section:
    s = Section("hysteresis", "The transmission's hysteresis loop (jaw clamped)")
    s.blocks += index.left_out("hysteresis")
    rows, lines = [], []
    for f in index.files("hysteresis"):
        h = _load(f, s, ("plant", "loop_width_N", "expected_loop_width_N"))
        if h is None:
            continue
        rebuilt = (
            f"grasp hysteresis --plant {h['plant']} --amplitude {h.get('amplitude_rad', 4.0):g} "
            f"--period {h.get('period_s', 1.0):g} --out {f.parent}"
        )
        ls = made_by(f, rebuilt)
        _figure(s, f.parent / "hysteresis.png", f"grasp force against motor angle, {h['plant']} plant{smoke(f)}", ls)
        rows.append(
            [
                h["plant"],
                num(h["loop_width_N"]),
                num(h["expected_loop_width_N"]),
                num(h.get("backlash_motor_rad")),
                num(h.get("backlash_jaw_rad")),
                num(h.get("force_width_N")),
                num(h.get("mu_phi")),
                num(h.get("tension_N")),
            ]
        )
        lines += [f"{h['plant']}: {ls[0]}"]
    if rows:
        s.blocks.append(
            Table(
                "loop width against the realism reference's 2·T·sinh(μΦ)",
                [
                    "plant",
                    "loop width [N]",
                    "2·T·sinh(μΦ) [N]",
                    "backlash at the motor [rad]",
                    "backlash at the jaw [rad]",
                    "force loop [N]",
                    "μΦ [–]",
                    "holding tension T [N]",
                ],
                rows,
                lines,
            )
        )
    else:
        s.missing.append("grasp hysteresis --plant realistic --out runs/hysteresis")
    return s


def friction_sweep(index: RunIndex) -> Section:
    s = Section("friction", "Every controller against the tendon-path friction μΦ")
    s.blocks += index.left_out("sweep-friction")
    for f in index.files("sweep-friction"):
        res = _load(f, s, ("rows", "seeds", "steps", "observation"))
        if res is None or not res["rows"]:
            continue
        names = ",".join(dict.fromkeys(r["controller"] for r in res["rows"]))
        mus = ",".join(f"{m:g}" for m in dict.fromkeys(r["mu_phi"] for r in res["rows"]))
        lines = made_by(
            f,
            f"grasp sweep friction --controllers {names} --mu-phi {mus} --observation "
            f"{res['observation']} --seeds {seeds_text(res['seeds'])} --steps {res['steps']} "
            f"--out {f.parent}",
        )
        title = (
            f"{res.get('preset', 'realistic')} plant, {res['observation']} observation, "
            f"{count(len(res['seeds']), 'reference')} × {res['steps']} steps{smoke(f)}"
        )
        _figure(s, f.parent / "friction.png", title, lines)
        s.blocks.append(
            Table(
                title,
                [
                    "controller",
                    "μΦ [–]",
                    "force err mean [% of F_ref]",
                    "force err max [N]",
                    "angle err [% of stroke]",
                    "survived [share]",
                ],
                [
                    [
                        r["controller"],
                        num(r["mu_phi"]),
                        num(r["force_err_mean_pct"]),
                        num(r["force_err_max_N"]),
                        num(r["angle_err_pct"]),
                        num(r["survived"]),
                    ]
                    for r in res["rows"]
                ],
                lines,
            )
        )
    if not any(isinstance(b, Table) for b in s.blocks):
        s.missing.append("grasp sweep friction --out runs/sweep/friction")
    return s


# --- learning: the scaling study, the policies' size and latency ----------------------------------
def scaling(index: RunIndex) -> Section:
    s = Section("scaling", "The scaling study: IQL against data and updates")
    s.blocks += index.left_out("study-scaling")
    for f in index.files("study-scaling"):
        res = _load(f, s, ("study", "cells"))
        if res is None or not res["cells"]:
            continue
        st = res["study"]
        rebuilt = (
            f"grasp study scaling --dataset {st.get('dataset')} --episodes "
            f"{','.join(str(e) for e in res.get('episodes', []))} --updates "
            f"{','.join(str(u) for u in res.get('updates', []))} --eval-seeds "
            f"{seeds_text(st.get('eval_seeds', []))} --eval-steps {st.get('eval_steps')} --out {f.parent}"
        )
        lines = made_by(f, rebuilt)
        _figure(s, f.parent / "scaling.png", f"held-out angle error and return against updates ({f.parent})", lines)
        try:
            rows = scaling_rows(res["cells"])
        except (KeyError, TypeError) as exc:
            s.blocks.append(f"left out the cells of `{f}`: {type(exc).__name__} {exc}")
            continue
        s.blocks.append(
            Table(
                f"`{st.get('dataset')}`: held-out references (reported, never used to choose)",
                [f"{n} [{u}]" if u != "–" else n for n, u in COLUMNS],
                rows,
                lines,
            )
        )
    if not any(isinstance(b, Table) for b in s.blocks):
        s.missing.append(
            "grasp study scaling --dataset grasp/mpc-v0 --episodes 10,30,100 --updates 5000,20000 --out runs/scaling"
        )
    return s


def _bench_files(runs: Path, skip: Path, index: RunIndex) -> dict[str, list[tuple[Path, dict[str, Any]]]]:
    """Saved ``grasp bench … --json`` outputs (printed, so of no run folder), recognised by their keys
    wherever they are; the files of runs (those their manifests name) are not bench outputs."""
    kinds: dict[str, list[tuple[Path, dict[str, Any]]]] = {"policy": [], "sim": [], "controllers": []}
    skip = skip.resolve()
    for f in sorted(runs.rglob("*.json")):
        r = f.resolve()
        if not f.is_file() or skip in r.parents or r in index.covered or f.stat().st_size > MAX_JSON_BYTES:
            continue
        try:
            data = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, ValueError):
            continue
        if not isinstance(data, dict):
            continue
        if "runtimes" in data and "ratio_vs_torchscript" in data:
            kinds["policy"].append((f, data))
        elif "per_step_us" in data and "ratio_vs_numba" in data:
            kinds["sim"].append((f, data))
        elif "controllers" in data and "cmaes_over" in data:
            kinds["controllers"].append((f, data))
    return kinds


def policies(runs: Path, skip: Path, folder: Path, index: RunIndex) -> Section:
    s = Section("policies", "The policies: size, latency and compute")
    cards = []
    for card_path in sorted(folder.glob("*/card.json")) if folder.is_dir() else []:
        try:  # a policy folder is a run of kind "policy": its card among the files its manifest checks
            read_manifest(card_path.parent, "policy")
        except ManifestError as exc:
            s.blocks.append(f"left out `{card_path.parent}`: {str(exc).removeprefix(f'{card_path.parent}: ')}")
            continue
        card = _load(card_path, s)
        if isinstance(card, dict):
            cards.append((card_path, card))
    if cards:
        rows, lines = [], []
        for p, c in cards:
            t = (c.get("evaluation") or {}).get("table") or {}
            rows.append(
                [
                    p.parent.name,
                    str(c.get("stage", "–")),
                    str(c.get("observation", "–")),
                    num(c.get("parameters")),
                    num((c.get("fp32_bytes") or 0) / 1024),
                    str(c.get("dataset", "–")),
                    _pair(t.get("force_err_mean_pct")),
                    _pair(t.get("angle_err_pct")),
                    _pair(t.get("compute_median_s"), 1e3),
                ]
            )
            lines.append(
                f"{p.parent.name}: " + made_by(p, f"grasp export --run RUN --out {p.parent}", c.get("commit"))[0]
            )
        s.blocks.append(
            Table(
                "the exported policies (their cards; evaluation on the card's references)",
                [
                    "policy",
                    "stage",
                    "observation",
                    "parameters [–]",
                    "FP32 size [KiB]",
                    "dataset",
                    "force err mean [% of F_ref]",
                    "angle err [% of stroke]",
                    "compute median [ms]",
                ],
                rows,
                lines,
            )
        )
    else:
        s.missing.append("grasp export --run RUN --out policies/NAME")
    bench = _bench_files(runs, skip, index)
    for f, b in bench["policy"]:
        base = b["runtimes"].get("torchscript", {}).get("p50_us")
        s.blocks.append(
            Table(
                f"inference latency per call, batch 1, {b.get('threads', 1)} thread, {b.get('calls')} "
                f"calls; {b.get('parameters')} parameters, "
                f"{num((b.get('flops') or {}).get('total', 0) / 1e3)} kFLOP",
                ["runtime", "p50 [µs]", "p99 [µs]", "× TorchScript (p50) [–]"],
                [
                    [
                        k,
                        num(r.get("p50_us")),
                        num(r.get("p99_us")),
                        num(base / r["p50_us"]) if base and r.get("p50_us") else "–",
                    ]
                    for k, r in b["runtimes"].items()
                ],
                made_by(f, f"grasp bench policy --json > {f}"),
            )
        )
    if not bench["policy"]:
        s.missing.append("grasp bench policy --json > runs/bench/policy.json")
    for f, b in bench["controllers"]:
        s.blocks.append(
            Table(
                "compute per control step, one process (`grasp bench controllers`)",
                [
                    "controller",
                    "median [ms]",
                    "p99 [ms]",
                    "CMA-ES median / this [–]",
                    "angle err [% of stroke]",
                    "force err max [N]",
                ],
                [
                    [
                        n,
                        num(r.get("compute_median_s"), 1e3),
                        num(r.get("compute_p99_s"), 1e3),
                        num(b["cmaes_over"].get(n)),
                        num(r.get("angle_err_pct")),
                        num(r.get("force_err_max_N")),
                    ]
                    for n, r in b["controllers"].items()
                ],
                made_by(f, f"grasp bench controllers --json > {f}"),
            )
        )
    for f, b in bench["sim"]:
        s.blocks.append(
            Table(
                "simulator backends, time per control step (`grasp bench sim`)",
                ["backend", "per control step [µs]", "per substep [ns]", "× Numba [–]"],
                [
                    [
                        k,
                        num(v),
                        num(b.get("ns_per_substep", {}).get(k)),
                        "1" if k == "numba" else num(b["ratio_vs_numba"].get(k)),
                    ]
                    for k, v in b["per_step_us"].items()
                ],
                made_by(f, f"grasp bench sim --json > {f}"),
            )
        )
    return s


def collect(runs: Path, policy_folder: Path, skip: Path) -> list[Section]:
    """Every section of the report, in the page's order."""
    index = find_runs(runs, skip)
    notes = Section("notes", "")
    notes.blocks += index.left_out(None)  # folders whose kind is not known
    groups = read_evaluations(index, notes)
    paper, real = comparisons(groups, notes)
    return [
        trajectories(index),
        pareto(index),
        horizon(index),
        paper,
        real,
        estimator_errors(groups),
        linear_modes(),
        closed_loop(index),
        hysteresis(index),
        friction_sweep(index),
        scaling(index),
        policies(runs, skip, policy_folder, index),
    ]
