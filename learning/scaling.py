"""A scaling study: held-out quality of offline IQL against the episodes it learns from and its updates.

The grid is E = (N₁ < N₂ < …) episode counts × U = (U₁ < U₂ < …) update counts. For each N
there is one IQL run (:func:`learning.offline.train_iql`) on the first N episodes of the
dataset in reference-seed order (a sub-dataset view: nothing is copied); it is trained to
U₁, checkpointed and evaluated, then continued to U₂, and so on, so a cell (N, Uₖ) costs
Uₖ − Uₖ₋₁ updates, not Uₖ. Each cell's policy (the greedy actor: the tanh of IQL's mean
action) runs through ``GraspForce-v1`` on the held-out references (:func:`learning.online.rollout_policy`,
the plant the dataset was recorded on), and the cell keeps the mean return, the angle error
[% of stroke], the force error mean [% of F_ref] and max [N] (mean and worst over the
references) and how many references kept the grasp.

Reporting, not selection: the study only measures. Nothing in it (no setting, no stopping,
no kept model) is chosen by the held-out figures, so they stay unbiased estimates for the
grid's cells; a user who picks a cell by them and then quotes that cell's figures has
selected on the test set (use the selection references, :data:`learning.online.SELECTION_SEEDS`,
for that).

Files (``out``): ``study.json`` (the study's identity), ``study.log`` (one line per cell:
updates trained this call, their rate, the evaluation's wall time), and per episode count
``N{N:05d}/`` an IQL run folder (``run.json``, ``checkpoint.pt``, loadable by
:func:`learning.runs.load_run`) with a learner snapshot ``u{U:09d}.pt`` and a result
``cells/u{U:09d}.json`` per update count; ``scaling.json`` gathers the grid.

Resuming, at every level: a rerun skips cells whose result is on disk, evaluates a cell
whose snapshot is there, and continues a run from its checkpoint (exactly: the checkpoint
holds the random states, so an interrupted study ends with the same numbers as an
uninterrupted one; tested). A rerun with another dataset subset (the SHA-256 of the first
N episodes, in ``run.json``), other IQL settings, another update grid or other evaluation
references is refused before any work; the episode grid may change (a new N is a new run;
the others are reused).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import atomic_path, write_json_atomic
from grasp_twin.model.parallel import parallel_map
from grasp_twin.model.params import GraspParams
from grasp_twin.model.settings import validate
from grasp_twin.model.task.env import ENV_ID
from grasp_twin.oracle.evaluate import check_seeds

from .datasets import DatasetBusy, DatasetError, collection_lock, describe_difference, load_minari
from .offline import (
    V_MAX_DEFAULT,
    IQLSettings,
    dataset_record,
    episodes_from_minari,
    load_checkpoint,
    save_checkpoint,
    settings_record,
)
from .runs import RunError, check_record

ERROR_KEYS = ("angle_err_pct", "force_err_mean_pct", "force_err_max_N")
"""Per-reference errors a cell keeps, each as mean and worst over the references."""


class StudyError(ValueError):
    """A study that cannot run or resume as asked; the message says why, ``about`` which input
    ("episodes", "updates", "eval_seeds", "iql" or "out")."""

    def __init__(self, message: str, about: str = "out") -> None:
        super().__init__(message)
        self.about = about


def parse_grid(text: str, what: str, unit: str) -> tuple[int, ...]:
    """``"a,b,c"``: integers ≥ 1, strictly increasing (so none repeated) [unit]; :class:`StudyError` otherwise."""
    try:
        values = tuple(int(v) for v in str(text).split(","))
    except ValueError:
        raise StudyError(
            f"{what} must be a comma-separated list of integers [{unit}], e.g. 10,30,100; got {text!r}"
        ) from None
    check_grid(values, what, unit)
    return values


def check_grid(values: Sequence[int], what: str, unit: str) -> None:
    if not values:
        raise StudyError(f"{what}: need at least one [{unit}]")
    low = [v for v in values if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1]
    if low:
        raise StudyError(f"{what} must be integers ≥ 1 [{unit}], got {low[0]!r}")
    bad = [i for i in range(1, len(values)) if values[i] <= values[i - 1]]
    if bad:
        i = bad[0]
        kind = "repeats" if values[i] == values[i - 1] else "decreases"
        raise StudyError(
            f"{what} must be strictly increasing [{unit}]: {','.join(map(str, values))} {kind} at "
            f"{values[i - 1]}, {values[i]}"
        )


@dataclass(frozen=True)
class ScalingSpec:
    dataset: str
    """Minari dataset id; its episodes are taken in reference-seed order."""
    episodes: tuple[int, ...]
    """Episode counts N, strictly increasing [episodes]."""
    updates: tuple[int, ...]
    """Update counts U, strictly increasing: the checkpoints of each run [updates]."""
    eval_seeds: tuple[int, ...]
    """Held-out reference seeds, disjoint from the dataset's [–]."""
    eval_steps: int = field(default=3000, metadata={"unit": "control steps", "min": 2, "min_inclusive": True})
    """Length of an evaluation episode [control steps of 1 ms] (≥ 2: the angle error is a share of the stroke)."""
    iql: IQLSettings = field(default_factory=IQLSettings)
    """IQL settings of every run; its ``updates`` is set to the largest of ``updates``."""
    v_max: float = V_MAX_DEFAULT
    """Actuator bound the action scaler maps to [V]."""

    def __post_init__(self) -> None:
        validate(self)
        check_grid(self.episodes, "episodes", "episodes")
        check_grid(self.updates, "updates", "updates")
        try:
            check_seeds(self.eval_seeds, "eval seeds")
        except ValueError as exc:
            raise StudyError(str(exc), "eval_seeds") from None
        object.__setattr__(self, "episodes", tuple(int(v) for v in self.episodes))
        object.__setattr__(self, "updates", tuple(int(v) for v in self.updates))
        object.__setattr__(self, "eval_seeds", tuple(int(v) for v in self.eval_seeds))
        object.__setattr__(self, "iql", replace(self.iql, updates=self.updates[-1]))
        if self.iql.history:  # its cells evaluate through the harness on the env's own observation
            raise StudyError(
                f"the scaling study trains without a history window; got iql.history = "
                f"{self.iql.history} [agent steps]",
                "iql",
            )

    def identity(self) -> dict[str, Any]:
        """What a resumed study must share with the stored one (all but the episode grid)."""
        return json.loads(
            json.dumps(
                {
                    "dataset": self.dataset,
                    "updates": list(self.updates),
                    "eval_seeds": list(self.eval_seeds),
                    "eval_steps": self.eval_steps,
                    "iql": settings_record(self.iql),
                    "v_max": self.v_max,
                    "env_id": ENV_ID,
                }
            )
        )


# --- the dataset and its sub-datasets ----------------------------------------------------
@dataclass(frozen=True)
class StudyData:
    episodes: list[dict[str, np.ndarray]]
    """The dataset's episodes in reference-seed order."""
    seeds: list[int]
    """Their reference seeds, ascending."""
    params: GraspParams
    """The plant the episodes were recorded on (the evaluation's plant)."""

    def subset(self, n: int) -> list[dict[str, np.ndarray]]:
        return self.episodes[:n]

    def record(self, dataset_id: str, n: int) -> dict[str, Any]:
        """The identity of the first ``n`` episodes as :func:`learning.offline.train_iql` records it."""
        return dataset_record(self.subset(n), dataset_id)


def load_study_data(dataset_id: str) -> StudyData:
    """The episodes of a dataset sorted by reference seed, with the seeds and the recording plant."""
    ds = load_minari(dataset_id)
    episodes = episodes_from_minari(ds)
    meta = list(ds.storage.get_episode_metadata(ds.episode_indices))
    seeds = [int(m["seed"]) if m.get("seed") is not None else None for m in meta]
    if any(s is None for s in seeds):
        raise DatasetError(
            f"dataset {dataset_id!r} does not record each episode's reference seed; collect it with `grasp collect`"
        )
    order = sorted(range(len(seeds)), key=lambda i: seeds[i])
    try:
        described = json.loads(ds.storage.metadata.get("description") or "{}")
    except json.JSONDecodeError:
        described = {}
    params = (
        GraspParams(**described["params"]) if isinstance(described, dict) and "params" in described else GraspParams()
    )
    return StudyData([episodes[i] for i in order], [seeds[i] for i in order], params)  # type: ignore[misc]


# --- files ------------------------------------------------------------------------------
def run_folder(out: Path, n: int) -> Path:
    return out / f"N{n:05d}"


def cell_path(out: Path, n: int, u: int) -> Path:
    return run_folder(out, n) / "cells" / f"u{u:09d}.json"


def snapshot_path(out: Path, n: int, u: int) -> Path:
    return run_folder(out, n) / f"u{u:09d}.pt"


def _run_record(spec: ScalingSpec, data_record: dict[str, Any]) -> dict[str, Any]:
    """``run.json`` of an N's run, as :func:`learning.offline.train_iql` writes it."""
    return {"kind": "iql", "settings": settings_record(spec.iql), "v_max": spec.v_max, "dataset": data_record}


def check_study(spec: ScalingSpec, data: StudyData, out: Path) -> None:
    """Refuse, before any work, a grid the dataset cannot fill, evaluation references it holds,
    or a folder holding another study (or another subset of data for an N)."""
    have = len(data.episodes)
    if spec.episodes[-1] > have:
        raise StudyError(
            f"{spec.episodes[-1]} episodes asked, but dataset {spec.dataset!r} holds {have} [episodes]", "episodes"
        )
    used = set(data.seeds[: spec.episodes[-1]])
    shared = sorted(used & set(spec.eval_seeds))
    if shared:
        raise StudyError(
            f"eval seeds {', '.join(map(str, shared[:5]))}: references of the training episodes "
            f"(seeds {data.seeds[0]}…{data.seeds[spec.episodes[-1] - 1]}); choose held-out ones",
            "eval_seeds",
        )
    file = out / "study.json"
    if file.exists():
        stored = json.loads(file.read_text())
        if stored != spec.identity():
            raise StudyError(
                f"{out} holds a study with other settings ({describe_difference(stored, spec.identity())}"
                "); use a new folder, or the same settings to resume"
            )
    for n in spec.episodes:
        folder = run_folder(out, n)
        if (folder / "run.json").exists():
            try:
                check_record(folder, _run_record(spec, data.record(spec.dataset, n)), resuming=True)
            except RunError as exc:
                raise StudyError(f"episodes {n}: {exc}") from None


# --- one run: an episode count through its update grid ---------------------------------------
def evaluate_learner(algo, params: GraspParams, seeds: Sequence[int], steps: int) -> dict[str, Any]:
    """The greedy policy of a learner on held-out references: return, errors (mean and worst), survival."""
    import torch

    from .online import rollout_policy

    torch.set_num_threads(1)
    ev = rollout_policy(algo.predict, params, seeds, steps)
    rows = ev["episodes"]
    out: dict[str, Any] = {"return_mean": ev["mean_return"]}
    for key in ERROR_KEYS:
        vals = np.array([r[key] for r in rows if r[key] is not None], float)
        out[key] = (
            {"mean": float(vals.mean()), "worst": float(vals.max())} if vals.size else {"mean": None, "worst": None}
        )
    out["survived"] = {"count": int(sum(r["survived"] for r in rows)), "of": len(rows)}
    out["per_reference"] = [{"seed": int(s)} | r for s, r in zip(seeds, rows)]
    return out


def _checkpoint_step(folder: Path) -> int:
    if not (folder / "checkpoint.pt").exists():
        return 0
    import torch

    return int(torch.load(folder / "checkpoint.pt", weights_only=True)["step"])


def _log(out: Path, line: str) -> None:
    with open(out / "study.log", "a") as fh:  # one short write per line: processes append without mixing
        fh.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {line}\n")


def run_episode_count(
    spec: ScalingSpec, data: StudyData, out: Path, n: int, on_cell: Callable[[dict[str, Any]], None] | None = None
) -> list[dict[str, Any]]:
    """The cells (n, U) for every U of the grid, computing only those not on disk."""
    from .offline import train_iql

    folder = run_folder(out, n)
    (folder / "cells").mkdir(parents=True, exist_ok=True)
    episodes = data.subset(n)
    ident = data.record(spec.dataset, n)
    subset = {
        "episodes": n,
        "seeds": [data.seeds[0], data.seeds[n - 1]],
        "transitions": ident["transitions"],
        "digest": ident["digest"],
    }
    cells = []
    for u in spec.updates:
        file = cell_path(out, n, u)
        if file.exists():
            cells.append(json.loads(file.read_text()) | {"computed": False})
            continue
        snap = snapshot_path(out, n, u)
        train: dict[str, Any] | None = None
        if not snap.exists():
            step = _checkpoint_step(folder)
            if step > u:
                raise StudyError(
                    f"{folder}: the run's checkpoint is at {step} updates, past {u}, and the snapshot "
                    f"{snap.name} is missing; delete {folder} to train this episode count again"
                )
            if step < u:
                res = train_iql(
                    episodes, spec.iql, folder, v_max=spec.v_max, stop_after=u - step, dataset_id=spec.dataset
                )
                if res["updates"] != u:
                    raise AssertionError(f"trained to {res['updates']} updates, not {u}")
                # the checkpoint at exactly u (train_iql saves every checkpoint_every): the random states
                # are those after update u, so continuing from it is the same as not stopping
                save_checkpoint(res["algo"], folder, u, {"losses": {k: float(v) for k, v in res["losses"].items()}})
                train = {k: res[k] for k in ("updates_this_run", "wall_s", "updates_per_s", "transitions")}
            with atomic_path(snap, suffix=".pt") as tmp:
                tmp.write_bytes((folder / "checkpoint.pt").read_bytes())
        algo, step, extra = load_checkpoint(snap, restore_rng=False)
        t0 = time.perf_counter()
        ev = evaluate_learner(algo, data.params, spec.eval_seeds, spec.eval_steps)
        eval_wall = time.perf_counter() - t0
        cell = {
            "episodes": n,
            "updates": u,
            "transitions": ident["transitions"],
            "data": subset,
            "learner": str(snap.relative_to(out)),
            "losses": extra.get("losses"),
            **ev,
            "train": train,
            "eval_wall_s": eval_wall,
        }
        write_json_atomic(file, cell)
        rate = f"{train['updates_per_s']:.1f} updates/s" if train and train["updates_per_s"] else "–"
        _log(
            out,
            f"N={n} U={u}: trained {train['updates_this_run'] if train else 0} updates now "
            f"in {train['wall_s'] if train else 0.0:.1f} s ({rate}); evaluated {len(spec.eval_seeds)} "
            f"references × {spec.eval_steps} steps in {eval_wall:.1f} s; angle err "
            f"{_fmt(ev['angle_err_pct']['mean'])} %, return {ev['return_mean']:.4g}, "
            f"survived {ev['survived']['count']}/{ev['survived']['of']}",
        )
        cells.append(cell | {"computed": True})
        if on_cell:
            on_cell(cell)
    return cells


def _fmt(v: float | None) -> str:
    return "–" if v is None else f"{v:.4g}"


def _job(args: tuple[ScalingSpec, str, int]) -> list[dict[str, Any]]:
    """One episode count in a worker process: it loads the dataset itself (checked against the
    parent's view by the digest of the subset in ``run.json``)."""
    spec, out, n = args
    data = load_study_data(spec.dataset)
    return run_episode_count(spec, data, Path(out), n)


# --- the study --------------------------------------------------------------------------------
def run_study(
    spec: ScalingSpec,
    out: Path,
    workers: int | None = 1,
    data: StudyData | None = None,
    on_cell: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Compute the missing cells of the grid (the episode counts on ``workers`` processes, each
    PyTorch on one thread) and write ``scaling.json``; returns its content.

    Refused (:class:`StudyError`, :class:`learning.datasets.DatasetError`) before any work for a
    grid the dataset cannot fill, evaluation seeds among the training references, or a
    folder of another study. ``on_cell(cell)`` is called after each computed cell when the
    episode counts run in this process (``workers`` 1)."""
    data = data if data is not None else load_study_data(spec.dataset)
    check_study(spec, data, out)
    try:
        with collection_lock(out):
            return _run_locked(spec, data, out, workers, on_cell)
    except DatasetBusy:
        raise StudyError(f"{out} is being computed by another process; wait for it, then rerun to resume") from None


def _run_locked(
    spec: ScalingSpec, data: StudyData, out: Path, workers: int | None, on_cell: Callable[[dict[str, Any]], None] | None
) -> dict[str, Any]:
    if not (out / "study.json").exists():
        write_json_atomic(out / "study.json", spec.identity())
    t0 = time.perf_counter()
    todo = [n for n in spec.episodes if not all(cell_path(out, n, u).exists() for u in spec.updates)]
    results = {n: run_episode_count(spec, data, out, n, on_cell) for n in spec.episodes if n not in todo}
    if len(todo) > 1 and (workers is None or workers > 1):
        for n, cells in zip(todo, parallel_map(_job, [(spec, str(out), n) for n in todo], workers)):
            results[n] = cells
    else:
        for n in todo:
            results[n] = run_episode_count(spec, data, out, n, on_cell)
    cells = [c for n in spec.episodes for c in results[n]]
    computed = [[c["episodes"], c["updates"]] for c in cells if c.pop("computed")]
    result = {
        "study": spec.identity(),
        "episodes": list(spec.episodes),
        "updates": list(spec.updates),
        "dataset": {
            "id": spec.dataset,
            "episodes": len(data.episodes),
            "seeds": [data.seeds[0], data.seeds[-1]] if data.seeds else None,
        },
        "note": "held-out figures, reported only: nothing in the study is chosen by them",
        "cells": [{k: v for k, v in c.items() if k != "per_reference"} for c in cells],
        "computed_now": computed,
        "wall_s": time.perf_counter() - t0,
    }
    write_json_atomic(out / "scaling.json", result)
    return result
