"""Hostile inputs to every `grasp` subcommand (issue 18), as one table, in the manner of
python-control's kwargs meta-test: each case is refused with exit status 2 and ONE line on
stderr, ``Error: WHERE: WHAT``, naming what was wrong, never a traceback, and before any work
starts (the work functions are replaced by ones that fail). A last test walks the app, so a
new subcommand without a case fails here.

Paths in a case are relative to a folder of prepared bad files (``{d}``); a case marked
``usage`` is one Click answers itself (a missing argument, a value of the wrong type): its
"Usage: … / Try … --help" lines are allowed above the one error line."""

from __future__ import annotations

import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from grasp_twin.cli.app import app

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def case(argv: str | list[str], message: str, usage: bool = False, xfail: str | None = None):
    args = argv.split() if isinstance(argv, str) else argv
    marks = [pytest.mark.xfail(strict=True, reason=xfail)] if xfail else []
    ident = " ".join(a.replace("{d}/", "").replace("{d}", "DIR") or "''" for a in args)
    return pytest.param(args, message, usage, id=ident, marks=marks)


EMPTY = ""  # an empty string as one argument (split() would drop it)
CASES = [
    # --- issue 18's findings, each as it was reported ---------------------------------------
    case("simulate --params {d}/latin1.toml", "latin1.toml: not a UTF-8 text file (byte 3)"),
    case("params --params {d}/latin1.toml", "latin1.toml: not a UTF-8 text file"),
    case("compare {d}/latin1.json", "latin1.json is not an evaluation.json of `grasp evaluate`: not UTF-8"),
    case("compare {d}/not_json.json", "not_json.json is not an evaluation.json of `grasp evaluate`: not valid JSON"),
    case("simulate --controller policy:{d}/latin1card", "latin1card/card.json is not a JSON card"),
    case("simulate --controller policy:{d}/notjsoncard", "notjsoncard/card.json is not a JSON card"),
    case("simulate --plants 3 --plant-spread 1e6", "--plant-spread: must be a scale in [0, 4] [–]"),
    case("evaluate --plants 2 --plant-spread 1e6", "--plant-spread: must be a scale in [0, 4] [–]"),
    case("simulate --controller cmaes --set horizon=100000", "CMAESSettings.horizon must be ≤ 200 [control steps]"),
    case("simulate --controller mpc --set horizon=5000", "MPCSettings.horizon must be ≤ 200 [control steps]"),
    case("sweep horizon --horizons 100000", "--horizons: H = 100000 is beyond the planners' 200 [control steps]"),
    case("bench sim --batch 100000000", "--batch: must be ≤ 65536 [trajectories], got 100000000"),
    case("hysteresis --out {d}/hy --period 1e-9", "--period: must be in [0.01, 100] [s], got 1e-09"),
    # a 100 s sweep runs in bounded memory (about 25 s: not a refusal, so not here); beyond 100 s it is refused
    case("hysteresis --out {d}/hy --plant realistic --period 100.5", "--period: must be in [0.01, 100] [s]"),
    # nothing listens on port 1: refused at once (connection refused), and within 5 s where nothing answers
    case("evaluate --ray 127.0.0.1:1", "--ray: nothing answers at 127.0.0.1:1 within 5 s"),
    case("train iql --dataset grasp/none-v0 --set learning_rate=1e9", "IQLSettings.learning_rate must be ≤ 0.1"),
    case("sweep pareto --weights 1e-3:1:100000000", "N must be ≤ 100 (each weight costs a CMA-ES episode"),
    case("analyze lqr --points 1000000", "--points: must be ≤ 100 [points], got 1000000"),
    case("sweep friction --mu-phi 0,1e6", "--mu-phi: μΦ = 1e+06 is beyond 2 [–]"),
    case("train residual --out {d}/res --set delta_f_max=1e6", "ResidualTrainSettings.delta_f_max must be ≤ 2.5 [N]"),
    case("train residual --out {d}/res --set delta_v_max=1e9", "ResidualTrainSettings.delta_v_max must be ≤ 48 [V]"),
    case("evaluate --workers 2 --ray local", "--ray: --workers counts local processes and --ray runs the episodes"),
    case("evaluate --ray local --workers 2", "--workers: --workers counts local processes"),
    case("train residual --out {d}/other", "other holds evaluation.json and no run.json: another command's folder"),
    case("export --run {d}/finished --out {d}/other", "other holds evaluation.json and no card.json"),
    case("analyze lqr lqr", "CONTROLLERS: each controller once: lqr lqr names one twice"),
    case("simulate --steps 100000000", "--steps: must be ≤ 10000000 [control steps]"),
    case("export --run {d}/partial --out {d}/exp", "the run stopped at 400 of its 100000 updates"),
    case(
        "collect --oracle pid --episodes 1 --steps 10 --out grasp/cut-v0",
        "grasp__cut-v0/collection.json is not readable JSON",
    ),
    # a policy folder whose first digested file was changed after its card was written
    case("evaluate --controller policy:{d}/tampered --seeds 1000 --steps 100", "is not the file its card describes"),
    case("simulate --controller policy:{d}/tampered", "is not the file its card describes"),
    case("bench policy --policy {d}/tampered", "is not the file its card describes"),
    case("export-c --policy {d}/tampered", "is not the file its card describes"),
    case("analyze policy:{d}/tampered", "is not the file its card describes"),
    # --- params, linearize ------------------------------------------------------------------
    case("params --params {d}", "--params: cannot read"),
    case("params --params {d}/not_toml.toml", "not_toml.toml: not valid TOML"),
    case("linearize --theta nan", "--theta: θ_g = nan rad is beyond the jaw's mechanical stop"),
    case("linearize --theta inf", "θ_g = inf rad is beyond the jaw's mechanical stop"),
    case("linearize --params {d}/latin1.toml", "latin1.toml: not a UTF-8 text file"),
    # --- simulate ---------------------------------------------------------------------------
    case("simulate --steps -5", "--steps: must be ≥ 1 [control steps], got -5"),
    case(["simulate", "--controller", EMPTY], "--controller: unknown controller ''"),
    case("simulate --controller nosuch", "--controller: unknown controller 'nosuch'"),
    case("simulate --controller policy:", "policy:PATH needs a path"),
    case("simulate --controller policy:{d}/missing", "no policy at"),
    case("simulate --controller policy:{d}/a_file", "a_file is a file: a policy is a folder"),
    case("simulate --controller policy:{d}/listcard", "listcard/card.json is not a JSON object"),
    case("simulate --controller residual", "residual needs a trained correction: residual:PATH"),
    case("simulate --controller residual:{d}/missing", "missing has no policy.safetensors"),
    case("simulate --controller open-loop:{d}/missing.csv", "No such file or directory"),
    case("simulate --controller open-loop:{d}", "Is a directory"),
    case("simulate --controller open-loop:{d}/latin1.toml", "latin1.toml: not a UTF-8 text file (byte 3)"),
    case("simulate --controller open-loop:{d}/garbage.csv", "line 2: V_1 = 'abc' is not a number [V]"),
    case("simulate --controller open-loop:{d}/nan.csv", "line 2: V_1 = 'nan' is not finite [V]"),
    case("simulate --out {d}/a_file", "--out: {d}/a_file exists and is not a folder"),
    case("simulate --params {d}", "--params: cannot read {d}"),
    case("simulate --plant-params {d}/latin1.toml", "--plant-params: {d}/latin1.toml: not a UTF-8 text file"),
    case("simulate --plant nosuch", "--plant: unknown plant preset 'nosuch'"),
    case(["simulate", "--sensors", EMPTY], "--sensors: unknown sensor model ''"),
    case("simulate --estimator kalman", "--estimator: unknown estimator 'kalman'"),
    case("simulate --plants 0", "--plants: must be ≥ 1 [plants], got 0"),
    case("simulate --plants 3 --plant-spread nan", "--plant-spread: must be a scale in [0, 4] [–]"),
    case("simulate --plant-option current_filter=nan", "ModelOptions.current_filter must be a real number"),
    case("simulate --steps abc", "Invalid value for '--steps'", usage=True),
    # --- evaluate ---------------------------------------------------------------------------
    case(["evaluate", "--seeds", EMPTY], "--seeds: seeds must be 'A:B' (A … B−1) or a list"),
    # a range was built as a list before any check: 0:10⁸ grew past 4 GB and did not return
    case("evaluate --seeds 0:100000000", "--seeds: seeds '0:100000000' names 100000000 values; at most 1000000"),
    case("evaluate --workers -1", "--workers: must be ≥ 1 [processes], got -1"),
    case("evaluate --plants 2 --plant-seed -1", "--plant-seed: must be ≥ 0"),
    case("evaluate --controller policy:{d}/latin1card", "latin1card/card.json is not a JSON card"),
    # --- compare, codegen, demo -------------------------------------------------------------
    case("compare {d}", "FILES: cannot read {d}: Is a directory"),
    case("compare {d}/list.json", "list.json is not an evaluation of `grasp evaluate`"),
    case("compare", "Missing argument 'files'", usage=True),
    case("codegen --params {d}/latin1.toml", "latin1.toml: not a UTF-8 text file"),
    case("codegen --out {d}/a_file", "--out: {d}/a_file exists and is not a folder"),
    case("demo --steps 0", "--steps: must be ≥ 2 [control steps], got 0"),
    case("demo --steps 100000000", "--steps: must be ≤ 1000000 [control steps]"),
    case("demo --seed -1", "--seed: must be ≥ 0"),
    case("demo --out {d}/a_file", "--out: {d}/a_file exists and is not a folder"),
    # --- sweeps -----------------------------------------------------------------------------
    case("sweep pareto --weights nan:1:5", "LO and HI must be finite and > 0 [1/N], got nan and 1"),
    case("sweep pareto --steps 1", "--steps: must be ≥ 2 [control steps]"),
    case("sweep pareto --ray 127.0.0.1:1", "--ray: nothing answers at 127.0.0.1:1"),
    case(["sweep", "horizon", "--horizons", EMPTY], "--horizons: horizons must be 'A:B'"),
    case(
        "sweep horizon --horizons 1:1000000000000", "horizons '1:1000000000000' names 999999999999 values; at most 200"
    ),
    case("sweep horizon --workers 2 --ray local", "--ray: --workers counts local processes"),
    case("sweep friction --mu-phi 0,inf", "--mu-phi: needs ≥ 2 finite values μΦ ≥ 0 [–]"),
    case("sweep friction --mu-phi nan", "--mu-phi: needs ≥ 2 finite values"),
    case(["sweep", "friction", "--mu-phi", EMPTY], "--mu-phi: must be comma-separated numbers μΦ [–], got ''"),
    case("sweep friction --ray local --workers 2", "--workers: --workers counts local processes"),
    case("sweep friction --seeds 0:1000000000000", "at most 1000000 [references]"),
    # --- collect ----------------------------------------------------------------------------
    case("collect --oracle nosuch", "--oracle: unknown oracle 'nosuch'"),
    case("collect --out ../escape-v0", "dataset id '../escape-v0' is not of the form namespace/name-vN"),
    case("collect --episodes 0", "CollectConfig.episodes must be ≥ 1 [episodes], got 0"),
    case("collect --steps 0", "CollectConfig.max_steps must be ≥ 1 [control steps], got 0"),
    case("collect --first-seed -1", "CollectConfig.first_seed must be ≥ 0"),
    # accepted, then every worker died on the draw (a traceback after the pool started)
    case(
        "collect --oracle pid --episodes 1 --steps 10 --out grasp/sp-v0 --plant-spread 1e6",
        "CollectConfig.plant_spread must be ≤ 4 [–], got 1000000.0",
    ),
    # --workers after --ray ran a local Ray cluster, then failed with a traceback
    case("collect --ray local --workers 2", "--workers: --workers counts local processes and --ray runs"),
    case("collect --workers 2 --ray local", "--ray: --workers counts local processes"),
    case("collect --ray 127.0.0.1:1", "--ray: nothing answers at 127.0.0.1:1"),
    # --- export, export-c -------------------------------------------------------------------
    case("export --run {d}/missing", "--run: no run folder at {d}/missing"),
    case("export --run {d}/a_file", "--run: {d}/a_file is a file, not a run folder"),
    case("export --run {d}/notjsonrun --out {d}/exp", "notjsonrun/run.json is not JSON"),
    case("export --run {d}/latin1run --out {d}/exp", "latin1run/run.json is not JSON: not UTF-8 text (byte 22)"),
    case("export --run {d}/listrun --out {d}/exp", "listrun/run.json is not a run record (a JSON object)"),
    case("export --run {d}/partial --eval-seeds x", "--eval-seeds: seeds must be 'A:B'"),
    case("export --run {d}/partial --eval-seeds 0:1000000000000", "--eval-seeds: seeds '0:1000000000000' names"),
    case("export --run {d}/partial --eval-steps 0", "--eval-steps: must be ≥ 1 [control steps], got 0"),
    case("export", "Missing option '--run'", usage=True),
    case("export-c --policy {d}/missing", "--policy: no policy at"),
    case("export-c --policy {d}/latin1card", "latin1card/card.json is not a JSON card"),
    # --- train ------------------------------------------------------------------------------
    case("train iql --dataset grasp/none-v0 --set learning_rate=nan", "IQLSettings.learning_rate must be a real"),
    case("train iql --dataset grasp/none-v0 --updates 0", "IQLSettings.updates must be ≥ 1 [updates], got 0"),
    case("train iql --dataset grasp/none-v0", "--dataset: no dataset 'grasp/none-v0'"),
    case(["train", "iql", "--dataset", EMPTY], "--dataset: dataset id '' is not of the form"),
    case("train td3 --init {d}/missing", "--init: no run folder at"),
    case("train td3 --init {d}/latin1run", "--init: {d}/latin1run/run.json is not JSON: not UTF-8"),
    case("train td3 --init {d}/partial --library jax", "--library: unknown library 'jax'"),
    case("train td3 --init {d}/partial --set learning_rate=1e9", "TD3Settings.learning_rate must be ≤ 0.1"),
    case("train compare --init {d}/missing", "--init: no run folder at"),
    case("train compare --init {d}/partial --arms nosuch", "--arms: unknown arm 'nosuch'"),
    case("train compare --init {d}/partial --heldout x", "--heldout: seeds must be 'A:B'"),
    case("train compare --init {d}/partial --heldout 0:1000000000000", "--heldout: seeds '0:1000000000000' names"),
    case("train residual --base mpc", "--base: unknown base controller 'mpc'"),
    case("train residual --out {d}/res --set start_spread=0.5", "ResidualTrainSettings.start_spread must be ≤ 0.15"),
    case("train residual --out {d}/res --set target=setpoints", "'setpoints' moves the PID's jaw reference"),
    case("train distil --out {d}/dis --set beta0=2", "DistilSettings.beta0 must be ≤ 1 [–]"),
    case("train distil --out {d}/dis --set updates=1e12", "--set"),
    case("train distil --out {d}/dis --set rounds=-1", "DistilSettings.rounds must be ≥ 0 [rounds]"),
    case('train distil --out {d}/dis --set inputs=["history"]', "DistilSettings.inputs: unknown input 'history'"),
    case("train distil --out {d}/dis --set inputs=previous_action", 'e.g. ["previous_action"]'),
    case("train distil --out {d}/other", "other holds evaluation.json and no run.json: another command's folder"),
    case("train distil --workers 0", "--workers: must be ≥ 1 [processes]"),
    case(
        "train student --out {d}/stu --set plant_seed=0",
        "StudentSettings.plant_seed: plant seeds (0, 1) are the evaluations'",
    ),
    case("train student --out {d}/stu --set plant_spread=-1", "StudentSettings.plant_spread must be > 0 [–]"),
    case("train student --out {d}/stu --set history=0", "StudentSettings.history must be ≥ 1 [agent steps]"),
    case("train student --out {d}/stu --set selection_seeds=[3]", "StudentSettings.selection_seeds: references apart"),
    case("train student --out {d}/stu --set plant=nowhere", "StudentSettings.plant / plant_spread"),
    case("evaluate --start-spread 0.3", "--start-spread: must be in [0, 0.15] [–]"),
    case("simulate --start-spread 0.3", "--start-spread: must be in [0, 0.15] [–]"),
    case("evaluate --controller cmaes-fast --start-spread 0.1", "--start-spread: cmaes-fast runs in lock step"),
    case("train student --out {d}/other", "other holds evaluation.json and no run.json: another command's folder"),
    case("train student --out {d}/stu --set teacher=pid:gain=1", "StudentSettings.teacher: controller 'pid:gain=1'"),
    case("train student --out {d}/stu --set teacher=policy", "StudentSettings.teacher: controller 'policy': one of"),
    case(
        "train residual-dagger --out {d}/rd --set plant_seed=1",
        "ResidualDaggerSettings.plant_seed: plant seeds (0, 1) are the evaluations'",
    ),
    case("train residual-dagger --out {d}/rd --set delta_f_max=5", "ResidualDaggerSettings.delta_f_max must be ≤ 2.5"),
    case("train residual-dagger --out {d}/rd --set history=0", "ResidualDaggerSettings.history must be ≥ 1 [agent"),
    case("train residual-dagger --out {d}/rd --set rounds=1e9", "--set"),
    case("train residual-dagger --out {d}/other", "other holds evaluation.json and no run.json: another command's"),
    case("bench updates --learners bc,sac", "--learners: unknown learner(s) ['sac']"),
    case("train finetune --method ppo --out {d}/ft", "FinetuneSettings.method must be one of td3, td3bc, iql"),
    case("train finetune --out {d}/ft --set exploration_std=-1", "FinetuneSettings.exploration_std must be ≥ 0 [V]"),
    case("train finetune --out {d}/ft --steps 0", "FinetuneSettings.steps must be ≥ 1 [env steps]"),
    case("train finetune --out {d}/other", "other holds evaluation.json and no run.json: another command's folder"),
    case("train residual --estimator measured", "--estimator: the residual's sensors are proximal"),
    # accepted, then a traceback from the first plant drawn
    case("train residual --out {d}/res --set plant_spread=1e6", "ResidualTrainSettings.plant_spread must be ≤ 4"),
    # --- study scaling ----------------------------------------------------------------------
    case("study scaling --dataset grasp/none-v0 --episodes 30,10", "--episodes: episode counts must be strictly"),
    case("study scaling --dataset grasp/none-v0 --updates 0,5", "--updates: update counts must be integers ≥ 1"),
    case(["study", "scaling", "--dataset", "grasp/none-v0", "--eval-seeds", EMPTY], "--eval-seeds: seeds must be"),
    case("study scaling --dataset grasp/none-v0 --eval-seeds 0:1000000000000", "--eval-seeds: seeds '0:100"),
    case("study scaling --dataset grasp/none-v0 --set learning_rate=1e9", "IQLSettings.learning_rate must be ≤ 0.1"),
    case("study scaling --dataset grasp/none-v0", "--dataset: no dataset 'grasp/none-v0'"),
    # --- identify, hysteresis, analyze, report ----------------------------------------------
    case("identify --log {d}/missing.csv --out {d}/id", "--log: {d}/missing.csv: cannot read the log"),
    case("identify --log {d} --out {d}/id", "--log: {d}: cannot read the log: Is a directory"),
    case("identify --log {d}/latin1.toml --out {d}/id", "--log: {d}/latin1.toml: cannot read the log"),
    case("identify --log {d}/garbage_log.csv --out {d}/id", "garbage_log.csv: missing column(s) t, theta_m1"),
    case(["identify", "--log", "{d}/a_file", "--fit", EMPTY, "--out", "{d}/id"], "--fit: name at least one"),
    # --- calibration --------------------------------------------------------------------------
    case("calibrate --log {d}/missing.csv --out {d}/cal", "--log: {d}/missing.csv: cannot read the bench log"),
    case("calibrate --log {d}/garbage_log.csv --out {d}/cal", "garbage_log.csv: missing column(s) t, segment"),
    case("calibrate --log {d}/latin1.toml --out {d}/cal", "--log: {d}/latin1.toml: cannot read the bench log"),
    case("calibrate --log {d}/missing.csv --fit r_p,nope", "--fit: CalibrateSettings.fit: unknown field(s) nope"),
    case("calibrate --log {d}/missing.csv --set prior_scale=-1", "CalibrateSettings.prior_scale must be ≥ 0"),
    case("bench-log --plant-index 100000", "--plant-index: must be ≤ 999"),
    case("bench-log --plant-spread 0.5", "--plant-spread: scales the spread of a drawn plant; give --plant-index"),
    case("bench-log --set cycles=100000", "BenchRoutine.cycles must be ≤ 100 [cycles]"),
    case("bench-log --set hold=1e9", "BenchRoutine.hold must be ≤ 10 [s]"),
    case("bench-log --set force_levels=[1.0,0.5]", "BenchRoutine.force_levels must be ≥ 2 ascending"),
    case("bench-log --out {d}/a_file/b.csv", "--out: {d}/a_file exists and is not a folder"),
    case("evaluate --calibrate --bench-set hold=-1 --steps 10", "BenchRoutine.hold must be > 0"),
    case("evaluate --calibrate-set prior_scale=1 --steps 10", "--calibrate: --bench-set and --calibrate-set take"),
    case("hysteresis --out {d}/hy --period nan", "--period: must be in [0.01, 100] [s], got nan"),
    case("hysteresis --out {d}/hy --amplitude inf", "--amplitude: must be in (0, 100) [rad], got inf"),
    case("hysteresis --out {d}/a_file", "--out: {d}/a_file exists and is not a folder"),
    case("hysteresis --out {d}/hy --plant nosuch", "--plant: unknown plant preset 'nosuch'"),
    case("force-floor --plant-spread -1", "--plant-spread: PlantDistribution.spread_scale must be ≥ 0 [–]"),
    case("force-floor --plant paper --plant-spread 0", "--plant-spread: r_p and r_tip are not both randomised"),
    case("force-floor --plants 100000", "--plants: must be ≤ 1000"),
    case("force-floor --plant nosuch", "--plant: unknown plant preset 'nosuch'"),
    case("analyze mpc", "CONTROLLER: 'mpc' has no linear law to analyse"),
    case("analyze lqr --gain-margin nan", "Thresholds.gain_margin must be finite [dB], got nan"),
    case("analyze lqr --phase-margin inf", "Thresholds.phase_margin must be finite [deg], got inf"),
    case("report --runs {d}/missing", "--runs: {d}/missing is not a folder"),
    case("report --runs {d}/a_file", "--runs: {d}/a_file is not a folder"),
    case("report --runs {d} --policies {d}/a_file", "--policies: {d}/a_file is not a folder"),
    # --- bench ------------------------------------------------------------------------------
    case("bench sim --steps 0", "--steps: must be ≥ 10 [control steps], got 0"),
    case("bench controllers --steps 100000000", "--steps: must be ≤ 100000 [control steps]"),
    case("bench controllers --lockstep -1", "--lockstep: must be ≥ 1 [episodes], got -1"),
    case("bench controllers --lockstep 100000000", "--lockstep: must be ≤ 256 [episodes]"),
    case("bench labels --workers 0", "--workers: must be ≥ 1 [processes], got 0"),
    case("bench labels --ray 127.0.0.1:1", "--ray: nothing answers at 127.0.0.1:1 within 5 s"),
    case("bench labels --chunk 0", "--chunk: must be ≥ 1 [states], got 0"),
    case("bench labels --steps 100000000", "--steps: must be ≤ 100000 [states]"),
    case("bench policy --policy {d}/missing", "--policy: no policy at"),
    case("bench policy --policy {d}/a_file", "--policy: {d}/a_file is a file: a policy is a folder"),
    case("bench policy --policy {d}/latin1card", "latin1card/card.json is not a JSON card"),
    case("bench policy --policy {d}/listcard", "listcard/card.json is not a JSON object"),
    case("bench online --init {d}/missing --out {d}/bo", "--init: no run folder at"),
    case("bench online --init {d}/partial --out {d}/bo", "--init: {d}/partial/checkpoint.pt is not a learner file"),
    case("bench online --init {d}/partial --out {d}/bo --steps 0", "--steps: must be ≥ 1 [env steps], got 0"),
]


@pytest.fixture(scope="module")
def bad(tmp_path_factory):
    """The folder ``{d}`` of bad files: not UTF-8, not JSON or TOML, tampered, cut short, foreign."""
    import torch

    d = tmp_path_factory.mktemp("hostile")
    (d / "latin1.toml").write_bytes("# résistance\nR = 8.1\n".encode("latin-1"))
    (d / "latin1.json").write_bytes('{"note": "résumé"}'.encode("latin-1"))
    (d / "not_json.json").write_text("pid was good\n")
    (d / "not_toml.toml").write_text("R = = 8\n")
    (d / "list.json").write_text("[1, 2]")
    (d / "a_file").write_text("")
    (d / "garbage.csv").write_text("V_1,V_2\nabc,def\n")
    (d / "nan.csv").write_text("V_1,V_2\nnan,1\n")
    (d / "garbage_log.csv").write_text("hello,world\n1,2\n")
    for name in ("tampered", "latin1card", "notjsoncard", "listcard"):
        shutil.copytree(REPO / "policies" / "grasp-td3", d / name)
    # the first file the card digests, whatever the policy format names it
    first = next(iter(json.loads((d / "tampered" / "card.json").read_text())["digests"]))
    with open(d / "tampered" / first, "ab") as f:
        f.write(b"\0appended")
    (d / "latin1card" / "card.json").write_bytes('{"note": "résumé"}'.encode("latin-1"))
    (d / "notjsoncard" / "card.json").write_text('{"stage": ')
    (d / "listcard" / "card.json").write_text("[]")
    # runs as train iql leaves them: run.json and a checkpoint recording its step (killed at 400, or done)
    for name, planned in (("partial", 100_000), ("finished", 400)):
        (d / name).mkdir()
        (d / name / "run.json").write_text(json.dumps({"kind": "iql", "settings": {"updates": planned}}))
        torch.save({"step": 400}, d / name / "checkpoint.pt")
    for name, text in (
        ("latin1run", '{"kind": "iql", "n": "é"}'.encode("latin-1")),
        ("notjsonrun", b'{"kind": '),
        ("listrun", b"[1]"),
    ):
        (d / name).mkdir()
        (d / name / "run.json").write_bytes(text)
    (d / "other").mkdir()
    (d / "other" / "evaluation.json").write_text("{}")
    cut = d / "datasets" / "_episodes" / "grasp__cut-v0"  # a collection whose record was cut short
    cut.mkdir(parents=True)
    (cut / "collection.json").write_text('{"env": ')
    return d


WORK = [
    ("oracle.harness", "run_closed_loop"),
    ("oracle.simulation", "stream_closed_loop"),  # simulate's episode (bound at its import)
    ("oracle.simulation", "stream_open_loop"),
    ("oracle.evaluate", "run_tasks"),
    ("oracle.sweeps", "run_tasks"),
    ("learning.collect", "_record_missing"),
    ("learning.offline", "train_iql"),
    ("learning.residual_train", "train_residual"),
    ("learning.distil", "train_distil"),
    ("learning.distil_export", "export_distilled"),
    ("learning.student", "train_student"),
    ("learning.student_export", "export_student"),
    ("learning.residual_dagger", "train_residual_dagger"),
    ("learning.distil_finetune", "train_finetune"),
    ("learning.bench", "bench_updates"),
    ("learning.export", "export_with_card"),
    ("model.realism.hysteresis", "clamped_sweep"),
    ("model.realism.force_path", "force_path_floor"),
    ("oracle.bench", "bench_labels"),  # bench labels (read from its module at the call)
]


@pytest.fixture
def no_work(monkeypatch, bad, tmp_path):
    """Any work that starts fails the case (the refusal must come first); defaults write under tmp_path."""

    def started(*args, **kwargs):
        raise AssertionError("the work started before the bad input was refused")

    for module, name in WORK:  # by module path: a package may re-export a function under the module's name
        monkeypatch.setattr(importlib.import_module(f"grasp_twin.{module}"), name, started)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(bad / "datasets"))
    monkeypatch.chdir(tmp_path)  # default output folders (runs/…, policies/grasp-td3) are not the checkout's


def test_importing_the_learning_stage_prints_nothing():
    # d3rlpy's gym prints a banner at import; grasp_twin.learning holds it back (its __init__)
    out = subprocess.run([sys.executable, "-c", "import grasp_twin.learning, d3rlpy"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stderr == "" and out.stdout == "", out.stderr


@pytest.mark.parametrize("args, message, usage", CASES)
def test_hostile_input_is_refused_in_one_line(args, message, usage, bad, no_work):
    d = str(bad)
    res = runner.invoke(app, [a.format(d=d) for a in args])
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception  # no Python error
    assert "Traceback" not in res.output
    assert res.exit_code == 2, res.output
    lines = res.stderr.splitlines()
    if usage:  # Click's own answer: its usage line and hint, a blank line, then the error
        assert lines[0].startswith("Usage: ") and lines[1].startswith("Try ") and not lines[2], res.stderr
        lines = lines[3:]
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    assert message.format(d=d) in lines[0]


def _leaf_commands(cmd, path=()):
    for name, sub in getattr(cmd, "commands", {}).items():
        if hasattr(sub, "commands"):
            yield from _leaf_commands(sub, (*path, name))
        else:
            yield (*path, name)


def test_every_subcommand_has_a_hostile_case():
    covered = set()
    for p in CASES:
        args = p.values[0]
        covered |= {args[:1][0]} | {" ".join(args[:2])}
    missing = [" ".join(path) for path in _leaf_commands(typer.main.get_command(app)) if " ".join(path) not in covered]
    assert not missing, f"subcommands with no hostile-input case: {missing}"
