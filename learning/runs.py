"""Trained runs on disk: self-contained learners in a safe format, run records, and loading.

A learner file (IQL's ``checkpoint.pt``, TD3's ``best.pt``) holds d3rlpy's configuration
as JSON text (hyper-parameters, network sizes, and the fitted observation and action
scalers) and the modules' state dicts as plain tensors; it is read with
``torch.load(weights_only=True)``, which unpickles no arbitrary object. So a trained
policy depends on nothing outside its file: adding episodes to the dataset later does not
change its actions (the scalers used to be recomputed from the dataset at load).

``run.json`` records what a run was trained with: the kind (``"iql"``/``"td3"``), the
settings, and the dataset's identity (id, episode and transition counts, a SHA-256 of
the episodes). A resumed run must match it; :func:`check_record` refuses otherwise.

TD3's resume checkpoint is such a file too, with the online episodes as tensors. Every
file of a run folder is read as JSON or with ``weights_only=True`` (which admits tensors,
numbers, strings and plain containers, and refuses any other object), so loading a run
runs no code from it. (d3rlpy's own ``.d3`` files, which this package neither writes nor
reads, are full pickles: load those only from a source you trust.)
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from grasp_twin.model.atomic import atomic_path, write_json_atomic

from .datasets import describe_difference

FORMAT = 2  # learner files of format 1 were whole pickles
KINDS = ("iql", "td3", "iql-online", "distil", "distil-finetune", "student", "residual-dagger")
"""iql-online: IQL fine-tuned online (learning.finetune), read as its best.pt; distil: learning.distil's rounds;
student: learning.student's rounds (a privileged teacher, a sensing student);
distil-finetune: a distilled policy fine-tuned online (learning.distil_finetune), read as its best/ folder."""


class RunError(ValueError):
    """A run folder that is missing, of the wrong kind, corrupt, or does not match what is asked of it."""


def save_learner(algo, path: Path, **extra: Any) -> Path:
    """``path``: the learner's configuration (JSON text) and module states (tensors), atomically."""
    import torch
    from d3rlpy.base import LearnableConfigWithShape

    config = LearnableConfigWithShape(
        observation_shape=algo.impl.observation_shape, action_size=algo.impl.action_size, config=algo.config
    ).serialize()
    buf = io.BytesIO()
    algo.impl.save_model(buf)
    buf.seek(0)
    modules = torch.load(buf, weights_only=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, "config": config, "modules": modules, **extra}, tmp)
    return path


def load_learner(path: Path) -> tuple[Any, dict[str, Any]]:
    """The d3rlpy learner of a file from :func:`save_learner`, and the file's other entries."""
    import torch
    from d3rlpy.base import LearnableConfigWithShape

    from .offline import quiet_d3rlpy

    quiet_d3rlpy()
    if not path.is_file():
        raise RunError(f"no learner file at {path}")
    try:
        payload = torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001 (any unreadable file: corrupt, truncated, or an older pickle)
        raise RunError(
            f"{path} is not a learner file of this version ({type(exc).__name__}); an older run must be trained again"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise RunError(f"{path} is not a learner file of format {FORMAT}")
    algo = LearnableConfigWithShape.deserialize(payload["config"]).create(device="cpu:0")
    buf = io.BytesIO()
    torch.save(payload["modules"], buf)  # plain tensors, re-read by d3rlpy's own loader
    buf.seek(0)
    algo.impl.load_model(buf)
    return algo, {k: v for k, v in payload.items() if k not in ("format", "config", "modules")}


def generator_state(rng) -> dict[str, Any]:
    """A NumPy PCG64 generator's state as plain values for a weights-only file (its
    128-bit integers as text)."""
    bits = rng.bit_generator.state
    return {
        "bit_generator": bits["bit_generator"],
        "state": str(bits["state"]["state"]),
        "inc": str(bits["state"]["inc"]),
        "has_uint32": int(bits["has_uint32"]),
        "uinteger": int(bits["uinteger"]),
    }


def set_generator_state(rng, saved: dict[str, Any]) -> None:
    """Restore a state from :func:`generator_state` into ``rng``."""
    rng.bit_generator.state = {
        "bit_generator": saved["bit_generator"],
        "state": {"state": int(saved["state"]), "inc": int(saved["inc"])},
        "has_uint32": saved["has_uint32"],
        "uinteger": saved["uinteger"],
    }


# --- run records ------------------------------------------------------------------------
def check_record(folder: Path, record: dict[str, Any], resuming: bool) -> None:
    """Write ``folder/run.json``, or, when ``resuming``, refuse a record that differs from the stored one."""
    file = folder / "run.json"
    if resuming:
        if not file.exists():
            raise RunError(f"{folder} holds a checkpoint without run.json (an older run); use a new run folder")
        stored, now = json.loads(file.read_text()), json.loads(json.dumps(record))  # tuples as JSON lists
        if stored != now:
            raise RunError(
                f"{folder} was trained with other settings or data "
                f"({describe_difference(stored, now)}); use a new run folder, or the same "
                "settings and dataset to resume"
            )
        return
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(file, record)


def read_record(folder: Path) -> dict[str, Any]:
    if not folder.exists():
        raise RunError(f"no run folder at {folder}")
    if not folder.is_dir():
        raise RunError(f"{folder} is a file, not a run folder")
    file = folder / "run.json"
    if not file.exists():
        raise RunError(
            f"{folder} is not a training run (no run.json); give a folder written by "
            "`grasp train iql` or `grasp train td3`"
        )
    try:
        record = json.loads(file.read_bytes().decode("utf-8"))
    except json.JSONDecodeError as exc:
        raise RunError(f"{file} is not JSON ({exc.msg} at line {exc.lineno})") from None
    except UnicodeDecodeError as exc:  # read_text() let it through as a traceback
        raise RunError(f"{file} is not JSON: not UTF-8 text (byte {exc.start})") from None
    if not isinstance(record, dict):
        raise RunError(f"{file} is not a run record (a JSON object), got {type(record).__name__}")
    if record.get("kind") not in KINDS:
        raise RunError(f"{file}: unknown run kind {record.get('kind')!r}")
    return record


def run_progress(folder: str | Path) -> tuple[int, int, str] | None:
    """How far a run got: (done, planned, unit) from its ``checkpoint.pt`` and ``run.json``
    (IQL: gradient updates; the online stages: env steps), or None where they record neither.
    The checkpoint is read weights-only and memory-mapped (its buffer is not loaded)."""
    import torch

    folder = Path(folder)
    record = read_record(folder)
    ckpt = folder / "checkpoint.pt"
    if not ckpt.is_file():
        return None
    try:
        meta = torch.load(ckpt, weights_only=True, map_location="cpu", mmap=True)
    except Exception:  # noqa: BLE001 (a damaged checkpoint says nothing of progress; load_run refuses it)
        return None
    settings = record.get("settings", {})
    if record["kind"] == "iql":
        done, planned, unit = meta.get("step"), settings.get("updates"), "updates"
    else:
        done, planned, unit = (meta.get("state") or {}).get("step"), settings.get("steps"), "env steps"
    if not (isinstance(done, int) and isinstance(planned, int)):
        return None
    return done, planned, unit


def unfinished(folder: str | Path) -> dict[str, Any] | None:
    """``{"done", "planned", "unit"}`` of a run that stopped before its planned updates or env steps
    (:func:`run_progress`), or None for a finished one or one that records neither."""
    progress = run_progress(folder)
    if progress is None or progress[0] >= progress[1]:
        return None
    done, planned, unit = progress
    return {"done": done, "planned": planned, "unit": unit}


@dataclass(frozen=True)
class Run:
    """A trained run loaded from its folder."""

    folder: Path
    kind: str
    """"iql" (its final checkpoint) or "td3" (its best model)."""
    algo: Any
    """The d3rlpy learner, scalers included."""
    record: dict[str, Any]
    """``run.json``: settings and the dataset's identity (and, for TD3, the IQL run it started from)."""
    meta: dict[str, Any] = field(default_factory=dict)
    """The learner file's other entries: an IQL checkpoint's ``step`` (updates), a best model's
    ``evaluation`` (the selection figures that kept it)."""

    @property
    def dataset(self) -> dict[str, Any]:
        return self.record["dataset"]


def load_run(folder: str | Path, kind: str | None = None) -> Run:
    """The learner of a run folder, from its own files only (:class:`RunError` if there is none).

    IQL runs give the model of ``checkpoint.pt``; TD3 and IQL-online runs the best model, ``best.pt``.
    ``kind`` ("iql" or "td3") refuses a run of the other kind. Reads no pickle (see the
    module docstring).
    """
    folder = Path(folder)
    record = read_record(folder)
    if kind is not None and record["kind"] != kind:
        raise RunError(f"{folder} is a {record['kind'].upper()} run, not an {kind.upper()} run")
    file = folder / ("checkpoint.pt" if record["kind"] == "iql" else "best.pt")
    if not file.exists():
        raise RunError(f"{folder}: the run has no {file.name} yet (stopped before its first checkpoint?)")
    algo, meta = load_learner(file)
    return Run(folder, record["kind"], algo, record, meta)
