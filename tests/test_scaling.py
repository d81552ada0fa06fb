"""The scaling study: its grid and files, exactly N episodes per cell, resume at every level,
and bad input refused in one line before any work."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("d3rlpy")
pytest.importorskip("minari")

from grasp_twin.cli.app import app
from grasp_twin.learning import offline
from grasp_twin.learning.datasets import episodes_digest
from grasp_twin.learning.offline import IQLSettings
from grasp_twin.learning.scaling import ScalingSpec, StudyError, cell_path, load_study_data, run_study

runner = CliRunner()
DATASET = "grasp/scaling-v0"
TINY_SET = ["--set", "batch_size=16", "--set", "hidden=[16,16]", "--set", "checkpoint_every=3"]
GRID = ["--episodes", "1,2", "--updates", "5,10", "--eval-seeds", "1000,1001", "--eval-steps", "20"]
TIMING = ("train", "eval_wall_s")  # wall times: the only fields two runs may differ in


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A dataset of 3 PID episodes of 20 steps (seeds 0, 1, 2) and a full study on it from the CLI."""
    from grasp_twin.learning.collect import CollectConfig, collect_dataset

    root = tmp_path_factory.mktemp("scaling")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        collect_dataset(DATASET, CollectConfig(oracle="pid", episodes=3, max_steps=20))
        res = runner.invoke(
            app,
            ["study", "scaling", "--dataset", DATASET, *GRID, "--out", str(root / "full"), "--workers", "1", *TINY_SET],
        )
        assert res.exit_code == 0, res.output + repr(res.exception)
    return root


@pytest.fixture(autouse=True)
def _minari(home, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(home / "minari"))


def _spec() -> ScalingSpec:
    return ScalingSpec(
        DATASET, (1, 2), (5, 10), (1000, 1001), 20, IQLSettings(batch_size=16, hidden=(16, 16), checkpoint_every=3)
    )


def _figures(cells):
    return [{k: v for k, v in c.items() if k not in TIMING} for c in cells]


def test_the_study_writes_a_cell_per_episode_and_update_count_with_its_held_out_figures(home):
    res = json.loads((home / "full" / "scaling.json").read_text())
    assert [(c["episodes"], c["updates"]) for c in res["cells"]] == [(1, 5), (1, 10), (2, 5), (2, 10)]
    for c in res["cells"]:
        assert {
            "return_mean",
            "angle_err_pct",
            "force_err_mean_pct",
            "force_err_max_N",
            "survived",
            "transitions",
            "train",
            "eval_wall_s",
            "learner",
            "data",
        } <= c.keys()
        for key in ("angle_err_pct", "force_err_mean_pct", "force_err_max_N"):
            assert c[key]["mean"] <= c[key]["worst"]
        assert c["survived"]["of"] == 2 and np.isfinite(c["return_mean"])
        assert c["train"]["updates_this_run"] == 5  # each cell trained only its own segment: 0→5, 5→10
    # a longer-trained cell is a different policy: the run went on instead of stopping at 5
    assert res["cells"][0]["return_mean"] != res["cells"][1]["return_mean"]
    assert res["study"]["eval_seeds"] == [1000, 1001] and res["study"]["iql"]["updates"] == 10
    table = (home / "full" / "scaling.md").read_text().strip().splitlines()
    rows = [ln for ln in table if ln.startswith("|")]
    assert len(rows) == 2 + 4 and rows[0].count("|") == rows[2].count("|") == 11
    assert rows[2].split("|")[1:4] == [" 1 ", " 20 ", " 5 "]  # episodes, transitions, updates
    assert (home / "full" / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    log = (home / "full" / "study.log").read_text().splitlines()
    assert len(log) == 4 and "updates/s" in log[0]


def test_a_cell_trains_on_exactly_the_first_n_episodes_in_seed_order(home):
    data = load_study_data(DATASET)
    assert data.seeds == [0, 1, 2]
    res = json.loads((home / "full" / "scaling.json").read_text())
    for c in res["cells"]:
        n = c["episodes"]
        want = sum(len(ep["actions"]) for ep in data.episodes[:n])
        assert want == 20 * n
        assert c["transitions"] == c["train"]["transitions"] == want  # the latter: what train_iql sampled from
        assert c["data"]["seeds"] == [0, n - 1]
        record = json.loads((home / "full" / f"N{n:05d}" / "run.json").read_text())
        assert record["dataset"]["episodes"] == n
        assert record["dataset"]["digest"] == c["data"]["digest"] == episodes_digest(data.episodes[:n])


def test_an_interrupted_study_resumes_to_the_same_cells_without_recomputing_finished_ones(home):
    out = home / "resumed"

    def killed(cell):
        raise KeyboardInterrupt("killed after the first cell")

    with pytest.raises(KeyboardInterrupt):
        run_study(_spec(), out, workers=1, on_cell=killed)
    first = cell_path(out, 1, 5)
    assert first.exists() and not cell_path(out, 1, 10).exists() and not (out / "scaling.json").exists()
    stamp = first.stat().st_mtime_ns
    res = run_study(_spec(), out, workers=1)
    assert first.stat().st_mtime_ns == stamp
    assert res["computed_now"] == [[1, 10], [2, 5], [2, 10]]
    full = json.loads((home / "full" / "scaling.json").read_text())
    assert _figures(res["cells"]) == _figures(full["cells"])
    # a cell whose result was lost after its snapshot was written: evaluated again, not trained
    cell_path(out, 2, 5).unlink()
    res = run_study(_spec(), out, workers=1)
    assert res["computed_now"] == [[2, 5]] and res["cells"][2]["train"] is None
    assert _figures(res["cells"]) == _figures(full["cells"])
    # a new episode count joins the finished study; the others are reused
    res = run_study(ScalingSpec(DATASET, (1, 2, 3), (5, 10), (1000, 1001), 20, _spec().iql), out, workers=1)
    assert res["computed_now"] == [[3, 5], [3, 10]] and res["cells"][5]["transitions"] == 60


def test_a_study_is_not_resumed_with_other_settings_or_data(home, tmp_path):
    out = home / "full"
    with pytest.raises(StudyError, match=r"iql.batch_size: recorded 16, now 32"):
        run_study(
            ScalingSpec(
                DATASET,
                (1, 2),
                (5, 10),
                (1000, 1001),
                20,
                IQLSettings(batch_size=32, hidden=(16, 16), checkpoint_every=3),
            ),
            out,
        )
    with pytest.raises(StudyError, match=r"eval_steps: recorded 20, now 30"):
        run_study(ScalingSpec(DATASET, (1, 2), (5, 10), (1000, 1001), 30, _spec().iql), out)
    # another dataset's first episode under the same folder: the subset's digest differs
    from grasp_twin.learning.collect import CollectConfig, collect_dataset

    collect_dataset("grasp/other-v0", CollectConfig(oracle="pid", episodes=2, max_steps=25))
    (tmp_path / "study").mkdir()
    moved = json.loads((out / "study.json").read_text()) | {"dataset": "grasp/other-v0"}
    (tmp_path / "study" / "study.json").write_text(json.dumps(moved))
    os.symlink(out / "N00001", tmp_path / "study" / "N00001")
    with pytest.raises(StudyError, match=r"episodes 1: .*dataset\.digest: recorded"):
        run_study(ScalingSpec("grasp/other-v0", (1,), (5, 10), (1000, 1001), 20, _spec().iql), tmp_path / "study")


@pytest.fixture
def no_training(monkeypatch):
    def started(*args, **kwargs):
        raise AssertionError("training started before the bad input was refused")

    monkeypatch.setattr(offline, "train_iql", started)


@pytest.mark.parametrize(
    "args, where, needle",
    [
        (["--episodes", "1,5"], "--episodes", "5 episodes asked, but dataset 'grasp/scaling-v0' holds 3 [episodes]"),
        (["--episodes", "2,1"], "--episodes", "strictly increasing [episodes]: 2,1 decreases"),
        (["--episodes", "1,1"], "--episodes", "strictly increasing [episodes]: 1,1 repeats"),
        (["--episodes", "0,1"], "--episodes", "integers ≥ 1 [episodes], got 0"),
        (["--episodes", "a"], "--episodes", "list of integers [episodes]"),
        (["--updates", "10,5"], "--updates", "strictly increasing [updates]"),
        (["--updates", "5,5"], "--updates", "repeats"),
        (["--dataset", "grasp/none-v0"], "--dataset", "no dataset 'grasp/none-v0'"),
        (["--dataset", "../x"], "--dataset", "is not of the form"),
        (["--eval-seeds", "1:3"], "--eval-seeds", "references of the training episodes"),
        (["--eval-seeds", "5,5"], "--eval-seeds", "must not repeat"),
        (["--eval-steps", "1"], "--eval-steps", "≥ 2 [control steps]"),
        (["--set", "updates=4"], "--set", "given by --updates"),
        (["--set", "expectile=2"], "--set", "IQLSettings.expectile"),
        (["--set", "batch_size=32"], "--out", "iql.batch_size: recorded 16, now 32"),
    ],
)
def test_bad_input_is_refused_in_one_line_before_any_training(home, no_training, args, where, needle):
    base = {
        "--dataset": DATASET,
        "--episodes": "1,2",
        "--updates": "5,10",
        "--eval-seeds": "1000,1001",
        "--eval-steps": "20",
        "--out": str(home / "full"),
    }
    given = dict(zip(args[::2], args[1::2]))
    argv = [x for k, v in base.items() if k not in given for x in (k, v)] + [
        x for k, v in given.items() if k != "--set" for x in (k, v)
    ]
    sets = [s for s in TINY_SET[1::2] if given.get("--set", "").split("=")[0] != s.split("=")[0]]
    argv += [x for s in sets + ([given["--set"]] if "--set" in given else []) for x in ("--set", s)]
    res = runner.invoke(app, ["study", "scaling", *argv])
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2, res.output + repr(res.exception)
    assert len(lines) == 1 and lines[0].startswith(f"Error: {where}: "), res.stderr
    assert needle in lines[0], lines[0]


def test_a_run_killed_between_checkpoints_resumes_from_its_checkpoint_to_the_same_cells(home, monkeypatch):
    out = home / "killed-mid-run"
    real = offline.train_iql
    calls = []

    def killed_at_4(episodes, settings, folder, **kw):  # updates 1…4 of the first segment, then a kill
        calls.append(kw["stop_after"])
        real(episodes, settings, folder, **kw | {"stop_after": 4})
        raise KeyboardInterrupt("killed at update 4 (the checkpoint is at 3)")

    monkeypatch.setattr(offline, "train_iql", killed_at_4)
    with pytest.raises(KeyboardInterrupt):
        run_study(_spec(), out, workers=1)
    assert calls == [5] and not cell_path(out, 1, 5).exists()
    monkeypatch.setattr(offline, "train_iql", lambda *a, **kw: calls.append(kw["stop_after"]) or real(*a, **kw))
    res = run_study(_spec(), out, workers=1)
    assert calls[1] == 2  # continued from the checkpoint at 3 to 5, not from 0
    assert res["cells"][0]["train"]["updates_this_run"] == 2
    full = json.loads((home / "full" / "scaling.json").read_text())
    assert _figures(res["cells"]) == _figures(full["cells"])
