"""Policies as data: the weights file and the card's architecture, checked; nothing in a folder runs."""

import hashlib
import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from grasp_twin.learning.policy import SHIPPED, PolicyError, load_policy  # noqa: E402
from grasp_twin.learning.weights import (  # noqa: E402
    WEIGHTS,
    Architecture,
    WeightsError,
    from_layers,
    network,
    read_weights,
    save_weights,
)


def _random(arch: Architecture, seed: int = 0):
    net = network(arch)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.state_dict().values():
            p.copy_(torch.rand(p.shape, generator=g) + 0.5)  # positive: a valid std and high > low
        if arch.output == "box":
            net.high.add_(net.low.abs() + 1.0)
    return net


def _reseal(folder, **card_changes):
    """Record the weights file's present digest (and any card change): the next check must catch it."""
    card = json.loads((folder / "card.json").read_text()) | card_changes
    card["digests"] = card["digests"] | {WEIGHTS: hashlib.sha256((folder / WEIGHTS).read_bytes()).hexdigest()}
    (folder / "card.json").write_text(json.dumps(card))


@pytest.fixture
def shipped_copy(tmp_path):
    folder = tmp_path / "pol"
    shutil.copytree(SHIPPED, folder)
    return folder


@pytest.mark.parametrize(
    "arch",
    [Architecture(12, (256, 256), 2), Architecture(5, (7,), 1, "tanh", "unit"), Architecture(3, (), 2)],
    ids=["paper", "tanh-unit", "linear"],
)
def test_weights_round_trip_bit_for_bit_and_write_the_same_bytes_twice(arch, tmp_path):
    net = _random(arch)
    path = save_weights(tmp_path, net)
    first = path.read_bytes()
    save_weights(tmp_path, net)
    assert path.read_bytes() == first  # a digest of the weights is a digest of the network
    back = read_weights(
        path,
        Architecture.from_record(json.loads(json.dumps(arch.record())), "card"),
        hashlib.sha256(first).hexdigest(),
        "card",
    )
    x = torch.randn(64, arch.inputs, dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(back(x), net(x))
    assert all(torch.equal(a, b) for a, b in zip(back.state_dict().values(), net.state_dict().values()))


def test_loading_a_policy_unpickles_and_runs_nothing_from_its_folder(shipped_copy, monkeypatch):
    # the exports beside the weights are replaced by junk, and every loader that can run code is
    # made to fail: the policy still loads, acts and is benchmarked (TorchScript and ONNX made in memory)
    from typer.testing import CliRunner

    from grasp_twin.cli.main import app

    (shipped_copy / "policy.pt").write_bytes(b"PK\x03\x04 not a TorchScript archive")
    (shipped_copy / "policy.onnx").write_bytes(b"not an ONNX graph")

    def refuse(*args, **kwargs):
        raise AssertionError("a loader that can run code was called")

    monkeypatch.setattr(torch.jit, "load", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    policy = load_policy(shipped_copy)
    with torch.no_grad():
        u = policy.net(policy.net.mean[None]).numpy()
    assert u.shape == (1, 2) and np.isfinite(u).all() and np.abs(u).max() <= 24.0
    res = CliRunner().invoke(app, ["bench", "policy", "--policy", str(shipped_copy), "--calls", "100", "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["c_check"]["max_diff_V"] < 1e-4


@pytest.mark.parametrize(
    "damage, card_changes, needle",
    [
        (lambda b: b[: len(b) // 2], {}, "is not a safetensors file"),
        (lambda b: b"", {}, "is not a safetensors file"),
        (
            lambda b: b,
            {"architecture": {"inputs": 12, "hidden": [256, 128], "outputs": 2}},
            "the architecture needs float32 (128",
        ),
        (lambda b: b, {"architecture": {"inputs": 12, "hidden": [256], "outputs": 2}}, "unexpected encoder._layers.2"),
        (lambda b: b, {"architecture": {"inputs": 12, "hidden": [256, 256, 8], "outputs": 2}}, "missing encoder"),
        (lambda b: b, {"architecture": {"inputs": 12, "hidden": [10**9], "outputs": 2}}, "an integer in [1, 4096]"),
        (
            lambda b: b,
            {"architecture": {"inputs": 12, "hidden": [256, 256], "outputs": 2, "activation": "gelu"}},
            "activation 'gelu' is not one of relu, tanh",
        ),
        (
            lambda b: b,
            {"architecture": {"inputs": 12, "hidden": [256, 256], "outputs": 2, "code": "x"}},
            "the architecture needs inputs, hidden and outputs",
        ),
        (lambda b: b, {"architecture": None}, "no architecture"),
    ],
    ids=[
        "truncated",
        "empty",
        "narrower-layer",
        "fewer-layers",
        "more-layers",
        "huge-width",
        "unknown-activation",
        "unknown-key",
        "no-architecture",
    ],
)
def test_a_damaged_file_or_architecture_is_refused_with_the_entry_named(shipped_copy, damage, card_changes, needle):
    path = shipped_copy / WEIGHTS
    path.write_bytes(damage(path.read_bytes()))
    _reseal(shipped_copy, **card_changes)
    with pytest.raises(PolicyError, match="") as err:
        load_policy(shipped_copy)
    assert needle in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda t: t | {"head.bias": torch.tensor([float("nan"), 0.0])}, "head.bias holds a non-finite value"),
        (lambda t: t | {"head.bias": t["head.bias"].double()}, "head.bias is torch.float64"),
        (lambda t: t | {"payload": torch.zeros(1)}, "unexpected payload"),
    ],
    ids=["nan", "float64", "extra-tensor"],
)
def test_tensors_that_are_not_the_architectures_are_refused(shipped_copy, edit, needle):
    from safetensors.torch import load, save

    path = shipped_copy / WEIGHTS
    path.write_bytes(save(edit(load(path.read_bytes()))))
    _reseal(shipped_copy)
    with pytest.raises(PolicyError, match="") as err:
        load_policy(shipped_copy)
    assert needle in str(err.value), str(err.value)


def test_a_weights_file_other_than_the_cards_is_refused_before_it_is_parsed(shipped_copy, monkeypatch):
    import safetensors.torch

    shutil.copyfile(SHIPPED.parent / "grasp-iql" / WEIGHTS, shipped_copy / WEIGHTS)  # same shape, other weights
    monkeypatch.setattr(safetensors.torch, "load", lambda *a: (_ for _ in ()).throw(AssertionError("parsed")))
    with pytest.raises(PolicyError, match="is not the file its card describes .* refused before reading it"):
        load_policy(shipped_copy)


def test_a_folder_with_only_torchscript_is_refused_with_the_reason(shipped_copy):
    (shipped_copy / WEIGHTS).unlink()
    with pytest.raises(PolicyError, match="its policy.pt is TorchScript, a program the toolkit does not load"):
        load_policy(shipped_copy)


def test_a_residual_round_trips_through_its_weights_file(tmp_path):
    from grasp_twin.learning.residual import ResidualConfig, load_residual, residual_network, save_residual

    cfg = ResidualConfig()
    n = len(cfg.labels("proximal"))
    rng = np.random.default_rng(1)
    net = residual_network(rng.normal(size=n), rng.uniform(0.5, 2.0, size=n), hidden=(9, 6))
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.from_numpy(rng.normal(size=tuple(p.shape)).astype(np.float32)))
    folder = save_residual(tmp_path / "r", net, cfg, "proximal")
    loaded = load_residual(folder)
    card = json.loads((folder / "card.json").read_text())
    assert card["architecture"] == {"inputs": n, "hidden": [9, 6], "outputs": 2, "activation": "relu", "output": "unit"}
    x = torch.from_numpy(rng.normal(size=(32, n)).astype(np.float32))
    with torch.no_grad():
        assert torch.equal(loaded.net(x), net(x))
    (folder / WEIGHTS).unlink()
    from grasp_twin.learning.residual import ResidualError

    with pytest.raises(ResidualError, match="no policy.safetensors .* TorchScript, which the toolkit does not load"):
        load_residual(folder)


def test_an_action_box_needs_both_bounds():
    layers, head = [torch.nn.Linear(3, 4), torch.nn.ReLU()], torch.nn.Linear(4, 2)
    with pytest.raises(WeightsError, match="needs both low and high"):
        from_layers(layers, head, torch.zeros(3), torch.ones(3), low=-torch.ones(2))
    _, arch = from_layers(layers, head, torch.zeros(3), torch.ones(3), low=-torch.ones(2), high=torch.ones(2))
    assert arch.output == "box" and arch.hidden == (4,)
