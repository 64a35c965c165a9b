"""The package's layers hold: a lower layer never imports a higher one, and envs and agents never
import each other.

    ground floor   spmt_rl (moments, gp, spec, cost, data, optim, rollout, checker)
    middle         spmt_rl.envs (envs/)      spmt_rl.agents (agents/)
    top            spmt_rl.experiments (experiments/: presets, protocols, reports, the CLI)

Checked twice: statically, over every import statement of every source file (imports inside
functions included), and dynamically, by importing each layer alone in a fresh interpreter. The one
exception is the package's ``__init__``, which assembles the package: it registers the shipped envs
through the light :mod:`spmt_rl.envs.registration` (string entry points, no env module loaded).

The ground floor is independent of every env: no module of it names an env id or an env module, in
code, strings or docstrings.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: source folder -> the import name it installs as
FOLDERS = {
    "spmt_rl": "spmt_rl", "envs": "spmt_rl.envs", "agents": "spmt_rl.agents", "experiments": "spmt_rl.experiments",
}
#: layer of a subpackage; everything else under spmt_rl is the ground floor
LAYER = {"spmt_rl.envs": ("envs", 1), "spmt_rl.agents": ("agents", 1), "spmt_rl.experiments": ("experiments", 2)}


#: what ``import spmt_rl`` loads beyond the ground floor: the registration of the shipped envs
ASSEMBLY = {"spmt_rl.envs", "spmt_rl.envs.registration"}


def layer_of(module: str) -> tuple[str, int]:
    for prefix, layer in LAYER.items():
        if module == prefix or module.startswith(prefix + "."):
            return layer
    return ("ground", 0)


def modules() -> dict[str, Path]:
    """Import name -> source file of every module of the package."""
    out = {}
    for folder, name in FOLDERS.items():
        for f in sorted((ROOT / folder).rglob("*.py")):
            rel = f.relative_to(ROOT / folder).with_suffix("").parts
            if folder == "spmt_rl" and rel[0] in ("envs", "agents", "experiments"):
                continue
            parts = [name, *rel]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def imported(module: str, source: str, is_package: bool, known: set[str]) -> set[str]:
    """The package modules that ``source`` (the text of ``module``) imports anywhere."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_package else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            found |= {f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in known}
    return {m for m in found if m == "spmt_rl" or m.startswith("spmt_rl.")}


def violations(module: str, targets: set[str]) -> list[str]:
    name, rank = layer_of(module)
    bad = []
    for t in sorted(targets):
        tname, trank = layer_of(t)
        if trank > rank or (trank == rank and tname != name):
            bad.append(f"{module} ({name}) imports {t} ({tname})")
    return bad


def test_the_checker_catches_an_upward_and_a_sideways_import():
    known = set(modules())
    up = imported("spmt_rl.gp", "def f():\n    from spmt_rl.experiments import cli\n", False, known)
    assert violations("spmt_rl.gp", up) == [
        "spmt_rl.gp (ground) imports spmt_rl.experiments (experiments)",
        "spmt_rl.gp (ground) imports spmt_rl.experiments.cli (experiments)",
    ]
    side = imported("spmt_rl.agents.policies", "from ..envs.cartpole import SPMTCartPoleEnv\n", False, known)
    assert violations("spmt_rl.agents.policies", side) == [
        "spmt_rl.agents.policies (agents) imports spmt_rl.envs.cartpole (envs)"
    ]
    down = imported("spmt_rl.experiments.cli", "from .presets import PRESETS\nimport spmt_rl.gp\n", False, known)
    assert violations("spmt_rl.experiments.cli", down) == []


def test_no_module_imports_a_higher_or_sibling_layer():
    mods = modules()
    assert {"spmt_rl.gp", "spmt_rl.envs.cartpole", "spmt_rl.agents.spmt_pilco", "spmt_rl.experiments.cli"} <= set(mods)
    bad = []
    for name, path in mods.items():
        targets = imported(name, path.read_text(), path.name == "__init__.py", set(mods))
        if name == "spmt_rl":  # the package's assembly
            targets -= ASSEMBLY
        bad += violations(name, targets)
    assert bad == []


def env_names() -> set[str]:
    """The shipped envs' ids and the import names of the env modules."""
    from spmt_rl.envs.registration import ENVIRONMENTS

    return set(ENVIRONMENTS) | {m for m in modules() if layer_of(m)[0] == "envs"} - {"spmt_rl.envs"}


def named_envs(source: str, names: set[str]) -> list[str]:
    """The env ids and env modules that ``source`` names: in an import, a string or a docstring, or as an
    attribute path (``spmt_rl.envs.cartpole``) or relative module (``envs.lynx_arm``)."""
    short = {n.rsplit(".", 1)[-1] for n in names if n.startswith("spmt_rl.envs.")}
    found = set()
    for node in ast.walk(ast.parse(source)):
        texts = []
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            texts.append(node.value)
        elif isinstance(node, ast.ImportFrom):
            texts.append(node.module or "")
            texts += [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            texts += [a.name for a in node.names]
        for text in texts:
            found |= {n for n in names if n in text}
            found |= {f"envs.{m}" for m in short if f"envs.{m}" in text}
    return sorted(found)


def test_the_env_name_check_catches_an_id_a_module_and_a_docstring():
    names = env_names()
    assert {"SPMTCartPole-v0", "SPMTLynxArm-v0", "spmt_rl.envs.cartpole", "spmt_rl.envs.lynx_arm"} <= names
    assert named_envs('LIMIT = {"SPMTCartPole-v0": 40}\n', names) == ["SPMTCartPole-v0"]
    assert named_envs("from spmt_rl.envs.lynx_arm import B\n", names) == ["envs.lynx_arm", "spmt_rl.envs.lynx_arm"]
    assert named_envs('"""See :func:`spmt_rl.envs.cartpole.tip_position`."""\n', names) == [
        "envs.cartpole", "spmt_rl.envs.cartpole"]
    assert named_envs('"""A goal-conditioned env, for example a cart-pole."""\nx = "SPMTPendulum-v0"\n', names) == []


def test_the_ground_floor_names_no_env():
    names = env_names()
    bad = {name: found for name, path in modules().items()
           if layer_of(name)[0] == "ground" and name != "spmt_rl"
           for found in [named_envs(path.read_text(), names)] if found}
    assert bad == {}


@pytest.mark.parametrize("layer", ["ground", "envs", "agents"])
def test_each_layer_imports_alone(layer):
    names = [m for m in modules() if layer_of(m)[0] == layer and not m.endswith("__main__")]
    code = (
        "import importlib, sys\n"
        f"for m in {names!r}:\n    importlib.import_module(m)\n"
        "print('\\n'.join(sorted(m for m in sys.modules if m.startswith('spmt_rl'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
    rank = dict(LAYER.values()).get(layer, 0)
    loaded = {layer_of(m) for m in out if m not in ASSEMBLY}
    assert all(r < rank or n == layer for n, r in loaded), sorted(m for m in out if layer_of(m)[0] != layer)
