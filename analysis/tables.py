"""The rows of the results tables the commands print: column names with their units and each row's
cells as text, from the commands' JSON results (rendering, a rich table, is the CLI's).

Plain data in and out, so the tables can be rebuilt from a run folder's JSON without the CLI.
"""

from __future__ import annotations

from typing import Any

Columns = tuple[tuple[str, str], ...]
"""A table's number columns as ``(name, unit)``, each unit given (``–`` for a pure number)."""

METRIC_COLUMNS: Columns = (
    ("force err mean", "% of F_ref"),
    ("force err max", "N"),
    ("grip torque err mean", "mN·m"),
    ("grip torque err max", "mN·m"),
    ("grip torque err rms", "mN·m"),
    ("tension err mean", "N"),
    ("tension err max", "N"),
    ("angle err", "% of stroke"),
    ("angle err mean", "rad"),
    ("survived", "episodes"),
    ("|ΔV| mean", "V"),
    ("|ΔV| p95", "V"),
    ("saturated", "% of steps"),
    ("compute median", "ms"),
    ("compute p99", "ms"),
)
"""The columns of a controller's metrics (one episode, or mean / worst of an evaluation)."""


def _metric_cell(v: Any, scale: float = 1.0) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):  # one episode
        return f"{int(v)}/1"
    if isinstance(v, dict) and "mean" in v:
        return "–" if v["mean"] is None else f"{scale * v['mean']:.3g} / {scale * v['worst']:.3g}"
    if isinstance(v, dict):
        return f"{v['count']}/{v['of']}"
    return f"{scale * v:.3g}" if isinstance(v, float) else str(v)


def metric_cells(m: dict[str, Any]) -> list[str]:
    """The cells of :data:`METRIC_COLUMNS` of one controller's metrics ``m`` (an episode's or an
    evaluation's table): the saturated share in %, compute times in ms; "–" for a figure ``m`` lacks
    (the grip figures of an evaluation from before them)."""
    keys = ("force_err_mean_pct", "force_err_max_N", *GRIP_KEYS, "angle_err_pct", "angle_err_mean_rad", "survived")
    return [
        *(_metric_cell(m.get(k)) for k in (*keys, "dv_mean_V", "dv_p95_V")),
        _metric_cell(m.get("saturated_share"), 100.0),
        *(_metric_cell(m.get(k), 1e3) for k in ("compute_median_s", "compute_p99_s")),
    ]


GRIP_KEYS = (
    "grip_torque_err_mean_mNm",
    "grip_torque_err_max_mNm",
    "grip_torque_err_rms_mNm",
    "tension_err_mean_N",
    "tension_err_max_N",
)
"""The grip figures' keys (``model.task.metrics.GRIP_FIELDS``; plain data here, as the tables' input)."""

ESTIMATOR_COLUMNS: Columns = (
    ("θ̂_g err mean", "mrad"),
    ("θ̂_g err max", "mrad"),
    ("F̂_g err mean", "N"),
    ("F̂_g err max", "N"),
    ("τ̂_grip err mean", "mN·m"),
    ("τ̂_grip err max", "mN·m"),
    ("τ̂_grip err rms", "mN·m"),
    ("T̂ err mean", "N"),
    ("T̂ err max", "N"),
)
"""The columns of a model-based estimator's errors against the true plant (an episode, or mean / worst)."""

_ESTIMATOR_KEYS = (
    ("est_theta_g_err_mean_rad", 1e3),
    ("est_theta_g_err_max_rad", 1e3),
    ("est_F_g_err_mean_N", 1.0),
    ("est_F_g_err_max_N", 1.0),
    ("est_grip_torque_err_mean_mNm", 1.0),
    ("est_grip_torque_err_max_mNm", 1.0),
    ("est_grip_torque_err_rms_mNm", 1.0),
    ("est_tension_err_mean_N", 1.0),
    ("est_tension_err_max_N", 1.0),
)


def has_estimator_errors(m: dict[str, Any]) -> bool:
    """Whether the metrics ``m`` carry a model-based estimator's errors (the measured state has none)."""
    return any(k in m for k, _ in _ESTIMATOR_KEYS)


def estimator_cells(m: dict[str, Any]) -> list[str]:
    """The cells of :data:`ESTIMATOR_COLUMNS` of one controller's metrics ``m``: angles in mrad, "–"
    for a figure ``m`` lacks (the grip-torque and tension errors of an evaluation from before them)."""
    return [_metric_cell(m.get(k), scale) for k, scale in _ESTIMATOR_KEYS]


def sweep_budget(res: dict[str, Any]) -> str:
    """The oracle and its search budget that a sweep's figures are of."""
    st = res["settings"]
    return f"{res['oracle']}, λ = {st['popsize']}, ≤ {st['generations']} generations" + (
        f", H = {st['horizon']}" if "horizon" in st else ""
    )


PARETO_COLUMNS: Columns = (
    ("Σ angle err", "rad·steps"),
    ("Σ force err", "N·steps"),
    ("angle err", "% of stroke"),
    ("force err max", "N"),
    ("survived", "share"),
)
"""The columns of ``grasp sweep pareto`` after its first, w_F [1/N]."""


def pareto_rows(res: dict[str, Any]) -> list[list[str]]:
    """A row per point of the front: w_F and the :data:`PARETO_COLUMNS`."""
    keys = ("w_F", "angle_err_sum_rad", "force_err_sum_N", "angle_err_pct", "force_err_max_N", "survived")
    return [[f"{r[k]:.3g}" for k in keys] for r in res["front"]]


HORIZON_COLUMNS: Columns = (
    ("angle err", "% of stroke"),
    ("force err mean", "% of F_ref"),
    ("force err max", "N"),
    ("compute median", "ms"),
)
"""The columns of ``grasp sweep horizon`` after its first, H [control steps]."""


def horizon_rows(res: dict[str, Any]) -> list[list[str]]:
    """A row per horizon: H and the :data:`HORIZON_COLUMNS` (compute in ms)."""
    return [
        [
            str(r["horizon"]),
            f"{r['angle_err_pct']:.3g}",
            f"{r['force_err_mean_pct']:.3g}",
            f"{r['force_err_max_N']:.3g}",
            f"{1e3 * r['compute_median_s']:.3g}",
        ]
        for r in res["rows"]
    ]


FRICTION_COLUMNS: Columns = (
    ("μΦ", "–"),
    ("force err mean", "% of F_ref"),
    ("force err max", "N"),
    ("angle err", "% of stroke"),
    ("survived", "share"),
)
"""The columns of ``grasp sweep friction`` after its first, the controller."""


def friction_rows(res: dict[str, Any]) -> list[list[str]]:
    """A row per controller and μΦ: the controller's name and the :data:`FRICTION_COLUMNS`."""
    return [
        [
            r["controller"],
            f"{r['mu_phi']:g}",
            f"{r['force_err_mean_pct']:.3g}",
            f"{r['force_err_max_N']:.3g}",
            f"{r['angle_err_pct']:.3g}",
            f"{r['survived']:.2f}",
        ]
        for r in res["rows"]
    ]


BENCH_SIM_COLUMNS: Columns = (("per control step", "µs"), ("per substep", "ns"), ("speed ratio to Numba", "–"))
"""The columns of ``grasp bench sim`` after its first, the backend."""


def bench_sim_rows(res: dict[str, Any], batch: int) -> list[list[str]]:
    """A row per simulator backend of :func:`analysis.bench.bench_sim`'s result (``batch``: its batch size)."""
    labels = {
        "numba": "numba (baseline)",
        "c_batch": f"c, batch {batch} (per trajectory)",
        "numba_batch": f"numba, batch {batch} (per trajectory)",
        "c_batch_plants": f"c, batch {batch}, a plant per trajectory",
        "numba_rollout": "numba, kernel loop over steps",
        "c_rollout": "c, kernel loop over steps",
        "c": "c, one call per step",
        "casadi": "casadi VM",
    }
    rows = []
    for name, us in res["per_step_us"].items():
        ratio = 1.0 if name == "numba" else res["ratio_vs_numba"][name]
        rows.append([labels.get(name, name), f"{us:.3f}", f"{res['ns_per_substep'][name]:.2f}", f"{ratio:.2f}"])
    return rows


def c_build_note(res: dict[str, Any]) -> str:
    """Which C build a benchmark timed, and the switch that gives the other one."""
    other = (
        "GRASP_PORTABLE=0: the native build"
        if res["c_build"].startswith("portable")
        else "GRASP_PORTABLE=1: the portable build"
    )
    return f"C {res['c_build']} ({other})"


BENCH_CONTROLLER_COLUMNS: Columns = (
    ("median", "ms"),
    ("p99", "ms"),
    ("CMA-ES median / this", "–"),
    ("angle err", "% of stroke"),
    ("force err max", "N"),
)
"""The columns of ``grasp bench controllers`` after its first, the controller."""


def bench_controller_rows(res: dict[str, Any]) -> list[list[str]]:
    """A row per controller of ``oracle.bench.bench_controllers``'s result (compute in ms)."""
    return [
        [
            name,
            f"{1e3 * r['compute_median_s']:.3g}",
            f"{1e3 * r['compute_p99_s']:.3g}",
            f"{res['cmaes_over'][name]:.3g}",
            "–" if r["angle_err_pct"] is None else f"{r['angle_err_pct']:.3g}",
            f"{r['force_err_max_N']:.3g}",
        ]
        for name, r in res["controllers"].items()
    ]


BENCH_LABEL_COLUMNS: Columns = (("rate", "labels/s"), ("this / 1 process", "–"), ("first call", "s"))
"""The columns of ``grasp bench labels`` after its first, where the labels ran."""


def bench_label_rows(res: dict[str, Any]) -> list[list[str]]:
    """The baseline row (one process) and the parallel row of ``oracle.bench.bench_labels``'s result."""
    where = f"Ray at {res['ray_address']}" if res["ray_address"] is not None else f"{res['workers']} processes"
    return [
        ["1 process (baseline)", f"{res['serial_labels_per_s']:.4g}", "1", f"{res['serial_first_call_s']:.3g}"],
        [where, f"{res['labels_per_s']:.4g}", f"{res['speedup']:.3g}", f"{res['first_call_s']:.3g}"],
    ]


BENCH_POLICY_COLUMNS = ("runtime", "p50 [µs]", "p99 [µs]", "× torchscript (p50)")
"""The columns of ``grasp bench policy`` (a latency table, its units in the names)."""


def bench_policy_rows(res: dict[str, Any]) -> list[list[str]]:
    """A row per runtime of ``learning.bench.bench_policy``'s result."""
    labels = {
        "torchscript": "torchscript (base)",
        "onnxruntime": "onnxruntime",
        "c_ctypes": "C via ctypes",
        "c_inside": "C, timed inside C",
    }
    return [
        [
            labels.get(name, name),
            f"{r['p50_us']:.2f}",
            f"{r['p99_us']:.2f}",
            f"{res['ratio_vs_torchscript'].get(name, 1.0):.2f}",
        ]
        for name, r in res["runtimes"].items()
    ]


BENCH_ONLINE_COLUMNS = (
    "library",
    "updates/s",
    "env steps/s",
    "best step",
    "return",
    "angle err [%]",
    "force err mean [%]",
    "force err max [N]",
    "grasp kept",
)
"""The columns of ``grasp bench online`` (units in the names)."""


def bench_online_rows(res: dict[str, Any]) -> list[list[str]]:
    """A row per TD3 library of ``learning.bench.bench_online``'s result."""
    return [
        [
            name,
            f"{r['updates_per_s']:.1f}",
            f"{r['env_steps_per_s'] or 0:.1f}",
            str(r["best_step"]),
            f"{r['selection_return']:.4f}",
            f"{r['angle_err_pct']:.3f}",
            f"{r['force_err_mean_pct']:.4f}",
            f"{r['force_err_max_N']:.4f}",
            "yes" if r["all_survived"] else "no",
        ]
        for name, r in res["libraries"].items()
    ]
