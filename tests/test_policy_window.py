"""A policy with a history window, end to end: trained on windows of a sensorless dataset, exported with
its window's labels, run by the harness on the measurement exactly as the env's wrapper feeds it,
fine-tuned in its data's env, and linearised with the window as the controller's state."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("minari")
torch = pytest.importorskip("torch")

from grasp_twin.cli.main import app  # noqa: E402
from grasp_twin.learning.datasets import dataset_description, load_episodes_of  # noqa: E402
from grasp_twin.learning.offline import IQLSettings, settings_record, windowed_episodes  # noqa: E402
from grasp_twin.learning.policy import PolicyController, PolicyError, PolicySettings, load_policy  # noqa: E402
from grasp_twin.learning.taskenv import TaskEnv  # noqa: E402
from grasp_twin.model.params import GraspParams  # noqa: E402
from grasp_twin.model.realism.sensors import Measurement, SensorSpec  # noqa: E402
from grasp_twin.model.reference import reference_from_seed  # noqa: E402
from grasp_twin.model.task.env import EnvConfig, observation_labels  # noqa: E402
from grasp_twin.model.task.history import input_labels, window_labels, windowed_episode  # noqa: E402

runner = CliRunner()
K = 3


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res.stdout


@pytest.fixture(scope="module")
def windowed(tmp_path_factory):
    """A tiny sensorless dataset, an IQL run on its windows of K slots, and its export."""
    root = tmp_path_factory.mktemp("window")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    _ok(
        [
            "collect",
            "--oracle",
            "lqr",
            "--episodes",
            "2",
            "--steps",
            "30",
            "--out",
            "grasp/slw-v0",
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
            "ekf",
        ]
    )
    _ok(
        [
            "train",
            "iql",
            "--dataset",
            "grasp/slw-v0",
            "--updates",
            "4",
            "--out",
            str(root / "iql"),
            "--set",
            "batch_size=8",
            "--set",
            "checkpoint_every=2",
            "--set",
            "hidden=[8, 8]",
            "--set",
            f"history={K}",
        ]
    )
    _ok(
        ["export", "--run", str(root / "iql"), "--out", str(root / "pol"), "--eval-seeds", "1000", "--eval-steps", "12"]
    )
    yield root
    mp.undo()


def test_the_run_trains_on_the_wrappers_windows_and_records_them(windowed):
    record = json.loads((windowed / "iql" / "run.json").read_text())
    assert record["settings"]["history"] == K
    # a run without a window keeps the record it always had (no history key): older runs still resume
    assert "history" not in settings_record(IQLSettings()) and settings_record(IQLSettings(history=2))["history"] == 2
    eps, _ = load_episodes_of("grasp/slw-v0")
    win = windowed_episodes(eps, K)
    for ep, w in zip(eps, win):
        np.testing.assert_array_equal(w["observations"], windowed_episode(ep["observations"], ep["actions"], K))
        np.testing.assert_array_equal(w["actions"], ep["actions"])
    assert win[0]["observations"].shape == (31, K * (8 + 2))


def test_the_card_names_the_window_and_the_loader_holds_the_network_to_it(windowed):
    card = json.loads((windowed / "pol" / "card.json").read_text())
    labels = window_labels([*observation_labels("proximal"), ("V_1", "V"), ("V_2", "V")], K)
    assert card["history"] == K and card["observation_size"] == len(labels) == K * 10
    assert [tuple(x) for x in card["inputs"]] == labels == input_labels("proximal", K)
    assert card["inputs"][0][0] == f"theta_m1[t-{K - 1}]" and card["inputs"][-1][0] == "V_2[t]"
    assert load_policy(windowed / "pol").observations == K * 10
    # the same network under a card with another window is refused, naming both sizes
    bad = windowed / "bad"
    bad.mkdir()
    (bad / "policy.safetensors").write_bytes((windowed / "pol" / "policy.safetensors").read_bytes())
    (bad / "card.json").write_text(json.dumps(card | {"history": K + 1}))
    with pytest.raises(PolicyError, match=f"takes {K * 10} observations.*window of {K + 1}.*{(K + 1) * 10}"):
        load_policy(bad)


def test_the_controller_feeds_the_network_the_window_the_env_wrapper_gives(windowed):
    """Step the data's env (wrapped in HistoryObservation) and the controller side by side on the env's own
    measurement: the controller's voltages are the network's on the wrapper's window, bit for bit."""
    description = dataset_description("grasp/slw-v0")
    task = TaskEnv.of_dataset(description, K)
    env = task.make(40)
    net = load_policy(windowed / "pol").net
    ctl = PolicyController(GraspParams(), PolicySettings(str(windowed / "pol")))
    assert ctl.wants_measurement and ctl.history == K
    ref = reference_from_seed(3)
    obs, _ = env.reset(seed=3, options={"reference": ref})
    base = env.unwrapped
    ctl.reset(ref, np.zeros(8))
    for k in range(25):
        with torch.no_grad():
            want = net(torch.from_numpy(obs[None])).numpy()[0]
        got = ctl.act(np.zeros(8), k, base.measurement)
        np.testing.assert_array_equal(got, want.astype(float))
        obs, *_ = env.step(np.asarray(got, np.float32))
    with pytest.raises(TypeError, match="reads the measurement"):
        ctl.act(np.zeros(8), 25)


def test_the_task_env_is_the_datas_and_the_paper_task_keeps_the_old_records(windowed):
    task = TaskEnv.of_dataset(dataset_description("grasp/slw-v0"), K)
    assert task.params is None and task.settings["plant_spread"] == 0.25 and task.history == K
    rec = task.record()
    assert rec["history"] == K and rec["config"]["observation"] == "proximal" and "max_steps" not in rec["config"]
    assert TaskEnv.paper().is_paper() and TaskEnv.paper().record() is None
    assert not TaskEnv({}, GraspParams(), 2).is_paper()
    with pytest.raises(ValueError, match="history must be a window length"):
        TaskEnv({}, None, -1)
    with pytest.raises(ValueError, match="max_steps"):
        TaskEnv({"max_steps": 5})
    with pytest.raises(TypeError):
        TaskEnv({"observatoin": "proximal"})  # a typo is refused where the task is made
    assert EnvConfig(**task.settings).sensors == SensorSpec("realistic", "proximal")


def test_fine_tuning_runs_in_the_datas_env_with_the_window(windowed, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(windowed / "minari"))
    out = windowed / "cmp"
    table = json.loads(
        _ok(
            [
                "train",
                "compare",
                "--init",
                str(windowed / "iql"),
                "--arms",
                "iql",
                "--steps",
                "12",
                "--out",
                str(out),
                "--json",
                "--set",
                "batch_size=8",
                "--set",
                "episode_steps=6",
                "--set",
                "eval_every=6",
                "--set",
                "eval_steps=5",
                "--heldout",
                "none",
            ]
        )
    )
    assert table["env"]["history"] == K and table["env"]["config"]["plant_spread"] == 0.25
    record = json.loads((out / "iql" / "run.json").read_text())
    assert record["env"] == table["env"] and record["params"] is None
    # the selection figures are the start's own rollout in that env (its window, drawn plants)
    from grasp_twin.learning.offline import load_checkpoint
    from grasp_twin.learning.trainer import SELECTION_SEEDS  # 12 references (900–911)

    start, _, _ = load_checkpoint(windowed / "iql" / "checkpoint.pt", restore_rng=False)
    again = TaskEnv.of_dataset(dataset_description("grasp/slw-v0"), K).rollout(start.predict, SELECTION_SEEDS, 5)
    assert table["rows"]["baseline"]["selection_return"] == pytest.approx(again["mean_return"], rel=1e-12)


def test_the_windowed_law_is_the_controllers_own_step_linearised(windowed):
    """From a rest of the window (every slot (o_op, u*), u* = π(that window)), the law's outputs on a
    sequence of small measurement deviations against act()'s deviation from the same controller fed y_op:
    equal to first order over several steps (the window's shift, its voltages fed back, the newest slot)."""
    from grasp_twin.oracle.stability import constant_reference

    channels = ("theta_m1", "theta_m2", "omega_m1", "omega_m2", "I_1", "I_2")
    theta, y_op = 0.3, np.array([2.0, 1.5, 0.0, 0.0, 0.3, 0.25])
    ctl, nominal = (PolicyController(GraspParams(), PolicySettings(str(windowed / "pol"))) for _ in range(2))
    u = np.array([3.0, 2.5])
    for _ in range(20):  # Newton on u = π(window of (o(y_op), u)): the window's own rest
        g = ctl.rest_output(theta, y_op, u, channels) - u
        G = np.column_stack(
            [
                (ctl.rest_output(theta, y_op, u + e, channels) - ctl.rest_output(theta, y_op, u - e, channels)) / 2e-6
                for e in np.eye(2) * 1e-6
            ]
        )
        u = u - np.linalg.solve(G - np.eye(2), g)
    assert np.abs(ctl.rest_output(theta, y_op, u, channels) - u).max() < 1e-9
    law = ctl.linear_law(theta, np.zeros(8), y_op, u, channels)
    assert law.A.shape == (K * 2 + (K - 1) * 8,) * 2 and not law.D.any()
    o_op = ctl._obs_of(theta, channels)(y_op)
    for c in (ctl, nominal):  # both at the rest: the window filled with (o_op, u*)
        c.reset(constant_reference(theta), np.zeros(8))
        c._window.reset(o_op, u)
        c._u, c._started = u.copy(), True
    dy = np.random.default_rng(1).normal(0.0, 1.0, (5, 6)) * np.array([1e-3, 1e-3, 1e-1, 1e-1, 1e-3, 1e-3])
    z, errs, sizes = np.zeros(law.A.shape[0]), [], []
    for t in range(5):
        lin = law.C @ z + law.Dy @ dy[t]
        z = law.A @ z + law.By @ dy[t]
        got = ctl.act(np.zeros(8), t, Measurement(y_op + dy[t], channels))
        ref = nominal.act(np.zeros(8), t, Measurement(y_op, channels))
        errs.append(np.abs(got - ref - lin).max())
        sizes.append(np.abs(lin).max())
    assert max(sizes) > 1e-4  # the deviations do move the output
    assert max(errs) < 1e-3 * max(sizes) + 2e-5  # first order, up to float32 rounding of the network


def test_analyze_linearises_a_windowed_policy_or_flags_the_point_without_a_rest(windowed):
    """`grasp analyze policy:PATH` on a windowed policy: each point is linearised at the window's rest (every slot
    the plant's rest reading and its holding voltage: the policy's own output there) or, where its loop holds no
    rest, flagged "no rest" with null figures — never a whole command refused for one point."""
    from grasp_twin.model.realism.plant import Plant
    from grasp_twin.model.realism.presets import preset
    from grasp_twin.model.symbolic.equilibrium import equilibrium

    out = json.loads(
        _ok(
            [
                "analyze",
                f"policy:{windowed / 'pol'}",
                "--points",
                "3",
                "--plant",
                "realistic",
                "--sensors",
                "realistic",
                "--observation",
                "proximal",
                "--estimator",
                "ekf",
                "--json",
            ]
        )
    )
    rows = next(iter(out["controllers"].values()))
    assert len(rows) == 3
    ctl = PolicyController(GraspParams(), PolicySettings(str(windowed / "pol")))
    nominal = preset("realistic")
    pm = Plant(nominal.params, nominal.options).model()
    channels = SensorSpec("realistic", "proximal").build(pm).channels
    for r in rows:
        if "no rest" in r["codes"]:
            assert r["spectral_radius"] is None and r["flags"][0].startswith("no rest: ")
            continue
        assert np.isfinite(r["spectral_radius"]) and r["margins"]["common"] is not None
        eq = equilibrium(nominal.params, theta_g=r["theta_g_rad"], force=r["F_g_N"], options=nominal.options)
        y = np.asarray(pm.measure(eq.x), dtype=float).ravel()[[pm.measurement_index(c) for c in channels]]
        # at the rest the window's output is the holding voltage
        np.testing.assert_allclose(ctl.rest_output(r["theta_rad"], y, eq.u, channels), eq.u, atol=1e-4)
