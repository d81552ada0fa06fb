"""``grasp collect``, ``grasp train iql|td3``, ``grasp export`` and ``grasp bench policy``."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.progress import Progress
from rich.table import Table

from .common import RayOpt, bench_app, console
from .common import emit_json as _emit_json
from .common import raw_settings as _settings

app = typer.Typer()  # this module's commands; grasp_twin.cli.app merges them into `grasp`

train_app = typer.Typer(no_args_is_help=True, help="Offline IQL, then online TD3 (resumable from checkpoints).")
app.add_typer(train_app, name="train")
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="Setting NAME=VALUE (repeatable).")]


def _bar(total: int, label: str):
    bar = Progress(console=console, transient=True)
    return bar, bar.add_task(label, total=total)


@app.command()
def collect(
    oracle: Annotated[str, typer.Option(help="mpc | cmaes")] = "mpc",
    episodes: Annotated[int, typer.Option(min=1, help="Episodes, one reference each.")] = 10,
    out: Annotated[str, typer.Option(help="Minari dataset id, e.g. grasp/mpc-v0.")] = "grasp/mpc-v0",
    steps: Annotated[int, typer.Option(min=1, help="Steps per episode.")] = 3000,
    first_seed: Annotated[int, typer.Option(help="Reference seeds start here (evaluation uses 1000+).")] = 0,
    workers: Annotated[int | None, typer.Option(help="Local worker processes (default: all cores).")] = None,
    ray_address: RayOpt = None,
    settings: SetOpt = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Record oracle episodes in GraspForce-v0 into a Minari dataset; rerun the same command to resume."""
    from grasp_twin.learning.collect import CollectConfig, build_dataset, collect_episodes, datasets_root

    cfg = CollectConfig(oracle=oracle, oracle_settings=_settings(settings), episodes=episodes, first_seed=first_seed,
                        max_steps=steps)
    work = datasets_root() / "_episodes" / out.replace("/", "__")
    bar, task = _bar(episodes, f"collecting {oracle} episodes")
    with bar:
        stats = collect_episodes(cfg, work, workers, ray_address,
                                 progress=lambda: bar.update(task, advance=1))
    ds = build_dataset(out, cfg, work)
    res = stats | {"dataset": out, "episodes": ds.total_episodes, "total_steps": ds.total_steps,
                   "path": str(datasets_root() / out)}
    if as_json:
        _emit_json(res)
        return
    console.print(f"dataset {out}: {ds.total_episodes} episodes, {ds.total_steps} transitions; recorded "
                  f"{stats['recorded']} now ({stats['skipped']} already on disk) in {stats['wall_s']:.1f} s"
                  + (f", {stats['transitions_per_s']:.0f} transitions/s" if stats["transitions_per_s"] else ""))


def _load_episodes(dataset_id: str):
    import minari

    from grasp_twin.learning.collect import datasets_root
    from grasp_twin.learning.offline import episodes_from_minari

    datasets_root()
    return episodes_from_minari(minari.load_dataset(dataset_id))


@train_app.command("iql")
def train_iql_cmd(
    dataset: Annotated[str, typer.Option(help="Minari dataset id.")],
    updates: Annotated[int | None, typer.Option(help="Gradient updates (default: the paper's 10⁶).")] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/iql/DATASET).")] = None,
    settings: SetOpt = None,
) -> None:
    """Offline IQL on the dataset; checkpoints every K updates; rerun to resume."""
    from grasp_twin.learning.offline import IQLSettings, train_iql

    overrides = _settings(settings) | ({"updates": updates} if updates else {})
    if "hidden" in overrides:
        overrides["hidden"] = tuple(overrides["hidden"])
    s = IQLSettings(**overrides)
    folder = out or Path("runs/iql") / dataset.replace("/", "__")
    eps = _load_episodes(dataset)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "dataset.json").write_text(json.dumps({"dataset": dataset}))
    bar, task = _bar(s.updates, "IQL updates")
    with bar:
        res = train_iql(eps, s, folder, progress=lambda n: bar.update(task, completed=n))
    res.pop("algo")
    (folder / "result.json").write_text(json.dumps(res, indent=2))
    console.print(f"IQL: {res['updates']} updates ({res['updates_this_run']} now, "
                  f"{res['updates_per_s'] or 0:.0f} updates/s) on {res['transitions']} transitions → {folder}")


def load_iql(folder: Path):
    """The IQL learner of a run folder (rebuilt on its dataset, weights from the checkpoint)."""
    from grasp_twin.learning.offline import V_MAX_DEFAULT, IQLSettings, load_checkpoint, make_iql, make_mdp, to_mdp_arrays

    s = json.loads((folder / "settings.json").read_text())
    s["hidden"] = tuple(s["hidden"])
    settings = IQLSettings(**s)
    dataset = json.loads((folder / "dataset.json").read_text())["dataset"]
    eps = _load_episodes(dataset)
    arrays = to_mdp_arrays(eps)
    algo = make_iql(settings, arrays["observations"], V_MAX_DEFAULT)  # as train_iql scaled the actions
    algo.build_with_dataset(make_mdp(arrays))
    load_checkpoint(algo, folder / "checkpoint.pt")
    return algo, eps, dataset, settings


@train_app.command("td3")
def train_td3_cmd(
    init: Annotated[Path, typer.Option(help="IQL run folder (its checkpoint.pt).")],
    steps: Annotated[int | None, typer.Option(help="Environment steps (default: the paper's 2·10⁵).")] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder (default runs/td3/<IQL folder name>).")] = None,
    settings: SetOpt = None,
) -> None:
    """Online TD3 from the IQL model (actor, critics, targets, scalers); rerun to resume."""
    from grasp_twin.learning.online import TD3Settings, train_td3

    iql, eps, dataset, iql_settings = load_iql(init)
    s = TD3Settings(**(_settings(settings) | ({"steps": steps} if steps else {})))
    folder = out or Path("runs/td3") / init.name
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "init.json").write_text(json.dumps({"iql": str(init), "dataset": dataset,
                                                  "iql_settings": asdict(iql_settings)}, indent=2))
    bar, task = _bar(s.steps, "TD3 env steps")
    with bar:
        res = train_td3(iql, eps, s, folder, progress=lambda n: bar.update(task, completed=n))
    res.pop("algo")
    (folder / "result.json").write_text(json.dumps(res, indent=2, default=str))
    console.print(f"TD3: {res['steps']} env steps ({res['env_steps_per_s'] or 0:.0f}/s); transfer check "
                  f"{res['transfer']}; best {res['best']} → {folder}")


@app.command("export")
def export_cmd(
    run: Annotated[Path, typer.Option(help="TD3 run folder (best.d3) or IQL run folder (checkpoint.pt).")],
    out: Annotated[Path, typer.Option(help="Policy folder.")] = Path("policies/grasp-td3"),
    eval_seeds: Annotated[str, typer.Option(help="Held-out references for the card's metrics.")] = "1000:1020",
    eval_steps: Annotated[int, typer.Option(min=1)] = 3000,
) -> None:
    """TorchScript + ONNX of the actor with its scalers, checked equal to the model, and a card."""
    import d3rlpy

    from grasp_twin.learning.collect import code_version
    from grasp_twin.learning.export import export_policy
    from grasp_twin.learning.offline import quiet_d3rlpy, to_mdp_arrays
    from grasp_twin.oracle.evaluate import evaluate, parse_seeds
    from grasp_twin.oracle.registry import ControllerSpec

    quiet_d3rlpy()
    if (run / "best.d3").exists():
        init = json.loads((run / "init.json").read_text())
        _, eps, dataset, _ = load_iql(Path(init["iql"]))
        algo = d3rlpy.load_learnable(str(run / "best.d3"))
        stage = "td3"
        training = {"td3": json.loads((run / "settings.json").read_text()),
                    "td3_result": json.loads((run / "result.json").read_text()) if (run / "result.json").exists()
                    else None, "iql": init["iql_settings"]}
    else:
        algo, eps, dataset, iql_settings = load_iql(run)
        stage = "iql"
        training = {"iql": asdict(iql_settings)}
    obs = to_mdp_arrays(eps)["observations"]
    idx = np.random.default_rng(0).choice(len(obs), size=min(1024, len(obs)), replace=False)
    card = {"stage": stage, "dataset": dataset, "training": training, "commit": code_version(),
            "observation": "full", "action": "volts [V_1, V_2], saturated at ±V_max"}
    card = export_policy(algo, out, obs[np.sort(idx)], card)
    seeds = parse_seeds(eval_seeds)
    ev = evaluate(ControllerSpec("policy", {"path": str(out)}), seeds, eval_steps, workers=None)
    card["evaluation"] = {"seeds": eval_seeds, "steps": eval_steps, "table": ev["table"]}
    (out / "card.json").write_text(json.dumps(card, indent=2, default=str) + "\n")
    console.print(f"exported {card['parameters']} parameters ({card['fp32_bytes'] / 1024:.0f} KB FP32) to {out}; "
                  f"export check {card['export_check']}")


@bench_app.command("policy")
def bench_policy_cmd(
    path: Annotated[Path | None, typer.Option(help="Policy folder (default: the shipped one).")] = None,
    calls: Annotated[int, typer.Option(min=100)] = 5000,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Inference latency per step (p50, p99), batch 1, one thread, for each runtime."""
    from grasp_twin.learning.bench import bench_policy
    from grasp_twin.learning.policy import SHIPPED

    res = bench_policy(path or SHIPPED, calls)
    if as_json:
        _emit_json(res)
        return
    table = Table(title=f"policy inference, batch 1, one thread, {calls} calls ({res['parameters']} parameters)")
    for col in ("runtime", "p50 [ms]", "p99 [ms]"):
        table.add_column(col, justify="right")
    for name, r in res["runtimes"].items():
        table.add_row(name, f"{r['p50_ms']:.4f}", f"{r['p99_ms']:.4f}")
    console.print(table)
