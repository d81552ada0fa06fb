"""Policies as data: the weights file and the card's architecture, checked; nothing in a folder runs."""

import hashlib
import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from grasp_twin.learning.policy import PAPER_POLICY, PolicyError, load_policy  # noqa: E402
from grasp_twin.learning.weights import (  # noqa: E402
    WEIGHTS,
    Architecture,
    WeightsError,
    from_layers,
    from_module,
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
        if arch.bounded:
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
    shutil.copytree(PAPER_POLICY, folder)
    return folder


@pytest.mark.parametrize(
    "arch",
    [
        Architecture(12, (256, 256), 2),
        Architecture(5, (7,), 1, "tanh", "unit"),
        Architecture(3, (), 2),
        Architecture(12, (16, 8), 2, "tanh", "clip", skip=True),
        Architecture(4, (6,), 2, "relu", "clip"),
        Architecture(5, (7,), 3, "relu", "unit", skip=True),
    ],
    ids=["paper", "tanh-unit", "linear", "skip-clip", "clip", "skip-unit"],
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

    shutil.copyfile(PAPER_POLICY.parent / "grasp-iql" / WEIGHTS, shipped_copy / WEIGHTS)  # same shape, other weights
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


def _old_forward(net, obs):
    """The network's forward pass as it was before the skip path and the clip output (box and unit)."""
    z = torch.tanh(net.head(net.encoder((obs - net.mean) / net.std)))
    if hasattr(net, "low"):
        return net.low + (z + 1.0) * 0.5 * (net.high - net.low)
    return z


# the shipped policies from before the skip path and the clip output (the distilled one has both)
SHIPPED_ALL = sorted(
    p
    for p in PAPER_POLICY.parent.glob("*")
    if (p / WEIGHTS).is_file() and "skip" not in json.loads((p / "card.json").read_text())["architecture"]
)


@pytest.mark.parametrize("folder", SHIPPED_ALL, ids=[p.name for p in SHIPPED_ALL])
def test_a_shipped_card_without_the_new_keys_is_the_network_it_was_bit_for_bit(folder):
    # its card reads back to the same entry (no skip written), and its volts are the old formula's to the bit
    card = json.loads((folder / "card.json").read_text())
    assert "skip" not in card["architecture"] and card["architecture"].get("output", "box") == "box"
    arch = Architecture.from_record(card["architecture"], "card")
    assert not arch.skip and arch.output == "box" and arch.record() == card["architecture"]
    policy = load_policy(folder)
    assert policy.net.skip is None and not any(k.startswith("skip") for k in policy.net.state_dict())
    x = torch.from_numpy(
        np.random.default_rng(5).normal(policy.net.mean, 3.0 * policy.net.std, (512, policy.observations))
    ).float()
    with torch.no_grad():
        assert torch.equal(policy.net(x), _old_forward(policy.net, x))
    # and a freshly built box or unit network of the same architecture computes as before too
    for a in (arch, Architecture(5, (7,), 1, "tanh", "unit")):
        net = _random(a, seed=3)
        y = torch.randn(64, a.inputs)
        with torch.no_grad():
            assert torch.equal(net(y), _old_forward(net, y))


def test_skip_and_clip_compute_the_documented_equations():
    arch = Architecture(6, (5,), 2, "tanh", "clip", skip=True)
    net = _random(arch, seed=2)
    with torch.no_grad():
        net.low.fill_(-2.0), net.high.fill_(2.0)
        x = torch.randn(256, 6) * 3.0
        z0 = (x - net.mean) / net.std
        pre = net.head(net.encoder(z0)) + z0 @ net.skip.weight.T
        assert net.skip.bias is None and tuple(net.skip.weight.shape) == (2, 6)
        got = net(x)
        assert torch.equal(got, torch.clamp(pre, -2.0, 2.0))
        assert (got.abs() < 2.0).any() and (got.abs() == 2.0).any(), "the check covers both the line and the clip"
    back, again = from_module(net)
    assert again == arch
    with torch.no_grad():
        assert torch.equal(back(x), got)


@pytest.mark.parametrize(
    "record, needle",
    [
        ({"skip": 1}, "skip must be true or false, got 1"),
        ({"skip": "true"}, "skip must be true or false, got 'true'"),
        ({"output": "clamp"}, "output 'clamp' is not one of box, unit, clip"),
    ],
    ids=["skip-int", "skip-string", "unknown-output"],
)
def test_the_new_architecture_keys_are_checked(record, needle):
    with pytest.raises(WeightsError, match="") as err:
        Architecture.from_record({"inputs": 12, "hidden": [4], "outputs": 2} | record, "card.json")
    assert str(err.value).startswith("card.json: ") and needle in str(err.value), str(err.value)


@pytest.mark.parametrize(
    "edit, arch_changes, needle",
    [
        (lambda t: t, {"skip": True}, "missing skip.weight"),
        (
            lambda t: t | {"skip.weight": torch.zeros(2, 11)},
            {"skip": True},
            "skip.weight is torch.float32 (2, 11), the architecture needs float32 (2, 12)",
        ),
        (lambda t: t | {"skip.weight": torch.zeros(2, 12)}, {}, "unexpected skip.weight"),
        (lambda t: {k: v for k, v in t.items() if k != "low"}, {"output": "clip"}, "missing low"),
    ],
    ids=["skip-without-tensor", "skip-wrong-shape", "tensor-without-skip", "clip-without-low"],
)
def test_a_skip_or_clip_card_whose_tensors_do_not_match_is_refused_naming_the_entry(
    shipped_copy, edit, arch_changes, needle
):
    from safetensors.torch import load, save

    path = shipped_copy / WEIGHTS
    path.write_bytes(save(edit(load(path.read_bytes()))))
    card = json.loads((shipped_copy / "card.json").read_text())
    _reseal(shipped_copy, architecture=card["architecture"] | arch_changes)
    with pytest.raises(PolicyError, match="") as err:
        load_policy(shipped_copy)
    assert needle in str(err.value), str(err.value)


def test_from_layers_refuses_a_skip_with_a_bias_and_a_clip_without_bounds():
    layers, head = [torch.nn.Linear(3, 4), torch.nn.ReLU()], torch.nn.Linear(4, 2)
    with pytest.raises(WeightsError, match="the skip path is a Linear with a bias"):
        from_layers(layers, head, torch.zeros(3), torch.ones(3), -torch.ones(2), torch.ones(2), torch.nn.Linear(3, 2))
    with pytest.raises(WeightsError, match="the clip output clamps to low and high"):
        from_layers(layers, head, torch.zeros(3), torch.ones(3), clip=True)


def clip_policy_folder(folder):
    """Turn a copy of the shipped policy into a skip + clip policy that acts much as it did near rest:
    the head scaled by the half-range (24·p ≈ 24·tanh(p) for small p) and a small linear skip path."""
    from safetensors.torch import load, save

    path = folder / WEIGHTS
    t = load(path.read_bytes())
    half = (t["high"] - t["low"]) / 2.0
    t["head.weight"] = t["head.weight"] * half[:, None]
    t["head.bias"] = t["head.bias"] * half
    g = torch.Generator().manual_seed(11)
    t["skip.weight"] = (torch.rand(2, t["mean"].shape[0], generator=g) - 0.5) * 0.2
    path.write_bytes(save(t))
    card = json.loads((folder / "card.json").read_text())
    _reseal(
        folder,
        architecture=card["architecture"] | {"output": "clip", "skip": True},
        parameters=card["parameters"] + 2 * int(t["mean"].shape[0]),
    )
    return folder


def test_a_skip_clip_policy_loads_acts_and_is_linearised_by_autodiff(shipped_copy):
    from grasp_twin.learning.policy import float64_copy, network_jacobian

    folder = clip_policy_folder(shipped_copy)
    policy = load_policy(folder)  # std > 0 and high > low checked on the clip's bounds as on the box's
    net = policy.net
    assert net.output == "clip" and net.skip is not None
    assert policy.parameters == json.loads((folder / "card.json").read_text())["parameters"]
    o = net.mean.double().numpy()
    with torch.no_grad():
        u = net(net.mean[None]).double().numpy()[0]
    assert (np.abs(u) < 24.0).all()  # inside the clip at the scaler's mean: the slope is the network's
    J = network_jacobian(float64_copy(net), o)
    # by hand: inside the clip ∂u/∂o = (W_h ∂z/∂z₀ + W_s) / std; finite differences of the float64 copy agree
    net64, h = float64_copy(net), 1e-6
    fd = (
        np.column_stack(
            [
                (net64(torch.from_numpy(o + h * e)[None]) - net64(torch.from_numpy(o - h * e)[None]))[0]
                .detach()
                .numpy()
                / (2 * h)
                for e in np.eye(len(o)) * net.std.double().numpy()
            ]
        )
        / net.std.double().numpy()
    )
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-8)
    # the skip path's share of the slope is W_s / std exactly: removing it removes that much
    no_skip = float64_copy(net)
    no_skip.skip = None
    np.testing.assert_allclose(
        J - network_jacobian(no_skip, o), net.skip.weight.double().numpy() / net.std.double().numpy(), atol=1e-12
    )
