"""The package list in pyproject.toml names every package, and the CLI installs as freqcache_hf.cli."""

from __future__ import annotations

from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python 3.11+
ROOT = Path(__file__).resolve().parents[1]


def test_pyproject_lists_every_package():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(path.parent.relative_to(ROOT).parts) for path in (ROOT / "freqcache_hf").rglob("__init__.py")}
    assert set(setuptools["packages"]) == on_disk | {"freqcache_hf.cli"}
    assert setuptools["package-dir"] == {"freqcache_hf.cli": "cli"}


def test_the_cli_is_imported_from_the_package_namespace():
    import freqcache_hf.cli.app

    assert Path(freqcache_hf.cli.app.__file__).resolve() == ROOT / "cli" / "app.py"
