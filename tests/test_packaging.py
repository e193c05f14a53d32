"""What the package declares: its imports, the torch floor, and the budgets the docs quote."""

from __future__ import annotations

import ast
import configparser
import re
import sys
from importlib.metadata import packages_distributions
from pathlib import Path

import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


def install_requires() -> dict[str, Requirement]:
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    lines = [line.strip() for line in config["options"]["install_requires"].splitlines()]
    requirements = [Requirement(line) for line in lines if line and not line.startswith("#")]
    return {canonicalize_name(r.name): r for r in requirements}


def optional_imports(tree: ast.AST) -> set[ast.AST]:
    """Import nodes inside ``try: ... except ImportError`` (optional dependencies, used only when present)."""
    nodes = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Try):
            continue
        caught = {n.id for h in node.handlers if h.type for n in ast.walk(h.type) if isinstance(n, ast.Name)}
        if caught & {"ImportError", "ModuleNotFoundError"}:
            nodes.update(n for stmt in node.body for n in ast.walk(stmt) if isinstance(n, ast.Import | ast.ImportFrom))
    return nodes


def imported_top_level_modules() -> set[str]:
    names = set()
    for path in (ROOT / "sb3_memo").rglob("*.py"):
        tree = ast.parse(path.read_text())
        optional = optional_imports(tree)
        for node in ast.walk(tree):
            if node in optional:
                continue
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - {"sb3_memo", "__future__"}


def test_every_third_party_import_is_declared():
    declared = install_requires()
    distributions = packages_distributions()
    undeclared = {}
    for module in sorted(imported_top_level_modules()):
        dists = {canonicalize_name(d) for d in distributions.get(module, [module])}
        if not dists & declared.keys():
            undeclared[module] = sorted(dists)
    assert not undeclared, f"imported by sb3_memo but not in setup.cfg's install_requires: {undeclared}"


def test_torch_floor_is_what_stable_baselines3_needs():
    torch = install_requires()["torch"]
    assert torch.specifier.contains("2.8.0") and not torch.specifier.contains("2.7.1")


def test_the_docs_budget_table_matches_the_zoo_configs():
    """docs/guide/zoo.md's env table quotes each env's n_timesteps: it must be the bundled configs' value."""
    text = (ROOT / "docs" / "guide" / "zoo.md").read_text()
    quoted = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].startswith("`") or not re.fullmatch(r"[\d.e/ ]+", cells[3]):
            continue
        ids = re.findall(r"`([^`]+)`", cells[0])
        namespace = ids[0].rsplit("/", 1)[0] + "/" if "/" in ids[0] else ""
        ids = [i if "/" in i or not namespace else namespace + i for i in ids]
        budgets = [float(b) for b in cells[3].split("/")]
        assert len(ids) == len(budgets), line
        quoted.update(zip(ids, budgets, strict=True))
    assert len(quoted) >= 7
    for algo in ("memo_ppo", "memo_fct", "memo_rmt", "ppo_lstm"):
        entries = yaml.safe_load((ROOT / "sb3_memo" / "zoo_configs" / f"{algo}.yml").read_text())
        for env_id, budget in quoted.items():
            assert float(entries[env_id]["n_timesteps"]) == budget, (algo, env_id)
