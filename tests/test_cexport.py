"""The C export of the policy: equal to its weights in torch, standalone, listed in the card, refused when bad."""

import ctypes
import json
import shutil
import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("d3rlpy")
torch = pytest.importorskip("torch")

from grasp_twin.cli.main import app  # noqa: E402
from grasp_twin.learning.cexport import (  # noqa: E402
    C_NAME,
    H_NAME,
    TANH_C,
    TANH_MAX_ERROR,
    CExportError,
    actor_net,
    build_library,
    c_flags,
    c_sources,
    check_c,
    check_c_bounded,
    check_observations,
    exact_and_bound,
    export_c,
)
from grasp_twin.learning.policy import PAPER_POLICY, SHIPPED, load_policy  # noqa: E402
from grasp_twin.model.sim.toolchain import CC  # noqa: E402
from grasp_twin.model.task.history import input_labels  # noqa: E402

runner = CliRunner()
C_TYPICAL_V = 2e-3
"""Tolerance on |C − TorchScript| of a shipped ~70k-parameter policy [V] (reason at its use)."""
POLICIES = sorted(p for p in SHIPPED.parent.glob("*") if (p / "policy.safetensors").is_file())


def _refused(args, *needles):
    res = runner.invoke(app, args)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("Error: "), res.output
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A freshly built IQL actor, exported: widths 5 and 17 and the 2-volt head take every
    loop form of the generator (narrow rows with and without a remainder, wide columns)."""
    from grasp_twin.learning.export import export_policy
    from grasp_twin.learning.offline import IQLSettings, make_iql, quiet_d3rlpy

    quiet_d3rlpy()
    torch.manual_seed(0)
    obs = np.random.default_rng(0).normal(0.0, [1.0, 50.0, 0.1, 1e-3] * 3, (300, 12)).astype(np.float32)
    algo = make_iql(IQLSettings(hidden=(5, 17)), obs, 24.0)
    algo.create_impl((12,), 2)
    out = tmp_path_factory.mktemp("tiny")
    card = export_policy(algo, out, obs[:64], {"stage": "iql", "observation": "full"})
    return out, card, obs


def test_a_fresh_actor_exports_c_equal_to_torchscript_and_lists_it_in_the_card(tiny):
    out, card, obs = tiny
    assert card["files"]["c_source"] == C_NAME and card["files"]["c_header"] == H_NAME
    assert (out / C_NAME).is_file() and (out / H_NAME).is_file()
    assert json.loads((out / "card.json").read_text())["files"] == card["files"]
    net = load_policy(out).net
    # 12·5+5 + 5·17+17 + 17·2+2 weights and biases
    assert actor_net(net).parameters == card["parameters"] == 203
    c = build_library((out / C_NAME).read_text(), (out / H_NAME).read_text())  # the written files, not a copy
    x = np.concatenate([obs, check_observations(actor_net(net), 4096, seed=7)])
    assert check_c(c, net, x) < 1e-5  # float32 rounding of a 17-wide sum (≈ 1e-7 relative of 24 V)
    assert card["export_check"]["c_max_diff_V"] < 1e-5 and card["export_check"]["c_checked_observations"] == 64 + 4096


def test_the_rounding_bound_holds_both_runtimes_and_refuses_a_wrong_weight(tiny):
    """The tolerance is float32's forward-error bound, not a fixed number of volts: C and
    TorchScript each lie within it of the float64 policy; one weight off by 1e-4 relative
    (an error no rounding makes) lies outside it."""
    out, _, obs = tiny
    net = load_policy(out).net
    x = np.concatenate([obs, check_observations(actor_net(net), 4096, seed=7)])
    exact, bound = exact_and_bound(actor_net(net), x)
    with torch.no_grad():  # torch in float64 on the same float32 weights: the exact policy
        want = net.double()(torch.from_numpy(x.astype(np.float64))).numpy()
    net = load_policy(out).net
    assert np.abs(exact - want).max() < 1e-12 and (bound > 0).all()
    check = check_c_bounded(build_library((out / C_NAME).read_text(), (out / H_NAME).read_text()), net, x)
    assert check["c_err_over_bound"] <= 1.0 and check["torch_err_over_bound"] <= 1.0
    bad = actor_net(net)
    w = bad.layers[0].weight.copy()
    w[0, 1] *= 1 + 1e-4
    src, hdr = c_sources(
        type(bad)(
            bad.mean,
            bad.std,
            bad.low,
            bad.high,
            (type(bad.layers[0])("linear", w, bad.layers[0].bias),) + bad.layers[1:],
        )
    )
    assert check_c_bounded(build_library(src, hdr), net, x)["c_err_over_bound"] > 1.0


def test_the_exported_c_runs_alone_with_libm_only(tiny, tmp_path):
    """policy.c and policy.h, a main and gcc: no Python, no runtime; same volts as TorchScript."""
    out, _, obs = tiny
    x = obs[:3]
    rows = ",\n".join("{" + ", ".join(f"{v!r}f" for v in map(float, r)) + "}" for r in x)
    (tmp_path / "main.c").write_text(f"""#include <stdio.h>
#include "policy.h"
static const float OBS[3][GRASP_POLICY_OBSERVATIONS] = {{{rows}}};
int main(void) {{
    double v[GRASP_POLICY_ACTIONS];
    for (int k = 0; k < 3; ++k) {{ grasp_policy(OBS[k], v); printf("%.17g %.17g\\n", v[0], v[1]); }}
    return 0;
}}
""")
    exe = tmp_path / "policy_main"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-O2",
            "-Wall",
            "-Wextra",
            "-pedantic",
            "-Werror",
            f"-I{out}",
            str(tmp_path / "main.c"),
            str(out / C_NAME),
            "-o",
            str(exe),
            "-lm",
        ],
        check=True,
    )
    got = np.loadtxt(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines())
    want = load_policy(out).net(torch.from_numpy(x)).detach().numpy()
    assert np.abs(got - want).max() < 1e-5


@pytest.mark.parametrize("folder", POLICIES, ids=[p.name for p in POLICIES])
def test_each_shipped_policy_exports_to_c_equal_to_torchscript(folder, tmp_path):
    # the C of a shipped policy is generated, not committed (1 MB of source): export-c on a copy writes it,
    # lists it in the card, and it computes what the committed weights compute
    card = json.loads((folder / "card.json").read_text())
    assert "c_source" not in card["files"] and "export-c" in card["c_export"]
    pol = tmp_path / folder.name
    shutil.copytree(folder, pol)
    new = export_c(pol)
    assert new["files"]["c_source"] == C_NAME and new["files"]["c_header"] == H_NAME
    net = load_policy(pol).net
    labels = input_labels(card.get("observation", "full"), card.get("history", 0))  # a window's entries, if any
    src, hdr = c_sources(actor_net(net), labels, card.get("stage", ""))
    assert (pol / C_NAME).read_text() == src and (pol / H_NAME).read_text() == hdr
    check = check_c_bounded(build_library(src, hdr), net, check_observations(actor_net(net), 8192, seed=3))
    assert check["c_err_over_bound"] <= 1.0 and new["export_check"]["c_err_over_bound"] <= 1.0
    # The card's figure was measured on the machine that exported it, this one here: C and
    # TorchScript each round differently per CPU (vector width, FMA), so neither is compared
    # for equality. Each must lie within float32's worst-case bound, and both within the
    # typical error of a float32 evaluation: ~√n·u relative per layer over three 256-wide
    # layers is ~1e-5 of the 24 V range (2e-4 V), and the tolerance gives a factor 10 for
    # other summation orders. A wrong weight or activation errs by volts.
    assert card["export_check"]["c_err_over_bound"] <= 1.0
    assert card["export_check"]["c_max_diff_V"] < C_TYPICAL_V and new["export_check"]["c_max_diff_V"] < C_TYPICAL_V


def test_bench_policy_json_has_every_runtime_and_the_mlps_size():
    res = runner.invoke(app, ["bench", "policy", "--policy", str(PAPER_POLICY), "--calls", "100", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert set(out["runtimes"]) == {"torchscript", "onnxruntime", "c_ctypes", "c_inside"}
    assert all(set(r) == {"p50_us", "p99_us"} and 0 < r["p50_us"] <= r["p99_us"] for r in out["runtimes"].values())
    assert set(out["ratio_vs_torchscript"]) == {"onnxruntime", "c_ctypes", "c_inside"}
    assert out["baseline"] == "torchscript"
    # (256, 256) on 12 inputs and 2 outputs: 2·(12·256 + 256·256 + 256·2) = 138240 FLOP, the "~140 kFLOP"
    assert out["parameters"] == 69634 and out["flops"]["linear"] == 138240
    # the shipped folder carries no C (generated on demand): the bench generates it from the weights
    assert out["c_check"]["source"] == "generated from the weights" and out["c_check"]["max_diff_V"] < 1e-4


def test_bad_policy_files_are_refused_with_their_path(tmp_path):
    _refused(["export-c", "--policy", str(tmp_path / "nowhere")], "--policy", f"no policy at {tmp_path}")
    _refused(["bench", "policy", "--policy", str(tmp_path / "nowhere")], "--policy", "no policy at")
    pol = tmp_path / "p"
    shutil.copytree(PAPER_POLICY, pol)
    export_c(pol)  # the card now lists the C export, which the bench then compiles and checks
    good = (pol / C_NAME).read_text()
    # the folder's own C is compiled only if it is what the weights generate: not C at all, valid C
    # of another policy (one bias changed), or a constructor appended, never reach gcc
    i = good.index("static const float B3[2] = {\n    ") + len("static const float B3[2] = {\n    ")
    for bad in (
        "this is not C\n",
        good[:i] + "1.0f + " + good[i:],
        good + "\n__attribute__((constructor)) static void pwn(void) { }\n",
    ):
        (pol / C_NAME).write_text(bad)
        _refused(
            ["bench", "policy", "--policy", str(pol), "--calls", "100"],
            f"{C_NAME} in {pol} is not the C that its weights generate",
            "refused before compiling",
        )
    (pol / C_NAME).write_text(good)
    (pol / C_NAME).unlink()
    _refused(
        ["bench", "policy", "--policy", str(pol), "--calls", "100"], "the card lists the C export", f"no {pol / C_NAME}"
    )
    weights = pol / "policy.safetensors"
    weights.write_bytes(b"\x00garbage")
    _refused(["export-c", "--policy", str(pol)], f"{weights} is not the file", "refused before reading it")
    card = json.loads((pol / "card.json").read_text())
    (pol / "card.json").write_text(json.dumps(card | {"digests": {"policy.safetensors": card["digests"]["policy.pt"]}}))
    _refused(["export-c", "--policy", str(pol)], f"{weights} is not the file")
    (pol / "card.json").write_text(json.dumps({k: v for k, v in card.items() if k != "digests"}))
    _refused(["export-c", "--policy", str(pol)], "records no SHA-256 of policy.safetensors")


def test_a_layer_the_generator_does_not_know_is_refused_by_name():
    from torch import nn

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = nn.Module()
            self.encoder._layers = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.ReLU())
            self.head = nn.Linear(4, 2)
            for name, v in (("mean", 0.0), ("std", 1.0), ("low", -1.0), ("high", 1.0)):
                self.register_buffer(name, torch.full((3 if name in ("mean", "std") else 2,), v))

    with pytest.raises(CExportError, match="layer '1' is a LayerNorm"):
        actor_net(Actor())
    ok = Actor()
    ok.encoder._layers = nn.Sequential(nn.Linear(3, 4), nn.ReLU())
    ok.skip = nn.Linear(3, 2)
    with pytest.raises(CExportError, match="the skip path is a Linear layer with a bias"):
        actor_net(ok)
    ok.skip = nn.Linear(4, 2, bias=False)
    with pytest.raises(CExportError, match=r"the skip weight is \(2, 4\), the actor's needs \(2, 3\)"):
        actor_net(ok)
    ok.skip, ok.output = None, "unit"
    with pytest.raises(CExportError, match="the actor's output is 'unit'"):
        actor_net(ok)


def test_a_damaged_cached_library_is_rebuilt_not_loaded(tiny, tmp_path, monkeypatch):
    from grasp_twin.learning.cexport import library_path

    out, _, obs = tiny
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path))
    texts = (out / C_NAME).read_text(), (out / H_NAME).read_text()
    key, lib = library_path(*texts)
    lib.parent.mkdir(parents=True)
    # holds the key, so only loading it can tell (written before this process maps the path)
    lib.write_bytes(b"not a library " + key.encode())
    c = build_library(*texts)
    net = load_policy(out).net
    assert c.path == lib and check_c(c, net, obs) < 1e-5 and lib.read_bytes().startswith(b"\x7fELF")


def test_an_edited_cached_library_with_its_manifest_is_rebuilt_before_ctypes_maps_it(tiny, tmp_path, monkeypatch):
    # the digest is checked before CDLL (a library's constructors run when it is mapped)
    from grasp_twin.learning.cexport import library_path

    out, _, obs = tiny
    texts = (out / C_NAME).read_text(), (out / H_NAME).read_text()
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "a"))
    built = build_library(*texts).path
    shutil.copytree(built.parent, tmp_path / "b" / built.parent.name)
    monkeypatch.setenv("GRASP_CACHE_DIR", str(tmp_path / "b"))
    from grasp_twin.model.sim.toolchain import verified

    key, lib = library_path(*texts)
    data = lib.read_bytes()
    lib.write_bytes(data[: len(data) // 2])  # its manifest still names the key
    with pytest.warns(RuntimeWarning, match="is not the file its build wrote"):
        c = build_library(*texts)
    assert c.path == lib and len(lib.read_bytes()) > len(data) // 2 and verified(lib, key)  # built anew
    assert check_c(c, load_policy(out).net, obs) < 1e-5


def _skip_clip_net(arch, seed: int = 0):
    """A random network of ``arch`` whose bounds ±V (the 60th percentile of |p| at the check
    observations) put its outputs there both inside [−V, V] and beyond it: the C's line and its
    clamp are both compared."""
    from grasp_twin.learning.weights import network

    net = network(arch)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.state_dict().values():
            p.copy_(torch.randn(p.shape, generator=g) / max(1, p.shape[-1]) ** 0.5)
        net.mean.copy_(torch.randn(arch.inputs, generator=g) * 10.0)
        net.std.copy_(torch.rand(arch.inputs, generator=g) * 5.0 + 0.1)
        net.low.fill_(-1e30), net.high.fill_(1e30)
        if arch.output == "box":
            net.low.fill_(-24.0), net.high.fill_(24.0)
            return net
        pre = net(torch.from_numpy(check_observations(actor_net(net), 4096, seed=7)))
        volts = float(torch.quantile(pre.abs().flatten(), 0.6))
        net.low.fill_(-volts), net.high.fill_(volts)
    return net


CLIP_CASES = [
    ("tanh", "clip", True, 12),
    ("relu", "clip", True, 20),  # 20 inputs: the skip's rows take the 16-lane loop and its remainder
    ("tanh", "clip", False, 12),
    ("relu", "clip", False, 12),
    ("relu", "box", True, 12),
    ("tanh", "box", False, 12),  # hidden tanh approximated, the box's tanh still libm's
]


@pytest.mark.parametrize(
    "activation, output, skip, inputs",
    CLIP_CASES,
    ids=[f"{a}-{o}{'-skip' if s else ''}-{n}" for a, o, s, n in CLIP_CASES],
)
def test_c_equals_torch_for_the_clip_output_and_the_skip_path(activation, output, skip, inputs):
    from grasp_twin.learning.weights import Architecture

    arch = Architecture(inputs, (5, 17), 2, activation, output, skip)
    net = _skip_clip_net(arch)
    cnet = actor_net(net)
    assert cnet.output == output and (cnet.skip is not None) == skip
    n_skip = 2 * inputs if skip else 0
    assert (
        cnet.parameters == sum(int(p.numel()) for p in net.parameters()) == inputs * 5 + 5 + 5 * 17 + 17 + 36 + n_skip
    )
    assert cnet.flops()["linear"] == 2 * (inputs * 5 + 5 * 17 + 17 * 2 + n_skip)
    x = check_observations(cnet, 4096, seed=7)
    with torch.no_grad():
        ts = net(torch.from_numpy(x)).numpy()
        want = net.double()(torch.from_numpy(x.astype(np.float64))).numpy()
    net.float()
    if output == "clip":  # both the line and the clamp are exercised
        v = float(net.high[0])
        assert (np.abs(ts) < v).mean() > 0.2 and (np.abs(ts) == v).mean() > 0.2
    exact, bound = exact_and_bound(cnet, x)
    assert np.abs(exact - want).max() < 1e-12 and (bound > 0).all()
    src, hdr = c_sources(cnet)
    assert ("zs[" in src) == skip and ("tanhf(z3" in src) == (output == "box")
    assert ("grasp_tanh(z" in src) == (activation == "tanh") and "tanhf(z1" not in src and "tanhf(z2" not in src
    lib = build_library(src, hdr)
    check = check_c_bounded(lib, net, x)
    assert check["c_err_over_bound"] <= 1.0 and check["torch_err_over_bound"] <= 1.0
    assert check["c_max_diff_V"] < 1e-5 * float(net.high[0] - net.low[0])  # float32 rounding, ~1e-6 of the range
    # a skip weight off by 1e-4 relative (an error no rounding makes) lies outside the bound
    if skip:
        w = cnet.skip.copy()
        w[np.unravel_index(np.abs(w).argmax(), w.shape)] *= 1 + 1e-4
        bad = type(cnet)(cnet.mean, cnet.std, cnet.low, cnet.high, cnet.layers, w, cnet.output)
        assert check_c_bounded(build_library(*c_sources(bad)), net, x)["c_err_over_bound"] > 1.0


@pytest.mark.parametrize("portable_build", [False, True], ids=["native", "portable"])
def test_the_tanh_approximation_is_within_its_stated_error(portable_build, tmp_path):
    """The C's hidden-layer tanh, compiled as a policy is, against numpy's tanh (float64) over
    a dense grid of [−10, 10] (steps of 5e-6, the clamp at ±7.9 and beyond it included) and
    the smallest floats: within TANH_MAX_ERROR, the constant the rounding bound adds per entry;
    odd, and NaN and ±inf as tanh has them."""
    (tmp_path / "t.c").write_text(
        TANH_C + "void probe(const float *x, float *y, long n)\n"
        "{\n    for (long k = 0; k < n; ++k) y[k] = grasp_tanh(x[k]);\n}\n"
    )
    lib_path = tmp_path / "t.so"
    proc = subprocess.run(
        [CC, *c_flags(portable_build), str(tmp_path / "t.c"), "-o", str(lib_path)], capture_output=True
    )
    assert proc.returncode == 0, proc.stderr
    lib = ctypes.CDLL(str(lib_path))
    lib.probe.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long]
    half = np.linspace(0.0, 10.0, 2_000_001, dtype=np.float32)
    tiny = np.arange(1, 4096, dtype=np.float32) * np.float32(1e-45)  # subnormals upward
    pos = np.concatenate([half, tiny, np.float32(1e-30) * np.arange(1, 100, dtype=np.float32)])
    x = np.concatenate([pos, -pos, np.array([np.inf, -np.inf, np.nan], np.float32)])
    y = np.empty_like(x)
    lib.probe(x.ctypes.data, y.ctypes.data, len(x))
    err = np.abs(y[:-3].astype(np.float64) - np.tanh(x[:-3].astype(np.float64)))
    assert err.max() <= TANH_MAX_ERROR
    assert np.array_equal(y[len(pos) : 2 * len(pos)], -y[: len(pos)])  # odd, exactly
    assert abs(y[-3] - 1.0) <= TANH_MAX_ERROR and abs(y[-2] + 1.0) <= TANH_MAX_ERROR and np.isnan(y[-1])


def test_the_clip_propagates_nan_as_torch_does():
    from grasp_twin.learning.weights import Architecture

    net = _skip_clip_net(Architecture(12, (5,), 2, "relu", "clip", True))
    x = check_observations(actor_net(net), 4, seed=1)
    x[1, 3] = np.nan
    lib = build_library(*c_sources(actor_net(net)))
    with torch.no_grad():
        ts = net(torch.from_numpy(x)).numpy()
    c = lib.batch(x)
    assert np.isnan(ts[1]).all() and np.isnan(c[1]).all() and np.isfinite(c[[0, 2, 3]]).all()


def test_torchscript_and_onnx_of_a_skip_clip_network_equal_torch():
    from grasp_twin.learning.bench import in_memory_exports
    from grasp_twin.learning.weights import Architecture

    net = _skip_clip_net(Architecture(12, (5, 17), 2, "tanh", "clip", True))
    x = check_observations(actor_net(net), 1024, seed=4)
    ts, sess = in_memory_exports(net, 12)
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
        got_ts = ts(torch.from_numpy(x)).numpy()
    got_onnx = sess.run(None, {"observation": x})[0]
    v = float(net.high[0])
    assert (np.abs(want) == v).any() and (np.abs(want) < v).any()
    assert np.abs(got_ts - want).max() < 1e-5 and np.abs(got_onnx - want).max() < 1e-5
    assert np.array_equal(np.abs(got_onnx) == v, np.abs(want) == v)  # the same entries clamped


def _clip_policy(folder):
    """The shipped policy's copy made a skip + clip policy (head scaled by the half-range, so near rest
    24·p ≈ the box's 24·tanh(p); a small linear skip path), its card resealed."""
    import hashlib

    from safetensors.torch import load, save

    path = folder / "policy.safetensors"
    t = load(path.read_bytes())
    half = (t["high"] - t["low"]) / 2.0
    t["head.weight"], t["head.bias"] = t["head.weight"] * half[:, None], t["head.bias"] * half
    t["skip.weight"] = (torch.rand(2, t["mean"].shape[0], generator=torch.Generator().manual_seed(11)) - 0.5) * 0.2
    path.write_bytes(save(t))
    card = json.loads((folder / "card.json").read_text())
    card["architecture"] |= {"output": "clip", "skip": True}
    card["parameters"] += 2 * int(t["mean"].shape[0])
    card["digests"]["policy.safetensors"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (folder / "card.json").write_text(json.dumps(card))
    return folder


def test_a_skip_clip_policy_benches_exports_c_and_is_analysed(tmp_path):
    # the whole command line on a clip policy: bench (TorchScript, ONNX, C from the weights, checked),
    # export-c (the rounding bound) and analyze (autodiff of the float64 copy at each rest)
    pol = _clip_policy(shutil.copytree(PAPER_POLICY, tmp_path / "pol"))
    res = runner.invoke(app, ["bench", "policy", "--policy", str(pol), "--calls", "100", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["parameters"] == 69634 + 24 and out["flops"]["linear"] == 138240 + 48
    # within float32's rounding bound of the exact policy (the portable build rounds otherwise than
    # this machine's, and a clip output passes the head's rounding through: ~1e-4 V at 24 V)
    assert out["c_check"]["err_over_bound"] <= 1.0
    card = export_c(pol)
    assert card["export_check"]["c_err_over_bound"] <= 1.0 and card["export_check"]["torch_err_over_bound"] <= 1.0
    res = runner.invoke(app, ["analyze", f"policy:{pol}", "--points", "2", "--json"])
    assert res.exit_code == 0, res.output
    rows = next(iter(json.loads(res.stdout)["controllers"].values()))
    assert len(rows) == 2 and all(r["spectral_radius"] is None or np.isfinite(r["spectral_radius"]) for r in rows)
