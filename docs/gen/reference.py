"""The reference pages written from the code: the CLI, the environment, the parameters.

``python docs/gen/reference.py docs`` (``make docs-reference``) writes them under
``docs/reference/``. They are committed, so they read on GitHub too, and a test holds each
committed page equal to what this script writes from the code now: a command, an option,
an observation entry or a parameter cannot be documented other than the code has it.
Each page is built by a function that returns its Markdown (the tests call them).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import sys
import textwrap
from pathlib import Path

import typer

GENERATED = (
    "*Generated from the code by `make docs-reference` (`docs/gen/reference.py`); do not edit: "
    "a test fails when this page and the code disagree.*\n"
)


def _cell(text: object) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (read from its source: Python keeps none)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for a, b in itertools.pairwise(body):
        if (
            isinstance(a, ast.AnnAssign)
            and isinstance(a.target, ast.Name)
            and isinstance(b, ast.Expr)
            and isinstance(b.value, ast.Constant)
            and isinstance(b.value.value, str)
        ):
            docs[a.target.id] = inspect.cleandoc(b.value.value)
    return docs


def _rst_to_md(text: str) -> str:
    """The docstrings' reStructuredText inline code (``x``) and roles as Markdown code."""
    import re

    text = re.sub(r":(?:func|class|mod|data|meth|attr):`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


# --- the command line ---------------------------------------------------------------------------
# Typer carries its own copy of click, so commands and parameters are read through their
# help records (what `--help` prints), not through click's classes.
def _params_table(cmd, ctx) -> list[str]:
    rows = []
    for p in cmd.params:
        if getattr(p, "hidden", False):
            continue
        if p.param_type_name == "argument":
            rows.append(f"| `{p.name.upper()}` (argument) | {'required' if p.required else 'optional'} |")
            continue
        record = p.get_help_record(ctx)
        if record is None:
            continue
        names, text = record
        rows.append(f"| `{_cell(names)}` | {_cell(text)} |")
    if not rows:
        return []
    return ["| option | meaning |", "|---|---|", *rows, ""]


def _command(cmd, path: str, depth: int) -> list[str]:
    lines = [f"{'#' * min(depth, 6)} `{path}`", ""]
    if cmd.help:
        lines += [_cell(inspect.cleandoc(cmd.help).split("\n\n")[0]), ""]
        rest = inspect.cleandoc(cmd.help).split("\n\n")[1:]
        lines += [*(" ".join(par.split()) + "\n" for par in rest)]
    ctx = cmd.context_class(cmd, info_name=path)
    lines += ["```text", cmd.get_usage(ctx), "```", ""]
    lines += _params_table(cmd, ctx)
    if hasattr(cmd, "commands"):
        for name in sorted(cmd.commands):
            sub = cmd.commands[name]
            if not sub.hidden:
                lines += _command(sub, f"{path} {name}", depth + 1)
    return lines


def cli_reference() -> str:
    from grasp_twin.cli.app import app

    group = typer.main.get_command(app)
    lines = [
        "# Command line",
        "",
        GENERATED,
        _cell(group.help),
        "",
        "Every command refuses a bad value in one line (`Error: …`, exit status 2) naming the option, "
        "its unit and the value given.",
        "",
        "| command | what it does |",
        "|---|---|",
    ]
    for name in sorted(group.commands):
        sub = group.commands[name]
        lines.append(f"| [`grasp {name}`](#grasp-{name}) | {_cell((sub.help or '').split(chr(10) * 2)[0])} |")
    lines.append("")
    for name in sorted(group.commands):
        lines += _command(group.commands[name], f"grasp {name}", 2)
    return "\n".join(lines) + "\n"


# --- the environment ----------------------------------------------------------------------------
def _settings_table(cls: type) -> list[str]:
    docs = field_docs(cls)
    rows = ["| setting | default | unit | meaning |", "|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else "(required)"
        # a field without a setting() unit names its unit at the end of its docstring, "[…]"
        tail = docs.get(f.name, "").rstrip(" .")
        unit = f.metadata.get("unit") or (tail[tail.rindex("[") + 1 : -1] if tail.endswith("]") else "")
        rows.append(f"| `{f.name}` | `{_cell(default)}` | {_cell(unit)} | {_cell(_rst_to_md(docs.get(f.name, '')))} |")
    return rows + [""]


def environment_reference() -> str:
    import gymnasium as gym
    import numpy as np

    from grasp_twin.model.names import MEASUREMENTS, STATES
    from grasp_twin.model.realism.sensors import SensorSpec
    from grasp_twin.model.task import env as envmod

    meaning = {s.name: s.description for s in STATES} | {s.name: s.description for s in MEASUREMENTS}
    meaning |= {
        "force_err": "F_g − F_ref, grasp-force error",
        "theta_ref": "θ_ref(t), jaw reference",
        "angle_err": "θ_g − θ_ref, tracking error",
        "theta_ref_rate": "dθ_ref/dt, reference rate",
    }
    meaning |= {name: f"{channel} − its steady motion along θ_ref" for name, channel in envmod.DEVIATIONS.items()}
    meaning["theta_ref_accel"] = "d²θ_ref/dt², reference acceleration"
    meaning["theta_ref_dir"] = "s = clip(dθ_ref/dt / w, −1, 1), the feedforward's friction direction"
    lines = ["# The environment", "", GENERATED]
    lines += ["| id | entry point | settings | max episode steps |", "|---|---|---|---|"]
    for env_id in envmod.ENV_VERSIONS:
        spec = gym.spec(env_id)
        limit = spec.max_episode_steps or "the env's own `max_steps`"
        lines.append(f"| `{env_id}` | `{spec.entry_point}` | `{spec.kwargs}` | {limit} |")
    lines.append("")
    lines += ["## Spaces, read off an instance", ""]
    for variant in ("full", "proximal", "tracking"):
        sensors = SensorSpec(channels="proximal") if variant == "proximal" else SensorSpec()
        env = envmod.GraspForceEnv(observation=variant, sensors=sensors)
        obs, act = env.observation_space, env.action_space
        lines += [
            f"### Observation `{variant}`: `Box({obs.shape}, {obs.dtype})`",
            "",
            "| index | name | meaning | unit | bound ± |",
            "|---|---|---|---|---|",
        ]
        for i, (name, unit) in enumerate(envmod.observation_labels(variant)):
            lines.append(f"| {i} | `{name}` | {_cell(meaning.get(name, ''))} | {unit} | {float(obs.high[i]):.4g} |")
        lines.append("")
        env.close()
    lines += [
        f"### Action: `Box({act.shape}, {act.dtype})`",
        "",
        "| index | name | meaning | unit | low | high |",
        "|---|---|---|---|---|---|",
    ]
    from grasp_twin.model.names import INPUTS

    for i, s in enumerate(INPUTS):
        lines.append(
            f"| {i} | `{s.name}` | {_cell(s.description)} | {s.unit} | {float(act.low[i]):g} | {float(act.high[i]):g} |"
        )
    cfg = envmod.EnvConfig()
    lines += [
        "",
        "## Settings (`EnvConfig`)",
        "",
        f"Derived at the defaults: c_max = {cfg.max_step_cost:.4g} per control step, "
        f"terminal penalty P = {cfg.penalty:.6g}, agent step {cfg.agent_step * 1e3:g} ms.",
        "",
    ]
    lines += _settings_table(envmod.EnvConfig)
    lines += [
        "## The environment's own documentation",
        "",
        "The module docstring of `grasp_twin.model.task.env`, as the code carries it:",
        "",
    ]
    doc = _rst_to_md(inspect.cleandoc(envmod.__doc__ or ""))
    lines += [ln.replace("## ", "### ", 1) if ln.startswith("## ") else ln for ln in doc.splitlines()[1:]]
    del np
    return "\n".join(lines) + "\n"


# --- the parameters -----------------------------------------------------------------------------
def parameters_reference() -> str:
    from grasp_twin.model.params import GraspParams
    from grasp_twin.model.realism.presets import PRESETS

    docs = field_docs(GraspParams)
    p = GraspParams()
    lines = [
        "# Parameters",
        "",
        GENERATED,
        "One frozen record, `grasp_twin.model.params.GraspParams`, SI units; `grasp params` prints it, "
        "`--params FILE.toml` reads a flat TOML table `name = value` (missing keys keep their default). "
        "The confidence in brackets is the source's: high (a datasheet or the dVRK's configuration), "
        "med, or low (an engineering estimate, `est.`).",
        "",
        "| name | default | unit | meaning | source |",
        "|---|---|---|---|---|",
    ]
    for f in dataclasses.fields(GraspParams):
        lines.append(
            f"| `{f.name}` | {getattr(p, f.name):.6g} | {f.metadata['unit']} | "
            f"{_cell(_rst_to_md(docs.get(f.name, '')))} | {_cell(f.metadata['source'])} |"
        )
    lines += ["", "## Derived at the defaults", "", "| quantity | value | unit |", "|---|---|---|"]
    for name in ("k_t", "A_w", "k_w", "m_w", "J_m", "J_G", "mu_phi"):
        lines.append(f"| `{name}` | {getattr(p, name):.6g} | {GraspParams.unit(name)} |")
    lines += ["", "## Presets", "", "`--plant NAME` picks one (`grasp_twin.model.realism.presets`):", ""]
    for name in sorted(PRESETS):
        lines.append(f"- `{name}`: {PRESETS[name].description}")
    return "\n".join(lines) + "\n"


PAGES = {
    "reference/cli.md": cli_reference,
    "reference/environment.md": environment_reference,
    "reference/parameters.md": parameters_reference,
}


def write(out: Path) -> None:
    """Write every page under ``out`` (``python docs/gen/reference.py OUT``)."""
    for page, make in PAGES.items():
        (out / page).parent.mkdir(parents=True, exist_ok=True)
        (out / page).write_text(make())


if __name__ == "__main__":
    write(Path(sys.argv[1] if len(sys.argv) > 1 else "docs"))
