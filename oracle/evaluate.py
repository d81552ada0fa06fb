"""A controller over many seeded references (and plants): per-episode metrics and the tables over them.

Episodes run on all local cores by default (a process pool), or on a Ray cluster
(``ray_address``: ``"local"`` starts one here, anything else is passed to ``ray.init``).
Each episode depends only on its seed, the controller spec and the parameters, so the
results are the same whichever way they run; they come back ordered by seed.

With a plant distribution (:class:`model.realism.randomize.PlantDistribution`), every reference runs
on each of K randomised plants, plant k being ``distribution.samples(plant_seed, K)[k]``;
the controller is still designed on the nominal ``params``. The results hold a row per
(plant, reference), the table over all of them, and a table per plant.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.parallel import default_workers, parallel_map
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.plant import Plant
from grasp_twin.model.realism.randomize import PlantDistribution
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import validate
from grasp_twin.model.symbolic.dynamics import ModelOptions
from grasp_twin.model.task.metrics import GRIP_FIELDS
from grasp_twin.model.task.start import drawn_start_force

from .bench_routine import calibrate_plants, calibration_record
from .friction import SimulableFriction
from .harness import ClosedLoopResult, run_closed_loop
from .lockstep import run_lockstep
from .registry import ControllerSpec, make_controller
from .scenario import LoopParts, Scenario

#: Controllers whose episodes run together in lock step (one batched search per control step).
LOCKSTEP = frozenset({"cmaes-fast"})

#: A model-based estimator's errors against the true plant (model.task.metrics.estimator_errors).
ESTIMATOR_KEYS = (
    "est_theta_g_err_mean_rad",
    "est_theta_g_err_max_rad",
    "est_F_g_err_mean_N",
    "est_F_g_err_max_N",
    "est_grip_torque_err_mean_mNm",
    "est_grip_torque_err_max_mNm",
    "est_grip_torque_err_rms_mNm",
    "est_tension_err_mean_N",
    "est_tension_err_max_N",
)
#: The errors every evaluation's table has (what ``grasp compare`` needs of a file).
ERROR_KEYS = ("force_err_mean_pct", "force_err_max_N", "angle_err_pct", "angle_err_mean_rad")
#: The voltage figures (model.task.metrics): mean and worst over the references, where the rows have them.
VOLTAGE_KEYS = ("dv_mean_V", "dv_p95_V", "saturated_share")
#: The grip-torque [mN·m] and tendon-tension [N] errors (model.task.metrics): as the voltage figures.
GRIP_KEYS = GRIP_FIELDS

#: Fewest control steps an evaluation runs: the angle error is normalised by the reference's
#: stroke over the episode's steps (model.task.metrics), and one step has no stroke.
MIN_EVAL_STEPS = 2


@dataclass(frozen=True)
class EpisodeTask:
    spec: ControllerSpec
    """The controller, by name and settings."""
    seed: int = field(metadata={"unit": "–", "min": 0, "min_inclusive": True})
    """Seed of the reference (``model.reference.reference_from_seed``; NumPy takes seeds ≥ 0) [–]."""
    steps: int = field(metadata={"unit": "control steps", "min": 1, "min_inclusive": True})
    """Episode length [control steps of 1 ms]."""
    params: dict[str, float]
    """``GraspParams.to_dict()`` the controller is designed on (the plant's too unless ``plant_params``
    is given; a dict: what a worker process receives)."""
    friction: SimulableFriction = "sign"
    """Friction law of the plant and of the planners' models."""
    plant_params: dict[str, float] | None = None
    """``GraspParams.to_dict()`` of the true plant, if it differs from the controller's model."""
    sensors: SensorSpec = SensorSpec()
    """The sensors between the plant and the controller."""
    plant_options: dict[str, Any] = field(default_factory=dict)
    """Structural options of the plant besides the friction law (``ModelOptions`` fields)."""
    plant: int | None = None
    """Index k of the randomised plant ``plant_params`` were drawn as, for the results; None if not drawn."""
    estimator: EstimatorSpec | None = None
    """The estimator between the sensors and the controller; None: the controller reads the
    measured channels named like its states (``MeasuredState``)."""
    start_force: float | None = None
    """The force the plant starts holding at rest [N]; None: its F_ref (:func:`model.task.start.drawn_start_force`)."""

    def __post_init__(self) -> None:
        validate(self)


def run_task(task: EpisodeTask) -> dict[str, Any]:
    """One episode; returns its metrics, the controller's per-step compute times and the seed."""
    return _summarise(task, run_episode(task))


def run_episode(task: EpisodeTask) -> ClosedLoopResult:
    design = GraspParams(**task.params)
    controller = make_controller(task.spec, design, task.friction)
    plant = Plant(
        GraspParams(**task.plant_params) if task.plant_params is not None else design,
        ModelOptions(friction=task.friction, **task.plant_options),
    )  # type: ignore[arg-type]
    # the estimator is built by the harness for the controller's model (the nominal parameters) and the
    # sensors; the sensors' noise is seeded by the reference, so every run of a task measures the same
    return run_closed_loop(
        controller,
        reference_from_seed(task.seed),
        task.steps,
        plant=plant,
        sensors=task.sensors,
        estimator=task.estimator,
        sensor_seed=task.seed,
        start_force=task.start_force,
    )


def _summarise(task: EpisodeTask, res: ClosedLoopResult) -> dict[str, Any]:
    plant = {} if task.plant is None else {"plant": task.plant}
    return {**plant, "seed": task.seed, **res.summary(), "compute_s": res.compute_s.tolist()}


#: What tasks run together in one lock-step group must share (one batched search serves them).
LOCKSTEP_SHARED = ("spec", "params", "friction", "steps", "sensors", "estimator")


def run_lockstep_tasks(tasks: Sequence[EpisodeTask]) -> list[dict[str, Any]]:
    """Tasks of the batched CMA-ES oracle (one controller, design model, sensors and estimator;
    any plants and references) run together in lock step (:func:`oracle.lockstep.run_lockstep`):
    one batched search per control step. Each episode is what :func:`run_task` would give."""
    first = tasks[0]
    if any(t.start_force is not None for t in tasks):
        raise ValueError(f"{first.spec.name} runs in lock step from the plants' own rests: it takes no start spread")
    odd = [k for k in LOCKSTEP_SHARED for t in tasks if getattr(t, k) != getattr(first, k)]
    if odd:
        raise ValueError(f"tasks run in lock step must share their {odd[0]}")
    design = GraspParams(**first.params)
    oracle = make_controller(first.spec, design, first.friction)
    plants = [
        Plant(
            GraspParams(**t.plant_params) if t.plant_params is not None else design,
            ModelOptions(friction=t.friction, **t.plant_options),
        )
        for t in tasks
    ]  # type: ignore[arg-type]
    results = run_lockstep(
        oracle.settings,
        [reference_from_seed(t.seed) for t in tasks],
        first.steps,
        params=design,
        plants=plants,
        sensors=first.sensors,
        estimator=first.estimator,
        sensor_seeds=[t.seed for t in tasks],
    )
    return [_summarise(t, r) for t, r in zip(tasks, results)]


def run_tasks(
    tasks: Sequence[EpisodeTask],
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the tasks serially, on a local process pool, or on Ray; results in task order.

    A controller that runs in lock step (``LOCKSTEP``) gets its tasks in groups that share what
    one batched search needs (``LOCKSTEP_SHARED``: a sweep's grid points are separate groups),
    each split into one group per worker and run as one batched run (``progress`` ticks for a
    group's episodes when it ends)."""
    if not tasks or tasks[0].spec.name not in LOCKSTEP:
        return parallel_map(run_task, tasks, workers, ray_address, progress)
    n = workers if workers is not None else default_workers()
    kinds: dict[tuple, list[int]] = {}
    for i, t in enumerate(tasks):
        kinds.setdefault(tuple(repr(getattr(t, k)) for k in LOCKSTEP_SHARED), []).append(i)
    per = -(-len(tasks) // max(1, min(n, len(tasks))))  # episodes per group: one group per worker at most
    groups = [idx[i : i + per] for idx in kinds.values() for i in range(0, len(idx), per)]
    sizes = iter([len(g) for g in groups])

    def tick() -> None:  # a group's episodes, counted when the group ends (results come in group order)
        for _ in range(next(sizes)):
            progress()  # type: ignore[misc]

    results = parallel_map(
        run_lockstep_tasks, [[tasks[i] for i in g] for g in groups], workers, ray_address, tick if progress else None
    )
    out: list[dict[str, Any] | None] = [None] * len(tasks)
    for g, rs in zip(groups, results):
        for i, r in zip(g, rs):
            out[i] = r
    return out  # type: ignore[return-value]


def aggregate(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean and worst of each error over the references, survival, and pooled compute per step."""
    if not results:
        raise ValueError("aggregate needs at least one reference's results")
    table: dict[str, Any] = {"references": len(results)}
    for key in ERROR_KEYS:
        vals = np.array([r[key] for r in results if r[key] is not None], dtype=float)
        # angle_err_pct is None for an episode whose reference did not move (no stroke)
        table[key] = (
            {"mean": float(vals.mean()), "worst": float(vals.max())} if vals.size else {"mean": None, "worst": None}
        )
    # the voltage and grip figures, and a model-based estimator's errors against the true plant (jaw angle,
    # distal force, grip torque, tensions) where it ran: absent from rows that lack them (an evaluation
    # file from before them)
    for key in VOLTAGE_KEYS + GRIP_KEYS + ESTIMATOR_KEYS:
        vals = np.array([r[key] for r in results if r.get(key) is not None], dtype=float)
        if vals.size:
            table[key] = {"mean": float(vals.mean()), "worst": float(vals.max())}
    table["survived"] = {"count": int(sum(r["survived"] for r in results)), "of": len(results)}
    times = np.concatenate([np.asarray(r["compute_s"]) for r in results])
    table["compute_median_s"] = float(np.median(times))
    table["compute_p99_s"] = float(np.percentile(times, 99))
    return table


def evaluate(
    spec: ControllerSpec,
    seeds: Sequence[int],
    steps: int,
    params: GraspParams | None = None,
    friction: str = "sign",
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
    plant_params: GraspParams | None = None,
    sensors: SensorSpec | None = None,
    plant_options: ModelOptions | None = None,
    plants: PlantDistribution | None = None,
    plant_seed: int = 0,
    n_plants: int = 1,
    estimator: EstimatorSpec | None = None,
    designs: Sequence[GraspParams] | None = None,
    start_spread: float = 0.0,
) -> dict[str, Any]:
    """``{"controller", "settings", "steps", "friction", "design_params", "plant_params", "plant_options",
    "sensors", "estimator", "plants", "per_reference": […], "table": {…}}`` (and ``"per_plant": […]``
    with ``plants``).

    The controller is designed on ``params``; the plant is ``plant_params`` (default: the same)
    with the structural ``plant_options`` (their friction law must be ``friction``). With
    ``plants``, every reference runs on each of the ``n_plants`` plants drawn from it with
    ``plant_seed`` (then ``plant_params`` must be None; ``plant_options`` default to the
    distribution's preset's, with ``friction``); ``per_reference`` rows then carry ``"plant": k``.
    ``designs``: one design per plant (the same order; a calibration's parameters) in place of ``params``
    for that plant's episodes; ``params`` stays the nominal design they were calibrated from.
    ``start_spread`` s: each episode's plant starts at rest holding F_ref·(1 + ε), ε ~ U(−s, s) drawn per
    (reference, plant) (:func:`model.task.start.drawn_start_force`); 0: F_ref exactly.
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < MIN_EVAL_STEPS:
        raise ValueError(
            f"an evaluation needs steps ≥ {MIN_EVAL_STEPS} [control steps] (the angle error is a share "
            f"of the reference's stroke over the steps), got {steps!r}"
        )
    check_seeds(seeds)
    p = params if params is not None else GraspParams()
    sens = sensors if sensors is not None else SensorSpec()
    if plants is not None:
        if plant_params is not None:
            raise ValueError("give either plant_params or a plant distribution, not both")
        if plant_options is None:
            plant_options = replace(plants.nominal.options, friction=friction)  # type: ignore[arg-type]
    opts = {k: v for k, v in asdict(plant_options).items() if k != "friction"} if plant_options is not None else {}
    if plant_options is not None and plant_options.friction != friction:
        raise ValueError(f"plant_options.friction {plant_options.friction!r} differs from friction {friction!r}")
    if plants is None:
        drawn: list[dict[str, float] | None] = [plant_params.to_dict() if plant_params is not None else None]
        index: list[int | None] = [None]
    else:
        drawn = [pl.params.to_dict() for pl in plants.samples(plant_seed, n_plants)]
        index = list(range(n_plants))
    if designs is not None and len(designs) != len(drawn):
        raise ValueError(f"designs: one per plant, got {len(designs)} for {len(drawn)} plant(s)")
    per_design = [d.to_dict() for d in designs] if designs is not None else [p.to_dict()] * len(drawn)
    if spec.name in LOCKSTEP and start_spread:
        raise ValueError(f"{spec.name} runs in lock step from the plants' own rests: it takes no start spread")
    F_refs = [(GraspParams(**d) if d is not None else p).F_ref for d in drawn]
    tasks = [
        EpisodeTask(
            spec, int(s), steps, dp, friction, d, sens, opts, k, estimator, drawn_start_force(F, start_spread, s, k)
        )
        for k, d, dp, F in zip(index, drawn, per_design, F_refs)
        for s in seeds
    ]
    results = run_tasks(tasks, workers, ray_address, progress)
    per_ref = [{k: v for k, v in r.items() if k != "compute_s"} for r in results]
    out = {
        "controller": spec.name,
        "settings": spec.settings,
        "steps": steps,
        "friction": friction,
        "design_params": p.to_dict(),
        "plant_options": {"friction": friction, **opts},
        "sensors": asdict(sens),
        "estimator": asdict(estimator) if estimator is not None else None,
    } | ({"start_spread": start_spread} if start_spread else {})
    if plants is None:
        out |= {"plant_params": drawn[0] if drawn[0] is not None else p.to_dict(), "plants": None}
    else:
        n = len(seeds)
        out |= {
            "plant_params": None,
            "plants": {
                "distribution": plants.describe(),
                "seed": plant_seed,
                "count": n_plants,
                "generators": [[plant_seed, k] for k in index],  # plant k: default_rng((seed, k))
                "params": drawn,
            },
            "per_plant": [
                {"plant": k, "params": drawn[k], "table": aggregate(results[k * n : (k + 1) * n])}
                | ({"design_params": per_design[k]} if designs is not None else {})
                for k in range(n_plants)
            ],
        }
    return out | {"per_reference": per_ref, "table": aggregate(results)}


def evaluate_scenario(
    spec: ControllerSpec,
    seeds: Sequence[int],
    steps: int,
    scenario: Scenario,
    parts: LoopParts,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """:func:`evaluate` of ``spec`` on a scenario's loop ``parts`` (``scenario.parts``): the
    controller designed on its design parameters, every reference on each of its plants; the result
    also records the plant preset and the scenario. With ``scenario.calibrate`` each plant is first
    calibrated on the bench (:func:`oracle.bench_routine.calibrate_plants`) and its episodes are designed
    on its calibration; the result's ``calibration`` holds each fit."""
    plant, dist = parts.plants[0], parts.distribution
    designs, calibration = None, None
    if scenario.calibrate:
        routine, fit = scenario.bench_routine(), scenario.calibration_settings()
        cals = calibrate_plants(parts.plants, scenario.design, routine, fit)
        designs = [c.params for c in cals]
        calibration = calibration_record(parts.plants, cals, routine, fit)
    res = evaluate(
        spec,
        seeds,
        steps,
        scenario.design,
        scenario.friction,
        workers,
        ray_address,
        progress=progress,
        plant_params=plant.params if dist is None and plant.params != scenario.design else None,
        plant_options=plant.options,
        sensors=parts.sensors,
        estimator=parts.estimator,
        plants=dist,
        plant_seed=scenario.plant_seed,
        n_plants=len(parts.plants),
        designs=designs,
        start_spread=float(scenario.start_spread),
    )
    if calibration is not None:
        res["calibration"] = calibration
        if dist is None:
            res["design_params"] = designs[0].to_dict()  # type: ignore[index]
    res["plant_preset"] = parts.preset
    res["scenario"] = scenario.record()
    return res


EVALUATION_KEYS = ("controller", "steps", "friction", "per_reference", "table")
"""The keys of an ``evaluation.json`` that ``grasp compare`` reads."""


def evaluation_gaps(res: Any) -> list[str]:
    """What an ``evaluation.json``'s data ``res`` lacks to be compared (its keys, each reference's
    seed, the table's error figures); [] for a comparable one."""
    missing = [k for k in EVALUATION_KEYS if not isinstance(res, dict) or k not in res]
    if not missing:
        per_ref, table = res["per_reference"], res["table"]
        if not (isinstance(per_ref, list) and per_ref and all(isinstance(r, dict) and "seed" in r for r in per_ref)):
            missing.append("per_reference[].seed")
        if not isinstance(table, dict) or any(k not in table for k in ERROR_KEYS):
            missing.append("table." + "/".join(ERROR_KEYS))
    return missing


def comparison(evaluations: Sequence[dict[str, Any]]) -> tuple[dict[str, dict[str, Any]], set[tuple[Any, ...]]]:
    """The table row of each evaluation, labelled by its controller and settings, and the distinct
    (steps, friction law, seeds) they ran on: one element where they are comparable."""
    rows, meta = {}, set()
    for res in evaluations:
        label = res["controller"] + (f" {res['settings']}" if res.get("settings") else "")
        rows[label] = res["table"]
        meta.add((res["steps"], res["friction"], tuple(r["seed"] for r in res["per_reference"])))
    return rows, meta


def check_seeds(seeds: Sequence[int], what: str = "seeds") -> None:
    """Refuse an empty, negative or repeated seed list (a repeat would count one reference twice)."""
    seeds = list(seeds)
    if not seeds:
        raise ValueError(f"{what}: need at least one")
    bad = [s for s in seeds if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0]
    if bad:
        raise ValueError(f"{what} must be integers ≥ 0, got {bad[0]!r}")
    repeated = sorted(s for s, n in Counter(seeds).items() if n > 1)
    if repeated:
        raise ValueError(f"{what} must not repeat (each would count twice): {', '.join(map(str, repeated))}")


def parse_ints(text: str, what: str = "seeds", minimum: int = 0) -> list[int]:
    """``"A:B"`` → A … B−1 (B > A), or a comma-separated list ``"a,b,c"``; all ≥ ``minimum``, none repeated."""
    try:
        bounds = [int(v) for v in text.split(":")] if ":" in text else None
        values = [int(v) for v in text.split(",")] if bounds is None else []
        if bounds is not None and len(bounds) != 2:
            raise ValueError
    except ValueError:
        raise ValueError(f"{what} must be 'A:B' (A … B−1) or a list 'a,b,c' of integers; got {text!r}") from None
    if bounds is not None:
        if bounds[1] <= bounds[0]:
            raise ValueError(f"{what} range {text!r} is empty or reversed: 'A:B' gives A … B−1 and needs B > A")
        values = list(range(*bounds))
    low = [v for v in values if v < minimum]
    if low:
        raise ValueError(f"{what} must be ≥ {minimum}, got {low[0]} (in {text!r})")
    check_seeds(values, what)
    return values


def parse_seeds(text: str) -> list[int]:
    """``"A:B"`` → A … B−1, or a comma-separated list; seeds ≥ 0 and none repeated."""
    return parse_ints(text, "seeds", 0)
