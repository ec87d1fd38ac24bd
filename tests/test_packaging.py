"""The package list in pyproject.toml names every package; the command line is its own package
(freqcache_cli) on top of the navigation harness (freqcache_nav), the server (freqcache_serve) and the
library (freqcache_hf), whose imports point down their layers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+
ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_lists_every_package():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = ("freqcache_hf", "freqcache_nav", "freqcache_serve")
    inits = [path for package in packages for path in (ROOT / package).rglob("__init__.py")]
    on_disk = {".".join(path.parent.relative_to(ROOT).parts) for path in inits}
    # The data folders hold no code; listed so that setuptools does not warn they would be ignored.
    data = {"freqcache_hf.data", "freqcache_hf.data.frames", "freqcache_nav.data", "freqcache_nav.data.policy"}
    assert set(setuptools["packages"]) == on_disk | {"freqcache_cli"} | data
    assert setuptools["package-dir"] == {"freqcache_cli": "cli"}


def test_the_cli_is_its_own_package_from_the_repositorys_cli_folder():
    import freqcache_cli.app

    assert Path(freqcache_cli.app.__file__).resolve() == ROOT / "cli" / "app.py"
    done = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "check_installed.py")], capture_output=True, text=True, timeout=120
    )  # fmt: skip  (CI runs it on the wheel, installed elsewhere)
    assert done.returncode == 0, done.stdout


def test_pip_can_only_install_the_transformers_lines_the_backends_support():
    from packaging.requirements import Requirement

    from freqcache_hf.models.backends import SUPPORTED_LINES

    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (spec,) = [Requirement(d).specifier for d in dependencies if Requirement(d).name == "transformers"]
    # Every minor line from 4.50 on, a few patch releases each: 4.x was published up to 4.57, and the two after it
    # are excluded in case; anything from 5.28 on is above the bound.
    releases = [f"4.{m}.{p}" for m in range(50, 60) for p in range(4)] + [
        f"5.{m}.{p}" for m in range(0, 31) for p in range(3)
    ]
    admitted = {".".join(v.split(".")[:2]) for v in releases if spec.contains(v)}
    assert admitted == set(SUPPORTED_LINES)


def test_the_library_never_imports_the_navigation_harness(tiny_model_dir):
    import ast

    for path in (ROOT / "freqcache_hf").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
            names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(name.startswith("freqcache_nav") for name in names), path
    code = (
        "import sys\n"
        "from transformers import Qwen2_5_VLForConditionalGeneration\n"
        "import freqcache_hf\n"
        f"Qwen2_5_VLForConditionalGeneration.from_pretrained({tiny_model_dir!r}, cache_strategy='freqcache')\n"
        "print(sorted(m for m in sys.modules if m.startswith('freqcache_nav')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"


def is_typer_command(node: object) -> bool:
    """A function under ``@app.command(...)``: Typer reads its options from its parameters."""
    import ast

    def name(decorator: ast.expr) -> str:
        target = decorator.func if isinstance(decorator, ast.Call) else decorator
        return target.attr if isinstance(target, ast.Attribute) else ""

    return any(name(decorator) == "command" for decorator in node.decorator_list)


def test_every_function_reads_alone():
    """No function of the library, the harness, the server or the command line over 60 lines or with more than
    6 parameters (self aside; a Typer command's parameters are its options, so they are not counted)."""
    import ast

    long = []
    for package in ("freqcache_hf", "freqcache_nav", "freqcache_serve", "cli"):
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                params = [a for a in node.args.posonlyargs + node.args.args + node.args.kwonlyargs
                          if a.arg not in ("self", "cls")]  # fmt: skip
                too_many = len(params) > 6 and not is_typer_command(node)
                if node.end_lineno - node.lineno + 1 > 60 or too_many:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}")
    assert not long, long


# The library's layers, lowest first: a module may import its own layer's and those below, never
# one above (pure frequency math at the bottom; the strategies and the KV engine above it; the
# settings value, the session and the step pipeline; the model patch on top).
LAYERS = [
    {"names", "validate", "errors", "timing", "pixels", "bundled"},
    {"frequency"},
    {"selection"},
    {"kv", "drafting"},
    {"config", "random_weights"},
    {"session", "prompts"},
    {"step"},
    {"models"},
    {"checkpoints", "testing", "__init__"},
]


def library_imports() -> dict[str, set[str]]:
    """Each top-level module or package of freqcache_hf and the others it imports (at the top of a
    file or inside a function alike)."""
    import ast

    edges: dict[str, set[str]] = {}
    for path in (ROOT / "freqcache_hf").rglob("*.py"):
        parts = path.relative_to(ROOT / "freqcache_hf").with_suffix("").parts
        unit = parts[0] if parts != ("__init__",) else "__init__"
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            names += [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                if name.startswith("freqcache_hf."):
                    edges.setdefault(unit, set()).add(name.split(".")[1])
    return {unit: imported - {unit} for unit, imported in edges.items()}


def test_the_librarys_imports_point_down_its_layers():
    layer = {unit: depth for depth, units in enumerate(LAYERS) for unit in units}
    upward = [f"{unit} imports {other}" for unit, others in library_imports().items() for other in others
              if layer[other] > layer[unit]]  # fmt: skip
    assert not upward, upward
    edges = library_imports()
    mutual = [f"{a} <-> {b}" for a, others in edges.items() for b in others if a in edges.get(b, set())]
    assert not mutual, mutual


def test_the_server_stands_on_the_library_alone():
    """freqcache_serve imports the library, never the harness or the command line; the library and
    the harness never import the server (the serve extra stays optional)."""
    import ast

    def imports(package: str) -> set[str]:
        names = set()
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names |= {alias.name for alias in node.names} if isinstance(node, ast.Import) else set()
                names |= {node.module or ""} if isinstance(node, ast.ImportFrom) else set()
        return {name.split(".")[0] for name in names}

    assert not imports("freqcache_serve") & {"freqcache_nav", "freqcache_cli", "pickle", "marshal", "shelve"}
    assert "freqcache_serve" not in imports("freqcache_hf") | imports("freqcache_nav")
