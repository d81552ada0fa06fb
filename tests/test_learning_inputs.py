"""Bad input to the learning commands: one line, exit status 2, found before any work starts."""

import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest
from typer.testing import CliRunner

pytest.importorskip("d3rlpy")
pytest.importorskip("minari")

from grasp_twin.cli.main import app
from grasp_twin.learning.policy import PAPER_POLICY

runner = CliRunner()


@pytest.fixture(autouse=True)
def _minari_home(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


def _refused(args, *needles):
    """Exit status 2 and every needle in the one-line message (rich panels of typer are unwrapped)."""
    res = runner.invoke(app, args)
    flat = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2, res.output + repr(res.exception)
    for needle in needles:
        assert needle in flat, flat
    return res


def _one_line(res):
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr


def _collect(out, *extra):
    res = runner.invoke(
        app,
        [
            "collect",
            "--oracle",
            "pid",
            "--episodes",
            "2",
            "--steps",
            "20",
            "--workers",
            "1",
            "--out",
            out,
            "--json",
            *extra,
        ],
    )
    return res


def test_train_iql_refuses_zero_and_negative_updates_before_loading_anything():
    # --updates 0 used to run the full 10⁶ (a falsy zero); a negative count "succeeded" without a checkpoint
    _one_line(
        _refused(
            ["train", "iql", "--dataset", "grasp/none-v0", "--updates", "0"],
            "--updates",
            "IQLSettings.updates must be ≥ 1",
            "got 0",
        )
    )
    _refused(["train", "iql", "--dataset", "grasp/none-v0", "--updates", "-5"], "got -5")
    _refused(["train", "iql", "--dataset", "grasp/none-v0", "--set", "expectile=1.5"], "IQLSettings.expectile")
    _refused(["train", "iql", "--dataset", "grasp/none-v0", "--set", "hidden=[0]"], "IQLSettings.hidden")
    _refused(["train", "iql", "--dataset", "grasp/none-v0", "--set", "batch_size=2.5"], "must be an integer")


def test_train_td3_refuses_zero_and_negative_steps():
    _one_line(_refused(["train", "td3", "--init", "nowhere", "--steps", "0"], "TD3Settings.steps must be ≥ 1"))
    _refused(["train", "td3", "--init", "nowhere", "--steps", "-3"], "got -3")
    _refused(["train", "td3", "--init", "nowhere", "--set", "exploration_std=-1"], "TD3Settings.exploration_std")


def test_train_iql_refuses_a_dataset_that_is_not_there(tmp_path):
    _one_line(
        _refused(
            ["train", "iql", "--dataset", "grasp/none-v0", "--updates", "5"],
            "--dataset",
            "no dataset 'grasp/none-v0'",
            str(tmp_path / "minari"),
        )
    )
    _refused(["train", "iql", "--dataset", "../up-v0"], "not of the form namespace/name-vN")
    assert not (tmp_path / "runs").exists()


def test_train_td3_refuses_an_init_that_is_no_iql_run(tmp_path):
    _one_line(_refused(["train", "td3", "--init", str(tmp_path / "nowhere")], "--init", "no run folder at"))
    (tmp_path / "empty").mkdir()
    _refused(["train", "td3", "--init", str(tmp_path / "empty")], "is not a training run (no run.json)")
    (tmp_path / "td3run").mkdir()
    (tmp_path / "td3run" / "run.json").write_text(json.dumps({"kind": "td3"}))
    _refused(["train", "td3", "--init", str(tmp_path / "td3run")], "is a TD3 run, not an IQL run")
    (tmp_path / "nockpt").mkdir()
    (tmp_path / "nockpt" / "run.json").write_text(json.dumps({"kind": "iql", "dataset": {"id": "grasp/x-v0"}}))
    _refused(["train", "td3", "--init", str(tmp_path / "nockpt")], "has no checkpoint.pt")
    (tmp_path / "nockpt" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    _refused(["train", "td3", "--init", str(tmp_path / "nockpt")], "is not a learner file")


def test_export_refuses_a_run_that_is_not_there(tmp_path):
    _one_line(
        _refused(
            ["export", "--run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "p")], "--run", "no run folder at"
        )
    )
    _refused(["export", "--run", str(tmp_path), "--out", str(tmp_path / "p")], "is not a training run")
    _refused(["export", "--run", str(tmp_path), "--eval-seeds", "5:2"], "--eval-seeds")
    assert not (tmp_path / "p").exists()


def test_bench_policy_refuses_a_path_that_is_not_there(tmp_path):
    _one_line(_refused(["bench", "policy", "--path", str(tmp_path / "nowhere")], "--policy", "no policy at"))


@pytest.fixture
def policy_copy(tmp_path):
    folder = tmp_path / "pol"
    shutil.copytree(PAPER_POLICY, folder)
    return folder


def _card(folder, **changes):
    card = json.loads((folder / "card.json").read_text()) | changes
    (folder / "card.json").write_text(json.dumps(card))


def test_training_and_export_refuse_to_write_into_another_commands_folder(tmp_path):
    other = tmp_path / "evaluate"
    other.mkdir()
    (other / "evaluation.json").write_text("{}")
    _refused(
        ["train", "residual", "--steps", "10", "--out", str(other)],
        "--out",
        "holds evaluation.json and no run.json: another command's folder",
    )
    assert sorted(p.name for p in other.iterdir()) == ["evaluation.json"]


def test_a_network_swapped_into_a_policy_folder_is_refused_before_it_is_loaded(tmp_path, policy_copy):
    # another network of the same shape (the offline policy's) under the fine-tuned one's card: its
    # figures would be claimed for weights they are not of; the card's digest tells them apart
    from grasp_twin.learning.cards import digests
    from grasp_twin.learning.policy import PolicyError, load_policy

    assert json.loads((policy_copy / "card.json").read_text())["digests"] == digests(policy_copy)
    load_policy(policy_copy)  # the shipped pair as it is
    shutil.copyfile(PAPER_POLICY.parent / "grasp-iql" / "policy.safetensors", policy_copy / "policy.safetensors")
    with pytest.raises(PolicyError, match="is not the file its card describes"):
        load_policy(policy_copy)
    ev = ["evaluate", "--seeds", "1000", "--steps", "5", "--workers", "1", "--out", str(tmp_path / "ev")]
    _refused([*ev, "--controller", f"policy:{policy_copy}"], "is not the file its card describes")


def test_policy_controller_refuses_missing_corrupt_and_mismatched_policies(tmp_path, policy_copy):
    ev = ["evaluate", "--seeds", "1000", "--steps", "5", "--workers", "1", "--out", str(tmp_path / "ev")]
    _refused([*ev, "--controller", f"policy:{tmp_path / 'nowhere'}"], "no policy at")
    _card(policy_copy, parameters=123)  # a card that claims another network than the file holds
    _refused([*ev, "--controller", f"policy:{policy_copy}"], "gives 123 parameters", "has 69634")
    _card(policy_copy, parameters=69634, observation="proximal")
    _refused([*ev, "--controller", f"policy:{policy_copy}"], "takes 12 observations", "has 8")
    (policy_copy / "card.json").write_text("{not json")
    _refused([*ev, "--controller", f"policy:{policy_copy}"], "is not a JSON card")
    (policy_copy / "card.json").unlink()
    _refused([*ev, "--controller", f"policy:{policy_copy}"], "no card at")
    (policy_copy / "policy.safetensors").unlink()
    _refused([*ev, "--controller", f"policy:{policy_copy}"], "no policy.safetensors in", "TorchScript, a program")
    assert not (tmp_path / "ev").exists()  # refused before the evaluation ran


def test_collect_refuses_bad_ids_and_leaves_nothing_that_breaks_later_collections(tmp_path):
    import minari

    for bad in ("bad id", "../escape-v0", "/abs/x-v0", "noversion", "grasp/../../x-v0", "_episodes/x-v0"):
        _one_line(
            _refused(
                ["collect", "--oracle", "pid", "--episodes", "1", "--steps", "5", "--out", bad],
                "--out",
                "is not of the form namespace/name-vN",
            )
        )
    # a malformed id used to leave "<root>/bad id/data", on which Minari's listing (and every later build) failed
    assert not (tmp_path / "escape-v0").exists()
    root = tmp_path / "minari"
    assert not root.exists() or os.listdir(root) == []
    res = _collect("grasp/good-v0")
    assert res.exit_code == 0, res.output
    assert list(minari.list_local_datasets()) == ["grasp/good-v0"]
    # such a folder left by an older version no longer breaks a collection (the build does not list datasets)
    (root / "bad id" / "data").mkdir(parents=True)
    res = _collect("grasp/good-v0", "--episodes", "3")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 3


def test_collect_refuses_bad_counts():
    _refused(["collect", "--oracle", "pid", "--episodes", "0", "--out", "grasp/c-v0"], "CollectConfig.episodes")
    _refused(["collect", "--oracle", "pid", "--first-seed", "-1", "--out", "grasp/c-v0"], "CollectConfig.first_seed")
    _refused(["collect", "--oracle", "pid", "--steps", "0", "--out", "grasp/c-v0"], "CollectConfig.max_steps")
    _refused(["collect", "--oracle", "nope", "--out", "grasp/c-v0"], "unknown oracle 'nope'")
    _refused(["collect", "--oracle", "pid", "--set", "damping=abc", "--out", "grasp/c-v0"], "PIDSettings.damping")


def test_collect_into_an_id_with_other_settings_is_refused_and_the_same_settings_resume(tmp_path):
    first = _collect("grasp/s-v0")
    assert first.exit_code == 0, first.output
    _one_line(
        _refused(
            ["collect", "--oracle", "pid", "--episodes", "2", "--steps", "21", "--workers", "1", "--out", "grasp/s-v0"],
            "other settings",
            "env_config.max_steps: recorded 20, now 21",
        )
    )
    _refused(
        [
            "collect",
            "--oracle",
            "pid",
            "--episodes",
            "2",
            "--steps",
            "20",
            "--set",
            "damping=0.5",
            "--out",
            "grasp/s-v0",
        ],
        "oracle_settings.damping: recorded 0.9, now 0.5",
    )
    _refused(
        ["collect", "--oracle", "pid", "--episodes", "2", "--steps", "20", "--first-seed", "7", "--out", "grasp/s-v0"],
        "first_seed: recorded 0, now 7",
    )
    _refused(
        ["collect", "--oracle", "lqr", "--episodes", "2", "--steps", "20", "--out", "grasp/s-v0"],
        'oracle: recorded "pid", now "lqr"',
    )
    again = _collect("grasp/s-v0")  # the same command resumes: nothing left to record
    assert again.exit_code == 0, again.output
    res = json.loads(again.stdout)
    assert res["recorded"] == 0 and res["skipped"] == 2 and res["episodes"] == 2
    more = _collect("grasp/s-v0", "--episodes", "3")  # the same settings may ask for more episodes
    assert json.loads(more.stdout)["recorded"] == 1 and json.loads(more.stdout)["episodes"] == 3


def test_a_second_collection_on_one_id_is_refused_while_the_first_runs(tmp_path):
    from grasp_twin.learning.datasets import episodes_folder

    first = _collect("grasp/l-v0")
    assert first.exit_code == 0
    work = episodes_folder("grasp/l-v0")
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from grasp_twin.learning.datasets import collection_lock
        with collection_lock(Path({str(work)!r})):
            print("locked", flush=True)
            time.sleep(60)
        """),
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=os.environ.copy(),
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        _one_line(
            _refused(
                [
                    "collect",
                    "--oracle",
                    "pid",
                    "--episodes",
                    "3",
                    "--steps",
                    "20",
                    "--workers",
                    "1",
                    "--out",
                    "grasp/l-v0",
                ],
                "being collected by another process",
                f"pid {holder.pid}",
            )
        )
    finally:
        holder.kill()
        holder.wait()
    # the refused run changed nothing; with the holder gone (the kernel drops its lock) the collection goes on
    assert sorted(p.name for p in work.glob("episode_*.npz")) == ["episode_000000.npz", "episode_000001.npz"]
    res = _collect("grasp/l-v0", "--episodes", "3")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["episodes"] == 3


def test_an_output_folder_that_cannot_be_written_is_refused_before_training(tmp_path):
    assert _collect("grasp/w-v0").exit_code == 0
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    iql = ["train", "iql", "--dataset", "grasp/w-v0", "--updates", "2", "--set", "batch_size=4"]
    _one_line(_refused([*iql, "--out", str(blocker)], "--out", "is a file, not a folder"))
    _refused([*iql, "--out", str(blocker / "sub")], "cannot create", "Not a directory")


def test_two_collections_started_together_end_with_one_intact_dataset(tmp_path):
    import minari

    cmd = [
        sys.executable,
        "-c",
        "from grasp_twin.cli.main import app; app()",
        "collect",
        "--oracle",
        "pid",
        "--episodes",
        "8",
        "--steps",
        "300",
        "--workers",
        "1",
        "--out",
        "grasp/race-v0",
        "--json",
    ]
    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy())
        for _ in range(2)
    ]
    results = [(p.wait(timeout=120), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    assert codes in ([0, 0], [0, 2]), results  # both in turn, or one refused; neither crashed
    for code, _, err in results:
        if code == 2:
            assert "being collected by another process" in err
    ds = minari.load_dataset("grasp/race-v0")
    assert ds.total_episodes == 8 and ds.total_steps == 8 * 300


def test_the_bench_policy_table_names_its_units():
    res = runner.invoke(app, ["bench", "policy", "--calls", "100"])
    assert res.exit_code == 0, res.output
    flat = " ".join(res.stdout.split())
    assert "p50 [µs]" in flat and "p99 [µs]" in flat and "latency per call [µs]" in flat
    from grasp_twin.learning.policy import SHIPPED, load_policy

    assert f"{load_policy(SHIPPED).parameters} parameters" in flat  # the default policy's own count
