"""Oracle episodes in ``GraspForce-v1`` (``model.task.env.ENV_ID``), recorded into a Minari dataset, resumably.

Each episode is one unit of work: reference seed s → the env reset with that reference,
the oracle acting on the env's state every step, and the whole episode (observations,
actions, rewards, terminations, truncations, infos) written atomically to
``<work>/episode_<s>.npz``. A restart with the same command skips the episodes already on
disk, so a kill loses at most the episodes in flight and never leaves a partial file.
The CMA-ES oracles' episodes are recorded up to ``LOCKSTEP_EPISODES`` at a time per worker,
in lock step (:func:`record_lockstep`: one batched search per control step), each written
as it ends; an episode's arrays are those :func:`record_episode` gives for "cmaes-fast".
When every episode is there, the Minari dataset is built from them in seed order, so it
is the same whether the collection ran at once or in pieces, serially, on local cores or
on Ray.

A rerun must have the same :meth:`CollectConfig.identity` (everything but the episode
count) as the episodes on disk, and only one process collects into an id at a time
(:mod:`learning.datasets`): :func:`collect_dataset` holds the lock from the first episode
to the built dataset.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model import manifest
from grasp_twin.model.atomic import atomic_path
from grasp_twin.model.estimation.estimator import EstimatorSpec, MeasuredState
from grasp_twin.model.names import STATE_NAMES
from grasp_twin.model.parallel import default_workers, parallel_map
from grasp_twin.model.params import GraspParams
from grasp_twin.model.realism.randomize import MAX_SPREAD_SCALE
from grasp_twin.model.realism.sensors import SensorSpec
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.settings import setting, validate
from grasp_twin.model.sim.simulate import make_simulator
from grasp_twin.model.symbolic.dynamics import T_CONTROL, GraspModel, ModelOptions
from grasp_twin.model.task.env import ENV_ID, OBSERVATION_CHANNELS, EnvConfig, GraspForceEnv
from grasp_twin.oracle.cmaes import CMAESSettings
from grasp_twin.oracle.fast_cmaes import BatchedCMAES, FastCMAESSettings, start_plan, substep_offsets
from grasp_twin.oracle.registry import CONTROLLERS, ControllerSpec, _classes, make_controller, oracle_names

from .datasets import (  # noqa: F401
    ENTRY_POINT,
    DatasetError,
    check_identity,
    collection_lock,
    dataset_exists,
    datasets_root,
    episodes_folder,
    load_minari,
    publish_dataset,
)

INFO_KEYS = ("F_g", "theta_ref", "force_err", "angle_err", "t")


@dataclass(frozen=True)
class CollectConfig:
    oracle: str = "mpc"
    """Expert: "mpc" (real time) or "cmaes" (the paper's oracle's objective and settings,
    searched by the batched NumPy CMA-ES over episodes in lock step), or any other controller
    of the registry."""
    oracle_settings: dict[str, Any] = field(default_factory=dict)
    """Overrides of the oracle's settings (checked against its settings record)."""
    episodes: int = setting(10, "episodes", min=1, min_inclusive=True)
    """Number of episodes (one reference each) [–]."""
    first_seed: int = setting(0, "seed", min=0, min_inclusive=True)
    """Reference seeds are first_seed … first_seed + episodes − 1 (evaluation uses 1000+)."""
    max_steps: int = setting(3000, "control steps", min=1, min_inclusive=True)
    """Episode length [control steps of 1 ms]."""
    params: dict[str, float] = field(default_factory=lambda: GraspParams().to_dict())
    """The oracle's design parameters (SI), and the plant's unless ``plant_spread`` draws plants."""
    observation: str = "full"
    """The env's observation: "full" or "proximal" (motor-side channels only; ``model.task.env``)."""
    sensors: str = "ideal"
    """Sensor preset of ``model.realism.sensors`` ("ideal", "realistic") on the observation's channels."""
    plant_preset: str = "paper"
    """Nominal plant the episodes are drawn around (``model.realism.presets``)."""
    plant_spread: float | None = setting(None, "–", min=0.0, min_inclusive=True, max=MAX_SPREAD_SCALE)
    """Randomised plants: a new plant each episode within each parameter's stated uncertainty ×
    this scale (the env's ``plant_spread``, drawn from the episode's seed); None: one plant."""
    estimator: dict[str, Any] = field(default_factory=dict)
    """``EstimatorSpec`` fields of what the oracle reads (``{}``: the measured state, which needs
    the distal channels); e.g. ``{"name": "ekf-adaptive", "structure": "realistic"}``."""

    def __post_init__(self) -> None:
        validate(self)
        if self.oracle not in oracle_names():
            raise DatasetError(CONTROLLERS.unknown(self.oracle, names=oracle_names(), kind="oracle"))
        ControllerSpec(self.oracle, self.oracle_settings)  # unknown setting names
        settings_cls = _classes(self.oracle)[0]
        if settings_cls is not None:
            settings_cls(**self.oracle_settings)  # types and ranges
        GraspParams(**self.params)
        EnvConfig(**self.env_settings())  # observation, sensors, preset and spread, each checked there
        spec = EstimatorSpec(**self.estimator)
        if spec.name == "measured" and self.observation != "full":
            raise DatasetError(
                f"the oracle cannot read the state from the {self.observation} channels through the "
                "measured state: give an estimator (ekf, ekf-adaptive)"
            )
        if self.oracle in LOCKSTEP_ORACLES and not self.is_nominal_setting():
            raise DatasetError(
                f"the {self.oracle} oracle collects in lock step on the nominal, fully measured "
                "plant only; choose another oracle for sensors, estimators or randomised plants"
            )

    def is_nominal_setting(self) -> bool:
        """The paper's setting: one plant, every channel measured exactly, the measured state."""
        return (self.observation, self.sensors, self.plant_preset, self.plant_spread, self.estimator) == (
            "full",
            "ideal",
            "paper",
            None,
            {},
        )

    def env_settings(self) -> dict[str, Any]:
        """The env's settings (``EnvConfig`` fields) of the collection."""
        channels = OBSERVATION_CHANNELS.get(self.observation, self.observation)  # an unknown one: refused below
        return {
            "max_steps": self.max_steps,
            "observation": self.observation,
            "sensors": SensorSpec(name=self.sensors, channels=channels),  # type: ignore[arg-type]
            "plant_preset": self.plant_preset,
            "plant_spread": self.plant_spread,
        }

    @property
    def seeds(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.episodes))

    def resolved_oracle_settings(self) -> dict[str, Any]:
        """Every setting of the oracle as it runs: the defaults with the overrides (and the plant's friction law)."""
        settings_cls = _classes(self.oracle)[0]
        if settings_cls is None:
            return {}
        overrides = dict(self.oracle_settings)
        if "friction" in {f.name for f in dataclasses.fields(settings_cls)}:
            overrides.setdefault("friction", EnvConfig().friction)
        return json.loads(json.dumps(asdict(settings_cls(**overrides)), default=str))

    def legacy_config(self) -> dict[str, Any]:
        """The ``config.json`` an older version wrote for this configuration (less the episode count)."""
        return {k: v for k, v in asdict(self).items() if k != "episodes"}

    def identity(self) -> dict[str, Any]:
        """What makes two collections' episodes the same kind of data (all but the episode count)."""
        ident = {
            "env_id": ENV_ID,
            "entry_point": ENTRY_POINT,
            "env_config": json.loads(json.dumps(asdict(EnvConfig(**self.env_settings())))),
            "params": GraspParams(**self.params).to_dict(),
            "oracle": self.oracle,
            "oracle_settings": self.resolved_oracle_settings(),
            "first_seed": self.first_seed,
        }
        if ident["oracle_settings"].get("w_dV") == 0:  # the paper's cost: the identity it had before the setting
            del ident["oracle_settings"]["w_dV"]
        if self.oracle in LOCKSTEP_ORACLES:  # the batched NumPy search, not pycma's: its episodes never mix with those
            ident["search"] = "cmaes-fast, lock step"
        if self.estimator:  # only where given, so that the paper's setting keeps the identity it had
            ident["estimator"] = asdict(EstimatorSpec(**self.estimator))
        return ident


@lru_cache(maxsize=4)
def _env_and_oracle(key: str):
    """The env and the oracle of a configuration, built once per process (a build takes seconds)."""
    cfg = CollectConfig(**json.loads(key))
    params = GraspParams(**cfg.params)
    env = GraspForceEnv(None if cfg.plant_spread is not None else params, **cfg.env_settings())
    return env, make_controller(ControllerSpec(cfg.oracle, cfg.oracle_settings), params)


def _key(cfg: CollectConfig) -> str:
    """What builds the env and the oracle (all but the episode count and seeds), as a cache key."""
    return json.dumps({k: v for k, v in asdict(cfg).items() if k not in ("episodes", "first_seed")}, sort_keys=True)


class _Recorder:
    """One episode of an env being recorded: reset on the seed's reference (and, with randomised
    plants, the seed's plant); the oracle sees what the env's sensors measure, through the
    estimator (``x_hat``: the measured state by default), never ``env.x``."""

    def __init__(
        self, env: GraspForceEnv, seed: int, estimator: EstimatorSpec | None = None, design: GraspParams | None = None
    ) -> None:
        self.env, self.seed = env, seed
        self.reference = reference_from_seed(seed)
        obs, info = env.reset(seed=seed, options={"reference": self.reference})
        assert env.measurement is not None
        if estimator is None or estimator.name == "measured":
            self._est = MeasuredState(STATE_NAMES, env.measurement.names)
        else:  # for the oracle's design model, reading the env's sensors (their channels and noise model)
            self._est = estimator.build(GraspModel(design or GraspParams()), env.sensor_model)
        self.x_hat = self._est.reset(env.measurement)
        self._obs, self._act, self._rew, self._term, self._trunc = [obs], [], [], [], []
        self._infos = {k: [info[k]] for k in INFO_KEYS}

    def step(self, a: np.ndarray) -> bool:
        """Apply the action [V]; True when the episode has ended."""
        obs, r, term, trunc, info = self.env.step(a)
        self.x_hat = self._est.update(self.env.measurement, a.astype(float))
        self._obs.append(obs)
        self._act.append(a)
        self._rew.append(r)
        self._term.append(term)
        self._trunc.append(trunc)
        for key in INFO_KEYS:
            self._infos[key].append(info[key])
        return term or trunc

    def arrays(self) -> dict[str, np.ndarray]:
        """The episode as arrays (observations have one more row than actions)."""
        return {
            "observations": np.array(self._obs, np.float32),
            "actions": np.array(self._act, np.float32),
            "rewards": np.array(self._rew, np.float64),
            "terminations": np.array(self._term, bool),
            "truncations": np.array(self._trunc, bool),
            "seed": np.array(self.seed),
        } | {f"info_{k}": np.array(v, np.float64) for k, v in self._infos.items()}


def record_episode(cfg: CollectConfig, seed: int) -> dict[str, np.ndarray]:
    """One oracle episode in the env, as arrays (observations have one more row than actions)."""
    env, oracle = _env_and_oracle(_key(cfg))  # both are reset below: nothing carries over between episodes
    rec = _Recorder(env, seed, EstimatorSpec(**cfg.estimator), GraspParams(**cfg.params))
    oracle.reset(rec.reference, rec.x_hat.copy())
    for k in range(cfg.max_steps):
        if rec.step(np.asarray(oracle.act(rec.x_hat, k), dtype=np.float32)):
            break
    return rec.arrays()


def _episode_path(work: Path, seed: int) -> Path:
    return work / f"episode_{seed:06d}.npz"


_UNREADABLE = (OSError, ValueError, EOFError, zipfile.BadZipFile)
"""What ``np.load`` raises for an episode file cut short or overwritten (pickles are never loaded)."""


def _recorded(path: Path) -> bool:
    """Whether the episode file is there and whole; one that is cut short or unreadable (a crash,
    a full disk, an edit) is removed with a warning, so the collection records it again."""
    if not path.exists():
        return False
    try:
        with np.load(path, allow_pickle=False) as data:
            whole = "actions" in data.files and all(data[k].size >= 0 for k in data.files)  # reads every array
    except _UNREADABLE:
        whole = False
    if not whole:
        warnings.warn(f"{path} is not a whole episode file: recording it again", RuntimeWarning, stacklevel=2)
        path.unlink(missing_ok=True)
    return whole


def _save_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path, suffix=".tmp.npz") as tmp:  # np.savez keeps a name ending in .npz
        np.savez(tmp, **arrays)


def _collect_one(args: tuple[CollectConfig, int, str]) -> tuple[int, float]:
    cfg, seed, work = args
    t0 = time.perf_counter()
    _save_atomic(_episode_path(Path(work), seed), record_episode(cfg, seed))
    return seed, time.perf_counter() - t0


LOCKSTEP_ORACLES = ("cmaes", "cmaes-fast")
"""Oracles whose episodes are recorded many at once, in lock step, by the batched NumPy CMA-ES."""
LOCKSTEP_EPISODES = 64
"""Most episodes one worker records in lock step [episodes]. The search's NumPy work per
generation is nearly the same for 16 episodes as for 64, so larger groups spread it thinner
(one process, 200 steps: 176 transitions/s at 16, 258 at 64); an episode's voltages do not
depend on its group."""


def fast_cmaes_settings(cfg: CollectConfig) -> FastCMAESSettings:
    """The batched oracle's settings for ``cfg``: the pycma oracle's (shared fields) for "cmaes"."""
    overrides = dict(cfg.oracle_settings)
    if cfg.oracle == "cmaes":  # FastCMAESSettings extends CMAESSettings: every pycma field carries over
        overrides = asdict(CMAESSettings(**overrides))
    return FastCMAESSettings(**overrides)


@lru_cache(maxsize=4)
def _envs(key: str, n: int) -> list[GraspForceEnv]:
    cfg = json.loads(key)
    params = GraspParams(**cfg["params"])
    return [GraspForceEnv(params, max_steps=cfg["max_steps"]) for _ in range(n)]


def record_lockstep(
    cfg: CollectConfig, seeds: Sequence[int], done: Callable[[int, dict[str, np.ndarray]], None] | None = None
) -> list[dict[str, np.ndarray]]:
    """Episodes of ``seeds`` as :func:`record_episode` records them, but all advancing in lock
    step with one batched CMA-ES search per control step; ``done(seed, arrays)`` is called
    as each episode ends (to write it at once)."""
    E = len(seeds)
    envs = _envs(_key(cfg), E)
    s = fast_cmaes_settings(cfg)
    params = GraspParams(**cfg.params)
    oracle_sim = make_simulator("c", params, ModelOptions(friction=s.friction))  # type: ignore[arg-type]
    search = BatchedCMAES(oracle_sim, params, s, E)
    recs = [_Recorder(env, seed) for env, seed in zip(envs, seeds)]
    refs = [r.reference for r in recs]
    X_hat = np.stack([r.x_hat for r in recs])
    search.reset(np.stack([start_plan(params, x, s.horizon) for x in X_hat]), [s.seed] * E)
    offsets = substep_offsets(s.horizon)
    alive = np.ones(E, bool)
    out: list[dict[str, np.ndarray] | None] = [None] * E
    for k in range(cfg.max_steps):
        plans = search.solve(X_hat, np.stack([r(k * T_CONTROL + offsets) for r in refs]), alive)
        for e in np.flatnonzero(alive):
            ended = recs[e].step(np.asarray(plans[e, 0], dtype=np.float32))
            X_hat[e] = recs[e].x_hat
            if ended or k == cfg.max_steps - 1:
                alive[e] = False
                out[e] = recs[e].arrays()
                if done:
                    done(seeds[e], out[e])
        if not alive.any():
            break
    return [o for o in out if o is not None]


def _collect_chunk(args: tuple[CollectConfig, list[int], str]) -> list[tuple[int, float]]:
    cfg, seeds, work = args
    t0 = time.perf_counter()
    record_lockstep(cfg, seeds, lambda seed, arrays: _save_atomic(_episode_path(Path(work), seed), arrays))
    return [(s, time.perf_counter() - t0) for s in seeds]


def _record_missing(
    cfg: CollectConfig, work: Path, workers: int | None, ray_address: str | None, progress: Callable[[], None] | None
) -> dict[str, Any]:
    todo = [s for s in cfg.seeds if not _recorded(_episode_path(work, s))]
    t0 = time.perf_counter()
    if cfg.oracle in LOCKSTEP_ORACLES and todo:
        lanes = max(1, workers or default_workers())
        size = min(LOCKSTEP_EPISODES, -(-len(todo) // lanes))
        chunks = [todo[i : i + size] for i in range(0, len(todo), size)]
        ticks = iter([len(c) for c in chunks])  # the bar counts episodes; a job is a chunk (sizes equal but the last)
        tick = (lambda: [progress() for _ in range(next(ticks, size))]) if progress else None
        parallel_map(_collect_chunk, [(cfg, c, str(work)) for c in chunks], workers, ray_address, tick)
    else:
        parallel_map(_collect_one, [(cfg, s, str(work)) for s in todo], workers, ray_address, progress)
    wall = time.perf_counter() - t0
    steps = sum(int(np.load(_episode_path(work, s))["actions"].shape[0]) for s in todo)
    return {
        "recorded": len(todo),
        "skipped": len(cfg.seeds) - len(todo),
        "transitions": steps,
        "wall_s": wall,
        "transitions_per_s": steps / wall if wall > 0 and steps else None,
    }


def collect_episodes(
    cfg: CollectConfig,
    work: Path,
    workers: int | None = 1,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
) -> dict[str, Any]:
    """Record the missing episodes into ``work``; returns counts and throughput.

    Refused (:class:`DatasetError`) if ``work`` holds episodes of another configuration
    (:meth:`CollectConfig.identity`) or another process is collecting into it."""
    with collection_lock(work):
        check_identity(work, cfg.identity(), cfg.legacy_config())
        return _record_missing(cfg, work, workers, ray_address, progress)


def collect_dataset(
    dataset_id: str,
    cfg: CollectConfig,
    workers: int | None = 1,
    ray_address: str | None = None,
    progress: Callable[[], None] | None = None,
) -> tuple[dict[str, Any], Any]:
    """Record the missing episodes of ``dataset_id`` and (re)build its Minari dataset, under one lock.

    Refused before any episode runs if the id is malformed, another process collects into
    it, or its episodes were recorded with another configuration."""
    work = episodes_folder(dataset_id)
    with collection_lock(work):
        check_identity(work, cfg.identity(), cfg.legacy_config())
        stats = _record_missing(cfg, work, workers, ray_address, progress)
        return stats, _build(dataset_id, cfg, work)


def load_episodes(work: Path, seeds: Sequence[int]) -> list[dict[str, np.ndarray]]:
    missing = [s for s in seeds if not _episode_path(work, s).exists()]
    if missing:
        raise FileNotFoundError(
            f"{work}: episodes of seeds {missing[:5]}{'…' if len(missing) > 5 else ''} "
            "are not recorded yet; run the collection again to finish it"
        )
    episodes = []
    for s in seeds:
        try:
            with np.load(_episode_path(work, s), allow_pickle=False) as data:
                episodes.append({k: data[k] for k in data.files})
        except _UNREADABLE as exc:
            raise DatasetError(
                f"{_episode_path(work, s)} is not a whole episode file ({type(exc).__name__}): "
                "run the collection again, which records it anew"
            ) from None
    return episodes


def code_version() -> str:
    """The code's commit as datasets and cards record it ("unknown" outside a checkout)."""
    return manifest.code_version() or "unknown"


def build_dataset(dataset_id: str, cfg: CollectConfig, work: Path):
    """The Minari dataset of every recorded episode, in seed order (replaces an older build)."""
    with collection_lock(work):
        check_identity(work, cfg.identity(), cfg.legacy_config())
        return _build(dataset_id, cfg, work)


def _build(dataset_id: str, cfg: CollectConfig, work: Path):
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    episodes = load_episodes(work, cfg.seeds)
    buffers = []
    for i, ep in enumerate(episodes):
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=int(ep["seed"]),
                observations=ep["observations"],
                actions=ep["actions"],
                rewards=ep["rewards"],
                terminations=ep["terminations"],
                truncations=ep["truncations"],
                infos={k: ep[f"info_{k}"] for k in INFO_KEYS},
            )
        )
    env = gym.make(ENV_ID, params=cfg.params, max_steps=cfg.max_steps)  # a spec that recovers this env
    description = json.dumps(
        cfg.identity()
        | {
            "seeds": [cfg.first_seed, cfg.first_seed + cfg.episodes],
            "max_steps": cfg.max_steps,
            "code_version": code_version(),
        }
    )
    return publish_dataset(
        dataset_id,
        lambda: minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=env,
            algorithm_name=f"{cfg.oracle} oracle (grasp-twin)",
            author="grasp-twin",
            code_permalink="https://example.invalid/grasp-twin",
            description=description,
            action_space=env.action_space,
            observation_space=env.observation_space,
        ),
    )
