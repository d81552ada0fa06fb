"""The DAgger round loop of the distillation (:mod:`learning.distil`) and the student (:mod:`learning.student`).

A run is rounds 0 … n: each gathers its labelled data (round 0 the teacher alone, then the previous
round's policy mixed with the teacher), trains the network on all the data so far from the previous
round's weights, saves it as a policy folder and scores it on selection episodes. Files under
``out/rounds/rNN/``: ``data.npz`` (written atomically when all its episodes are in), ``policy/`` and
``selection.json`` (the round's entry of the curve, written last); ``curve.json`` and ``best.json`` when
every round is done. A rerun skips what is on disk: a round's data are reloaded, a selected round's
weights are reloaded for the next one, so an interrupted run ends as an uninterrupted one does (a round's
training being a function of the previous weights, the aggregated data and the seed).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grasp_twin.model.atomic import atomic_path, write_json_atomic


def round_dir(out: Path, r: int) -> Path:
    return out / "rounds" / f"r{r:02d}"


def save_data(path: Path, data: dict[str, np.ndarray]) -> None:
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **data)  # type: ignore[arg-type]  # numpy's stub types **kwds as its allow_pickle


def load_data(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def aggregate(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The rounds' samples together: inputs, labels, episode index and step."""
    keys = ("obs", "labels", "episode", "k")
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def successor(episode: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Index of each sample's successor in its episode (itself at an episode's last step)."""
    nxt = np.arange(len(k)) + 1
    last = np.ones(len(k), bool)
    last[:-1] = (episode[1:] != episode[:-1]) | (k[1:] != k[:-1] + 1)
    return np.where(last, np.arange(len(k)), np.minimum(nxt, len(k) - 1))


def fresh_init(net):
    """``weights.network`` gives zero weights for loading; training starts from torch's default init."""
    import torch

    for m in net.modules():
        if isinstance(m, torch.nn.Linear):
            m.reset_parameters()
    for p in net.parameters():
        p.requires_grad_(True)
    return net.train()


def trainable_copy(net):
    """A trainable copy of a loaded network (loaded ones are frozen and in evaluation mode)."""
    import copy

    twin = copy.deepcopy(net)
    for p in twin.parameters():
        p.requires_grad_(True)
    return twin.train()


RESERVED_PLANT_SEEDS = (0, 1)
"""Plant seeds the evaluations use (0: the goal plants, held out; 1: the estimator's training side)."""


def check_plant_seeds(owner: str, settings: Any, training_references: int) -> None:
    """Refuse (``SettingError``) the seeds of a DAgger run over randomised plants that would mix training,
    selection and evaluation: its ``plant_seed`` and ``selection_plant_seed`` (neither reserved, not
    equal) and its ``selection_seeds`` (none of the training references 0 … n − 1, none held out, ≥ 1000)."""
    from grasp_twin.model.settings import SettingError

    for name in ("plant_seed", "selection_plant_seed"):
        if getattr(settings, name) in RESERVED_PLANT_SEEDS:
            raise SettingError(
                f"{owner}.{name}: plant seeds {RESERVED_PLANT_SEEDS} are the evaluations' "
                f"(0 the held-out goal plants, 1 the estimator's training side), got {getattr(settings, name)}"
            )
    if settings.plant_seed == settings.selection_plant_seed:
        raise SettingError(f"{owner}: the selection plants need a seed apart from the training plants'")
    seeds = settings.selection_seeds
    if not seeds or any(s < training_references or s >= 1000 for s in seeds):
        raise SettingError(
            f"{owner}.selection_seeds: references apart from the training ones "
            f"(0 … {training_references - 1}) and the held-out ones (1000 …), got {list(seeds)}"
        )


def episode_data(indices: Sequence[int], episodes: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    """A round's labelled episodes (each with ``obs``, ``labels``, ``k``, ``survived``) as one round's data:
    float32 inputs and labels, each sample's episode index (``indices``, in order) and step, survival per
    episode."""
    return {
        "obs": np.concatenate([e["obs"] for e in episodes]).astype(np.float32),
        "labels": np.concatenate([e["labels"] for e in episodes]).astype(np.float32),
        "episode": np.concatenate([np.full(len(e["obs"]), i) for i, e in zip(indices, episodes)]),
        "k": np.concatenate([e["k"] for e in episodes]),
        "survived": np.array([e["survived"] for e in episodes]),
    }


def lost_then_errors(sel: dict[str, Any]) -> tuple[int, float]:
    """(lost, force % + angle %): a round that loses a grasp sorts after every one that does not."""
    return (int(sel["lost"] > 0), float(sel["force_err_mean_pct"] + sel["angle_err_pct"]))


def caps_fit(
    net,
    data: dict[str, np.ndarray],
    updates: int,
    batch: int,
    learning_rate: float,
    lambda_T: float,
    seed: int,
    sum_outputs: bool = True,
) -> dict[str, float]:
    """``updates`` Adam steps on ``data`` (``obs``, ``labels``, ``episode``, ``k``) of

        L = mean ‖π(w) − u*‖² + λ_T·mean ‖π(w) − π(w′)‖²

    (w′ the next window of the same episode: CAPS's temporal term), the step size cosine-decayed to 1 % of
    ``learning_rate``, minibatches from a generator seeded by ``seed``; ``sum_outputs`` False takes the mean
    over the outputs instead of their sum. Returns the two terms over the last tenth of the updates
    (``fit``, ``temporal``), the rate and the samples; trains ``net`` in place."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    obs = torch.as_tensor(data["obs"], dtype=torch.float32)
    lab = torch.as_tensor(data["labels"], dtype=torch.float32)
    succ = torch.as_tensor(successor(data["episode"], data["k"]))
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, updates, eta_min=0.01 * learning_rate)
    sums = {"fit": 0.0, "temporal": 0.0}
    tail = max(1, updates // 10)
    t0 = time.perf_counter()
    for i in range(updates):
        idx = torch.randint(len(obs), (batch,), generator=gen)
        both = net(torch.cat([obs[idx], obs[succ[idx]]]))
        u, u_next = both[:batch], both[batch:]
        if sum_outputs:
            fit = ((u - lab[idx]) ** 2).sum(1).mean()
            temporal = ((u - u_next) ** 2).sum(1).mean()
        else:
            fit = ((u - lab[idx]) ** 2).mean()
            temporal = ((u - u_next) ** 2).mean()
        loss = fit + lambda_T * temporal
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if i >= updates - tail:  # the figures of the last tenth
            sums["fit"] += float(fit.detach()) / tail
            sums["temporal"] += float(temporal.detach()) / tail
    seconds = time.perf_counter() - t0
    net.eval()
    return sums | {"updates_per_s": updates / seconds if seconds > 0 else float("nan"), "samples": len(obs)}


@dataclass(frozen=True)
class Rounds:
    """What the loop asks of its trainer, round by round."""

    count: int
    """Rounds 0 … count − 1 [rounds]."""
    gather: Callable[[int, Path | None], dict[str, np.ndarray]]
    """(r, the previous round's policy folder or None) → the round's data: ``obs``, ``labels``,
    ``episode``, ``k`` and ``survived`` (one per episode)."""
    new_network: Callable[[dict[str, np.ndarray]], Any]
    """The round-0 network, from the aggregated data."""
    train: Callable[[Any, dict[str, np.ndarray], int], dict[str, float]]
    """(network, aggregated data, r) → the fit's figures; trains in place."""
    save: Callable[[Path, Any, int], Any]
    """(policy folder, network, r): the round's policy."""
    select: Callable[[Path], dict[str, Any]]
    """The policy folder → its selection figures."""
    score: Callable[[dict[str, Any]], tuple]
    """Selection figures → a sort key, lowest kept."""
    beta: Callable[[int], float]
    """The teacher's share of round r's applied steps [–]."""
    episodes: Callable[[int], int]
    """Round r's episodes [episodes]."""
    line: Callable[[dict[str, Any]], str]
    """A round's entry as a line of the log."""
    kept: Callable[[dict[str, Any]], bool] | None = None
    """Whether the best entry may be used at all (``best.json``'s ``kept``); None: not recorded."""
    load: Callable[[Path], Any] | None = None
    """A saved round's policy folder → its network, to train the next round from; None: a policy
    folder's (:func:`learning.policy.load_policy`)."""


def run_rounds(out: Path, rounds: Rounds, say: Callable[[str], None]) -> dict[str, Any]:
    """The loop of the module docstring into ``out`` (whose ``run.json`` the caller has checked); returns
    ``{"curve", "best", "best_policy"}``."""
    import torch

    from .policy import load_policy

    parts: list[dict[str, np.ndarray]] = []
    curve: list[dict[str, Any]] = []
    net = None
    for r in range(rounds.count):
        folder = round_dir(out, r)
        folder.mkdir(parents=True, exist_ok=True)
        data_file, policy_dir, sel_file = folder / "data.npz", folder / "policy", folder / "selection.json"
        t0 = time.perf_counter()
        gathered = not data_file.exists()
        if not gathered:
            data = load_data(data_file)
        else:
            data = rounds.gather(r, None if r == 0 else round_dir(out, r - 1) / "policy")
            save_data(data_file, data)
        gather_s = time.perf_counter() - t0
        parts.append(data)
        if sel_file.exists():  # trained and selected before: reload its weights for the next round
            net = load_policy(policy_dir).net if rounds.load is None else rounds.load(policy_dir)
            entry = json.loads(sel_file.read_text())
            curve.append(entry)
            say(rounds.line(entry))
            continue
        agg = aggregate(parts)
        net = rounds.new_network(agg) if net is None else trainable_copy(net)
        # one thread: a second one made the updates ten times slower on a shared, loaded machine
        torch.set_num_threads(1)
        fit = rounds.train(net, agg, r)
        rounds.save(policy_dir, net, r)
        sel = rounds.select(policy_dir)
        entry = {
            "round": r,
            "beta": rounds.beta(r),
            "episodes": rounds.episodes(r),
            "labels": int(len(data["obs"])),
            "labels_total": int(len(agg["obs"])),
            "rollouts_held": int(data["survived"].sum()),
            # labels/s of this call's gather (its workers' start included); None for data read from disk
            "labels_per_s": len(data["obs"]) / gather_s if gathered and gather_s > 0 else None,
            "fit": fit,
            "selection": sel,
            "score": list(rounds.score(sel)),
        }
        write_json_atomic(sel_file, entry)
        curve.append(entry)
        say(rounds.line(entry))
    best = min(curve, key=lambda e: tuple(e["score"]))
    result = {"curve": curve, "best": best["round"], "best_policy": str(round_dir(out, best["round"]) / "policy")}
    write_json_atomic(out / "curve.json", curve)
    kept = {} if rounds.kept is None else {"kept": rounds.kept(best)}
    write_json_atomic(
        out / "best.json", {"round": best["round"], "policy": result["best_policy"], "score": best["score"]} | kept
    )
    return result


__all__ = [
    "RESERVED_PLANT_SEEDS",
    "Rounds",
    "aggregate",
    "caps_fit",
    "check_plant_seeds",
    "episode_data",
    "fresh_init",
    "load_data",
    "lost_then_errors",
    "round_dir",
    "run_rounds",
    "save_data",
    "successor",
    "trainable_copy",
]
