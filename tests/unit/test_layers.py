"""The tree's floors (docs/ARCHITECTURE.md, "Layers"): a module imports only from its own floor or below,
and services/ and dashboard/ are peers that meet only over the bus."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# Folder -> floor, bottom to top. Peers share a floor but may not import each other.
FLOORS = {"common": 0, "services": 1, "dashboard": 1, "flight": 2, "bench": 3, "app": 4}
PACKAGE = "uwbquad"


def modules() -> list[Path]:
    return sorted(p for top in FLOORS for p in (REPO / top).rglob("*.py"))


def imported_names(path: Path) -> list[tuple[int, str]]:
    """(line, dotted name) of every import in the module, those inside functions included."""
    names: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative imports would hide the floor they reach
                names.append((node.lineno, "." * node.level + (node.module or "")))
            elif node.module:
                names.append((node.lineno, node.module))
    return names


def violations(path: Path, folder: str) -> list[str]:
    """What in `path`, a module of layer `folder`, breaks the floors."""
    found = []
    for line, name in imported_names(path):
        where = f"{folder}/{path.name}:{line} imports {name}"
        parts = name.split(".")
        if name.startswith("."):
            found.append(f"{where}: relative import")
        elif parts[0] in FLOORS:
            found.append(f"{where}: first-party code is imported as {PACKAGE}.{name}")
        elif parts[0] == PACKAGE:
            target = parts[1] if len(parts) > 1 else ""
            if target not in FLOORS:
                found.append(f"{where}: {PACKAGE}.{target} is not a layer")
            elif FLOORS[target] > FLOORS[folder]:
                found.append(f"{where}: {target}/ is above {folder}/")
            elif FLOORS[target] == FLOORS[folder] and target != folder:
                found.append(f"{where}: {target}/ and {folder}/ are peers that meet only over the bus")
    return found


def test_the_walk_sees_every_layer() -> None:
    seen = {p.relative_to(REPO).parts[0] for p in modules()}
    assert seen == set(FLOORS)


@pytest.mark.parametrize("path", modules(), ids=lambda p: str(p.relative_to(REPO)))
def test_module_imports_only_its_floor_or_below(path: Path) -> None:
    assert violations(path, path.relative_to(REPO).parts[0]) == []


def test_an_upward_import_is_caught(tmp_path: Path) -> None:
    # The checker itself: a services module reaching the dashboard or the app is refused.
    probe = tmp_path / "probe.py"
    probe.write_text("from uwbquad.dashboard import app\n"
                     "def f():\n    import uwbquad.app.cli\n    from common import keys\n")
    found = violations(probe, "services")
    assert len(found) == 3
    assert "peers" in found[0] and "above" in found[1] and "imported as uwbquad.common" in found[2]


@pytest.mark.slow
def test_pip_install_adds_one_import_name(tmp_path: Path) -> None:
    """`pip install .` puts `uwbquad` (and its metadata and script) in site-packages and nothing else,
    with every module of every layer inside it."""
    import subprocess
    import sys

    target = tmp_path / "site"
    # A copy of the tree keeps the build's own egg-info and build/ out of the checkout.
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__", ".*_cache")
    shutil.copytree(REPO, src, ignore=ignore)
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(src)],
                   check=True, capture_output=True, timeout=600)
    top = {p.name for p in target.iterdir()}
    assert {n for n in top if not n.endswith(".dist-info")} - {"bin"} == {PACKAGE}
    installed = {p.relative_to(target / PACKAGE) for p in (target / PACKAGE).rglob("*.py")}
    assert installed == {p.relative_to(REPO) for p in modules()}


# Installed only with the test extra: a module that imports one at load breaks a plain `pip install -e .`.
TEST_ONLY = {"pytest", "msgpack", "hypothesis", "filterpy", "playwright", "jsonschema"}


@pytest.mark.parametrize("path", modules(), ids=lambda p: str(p.relative_to(REPO)))
def test_no_module_imports_a_test_only_package_at_load(path: Path) -> None:
    tree = ast.parse(path.read_text(), str(path))
    at_load = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
    tops = {a.name.split(".")[0] for n in at_load if isinstance(n, ast.Import) for a in n.names}
    tops |= {n.module.split(".")[0] for n in at_load if isinstance(n, ast.ImportFrom) and n.module}
    assert not tops & TEST_ONLY, f"{path.relative_to(REPO)} imports {sorted(tops & TEST_ONLY)} at load"
