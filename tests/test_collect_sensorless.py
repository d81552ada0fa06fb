"""Collection on the sensorless problem: drawn plants, proximal sensors, the oracle reading its estimate."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("minari")

from grasp_twin.cli.main import app
from grasp_twin.learning.collect import CollectConfig, record_episode
from grasp_twin.learning.datasets import DatasetError, dataset_description
from grasp_twin.model.estimation.estimator import EstimatorSpec
from grasp_twin.model.params import GraspParams
from grasp_twin.model.reference import reference_from_seed
from grasp_twin.model.symbolic.dynamics import GraspModel
from grasp_twin.model.task.env import GraspForceEnv
from grasp_twin.oracle.registry import ControllerSpec, make_controller

runner = CliRunner()
SETTING = dict(
    oracle="lqr",
    max_steps=40,
    observation="proximal",
    sensors="realistic",
    plant_preset="realistic",
    plant_spread=0.25,
    estimator={"name": "ekf"},
)


def test_an_episode_is_the_oracle_acting_on_its_estimate_of_the_seeds_drawn_plant():
    cfg = CollectConfig(**SETTING)
    got = record_episode(cfg, 7)
    # the same episode by hand: the env draws the plant from the seed, the EKF reads its sensors
    env = GraspForceEnv(None, **cfg.env_settings())
    ref = reference_from_seed(7)
    _obs, _ = env.reset(seed=7, options={"reference": ref})
    est = EstimatorSpec(name="ekf").build(GraspModel(GraspParams()), env.sensor_model)
    lqr = make_controller(ControllerSpec("lqr", {}), GraspParams())
    x_hat = est.reset(env.measurement)
    lqr.reset(ref, x_hat.copy())
    actions = []
    for k in range(40):
        a = np.asarray(lqr.act(x_hat, k), dtype=np.float32)
        actions.append(a)
        env.step(a)
        x_hat = est.update(env.measurement, a.astype(float))
    np.testing.assert_array_equal(got["actions"], np.array(actions))
    assert got["observations"].shape == (41, env.observation_space.shape[0])
    drawn = env.plant_params
    assert drawn != GraspParams()  # a drawn plant, not the design model
    env.reset(seed=8, options={"reference": reference_from_seed(8)})
    assert env.plant_params != drawn  # another seed, another plant


def test_the_dataset_records_the_setting_and_the_card_takes_its_observation(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    res = runner.invoke(
        app,
        [
            "collect",
            "--oracle",
            "lqr",
            "--episodes",
            "2",
            "--steps",
            "20",
            "--out",
            "grasp/sl-v0",
            "--workers",
            "1",
            "--plant",
            "realistic",
            "--plant-spread",
            "0.25",
            "--sensors",
            "realistic",
            "--observation",
            "proximal",
            "--estimator",
            "ekf-adaptive",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    desc = dataset_description("grasp/sl-v0")
    cfg = desc["env_config"]
    assert cfg["observation"] == "proximal" and cfg["plant_spread"] == 0.25 and cfg["plant_preset"] == "realistic"
    assert cfg["sensors"]["name"] == "realistic" and cfg["sensors"]["channels"] == "proximal"
    # the adaptive EKF runs on the plant preset's structure, as `grasp evaluate --estimator ekf-adaptive` does
    assert desc["estimator"]["name"] == "ekf-adaptive" and desc["estimator"]["structure"] == "realistic"
    assert json.loads(res.stdout)["total_steps"] == 40
    # a policy learnt from it is exported with the data's observation, and its return is the data's env's
    res = runner.invoke(
        app,
        [
            "train",
            "iql",
            "--dataset",
            "grasp/sl-v0",
            "--updates",
            "4",
            "--out",
            str(tmp_path / "iql"),
            "--set",
            "batch_size=8",
            "--set",
            "checkpoint_every=2",
            "--set",
            "hidden=[8, 8]",
        ],
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app,
        [
            "export",
            "--run",
            str(tmp_path / "iql"),
            "--out",
            str(tmp_path / "pol"),
            "--eval-seeds",
            "1000",
            "--eval-steps",
            "15",
        ],
    )
    assert res.exit_code == 0, res.output
    card = json.loads((tmp_path / "pol" / "card.json").read_text())
    assert card["observation"] == "proximal" and card["observation_size"] == 8
    # the run folder and the policy folder each carry a manifest of their files (model/manifest.py)
    from grasp_twin.model.manifest import read_manifest

    assert {"run.json", "checkpoint.pt", "result.json"} <= set(read_manifest(tmp_path / "iql", "train-iql").files)
    pol = read_manifest(tmp_path / "pol", "policy")
    assert {"card.json", "policy.safetensors", "policy.onnx"} <= set(pol.files) and pol.command.startswith(
        "grasp export"
    )
    from grasp_twin.learning.online import rollout_policy
    from grasp_twin.learning.runs import load_run
    from grasp_twin.learning.taskenv import env_settings

    again = rollout_policy(load_run(tmp_path / "iql").algo.predict, None, [1000], 15, **env_settings(cfg))
    assert card["evaluation"]["mean_return"] == again["mean_return"]


def test_settings_the_oracle_cannot_run_on_are_refused():
    with pytest.raises(DatasetError, match="through the measured state: give an estimator"):
        CollectConfig(**(SETTING | {"estimator": {}}))
    with pytest.raises(DatasetError, match="lock step on the nominal, fully measured plant only"):
        CollectConfig(**(SETTING | {"oracle": "cmaes"}))
    with pytest.raises(ValueError, match="plant_spread"):
        CollectConfig(**(SETTING | {"plant_spread": -1.0}))
    res = runner.invoke(
        app,
        [
            "collect",
            "--oracle",
            "lqr",
            "--episodes",
            "1",
            "--out",
            "grasp/x-v0",
            "--observation",
            "proximal",
            "--sensors",
            "realistic",
        ],
    )
    assert res.exit_code == 2 and "give an estimator" in res.output
    res = runner.invoke(
        app, ["collect", "--oracle", "lqr", "--episodes", "1", "--out", "grasp/x-v0", "--estimator", "kalman"]
    )
    assert res.exit_code == 2 and "unknown estimator 'kalman'" in res.output
