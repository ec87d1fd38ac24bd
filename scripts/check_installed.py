"""Check the installed packages, not the repository's folders: the library (``freqcache_hf``) holds no
command line and imports neither the harness, the server nor the command line; the harness
(``freqcache_nav``) imports neither the server nor the command line; the server (``freqcache_serve``)
imports neither the harness nor the command line, nor pickle; ``freqcache`` runs ``freqcache_cli.app:main``.

    python scripts/check_installed.py      (CI runs it with the wheel installed in a fresh venv)

Prints what it found and exits 1 on any breach."""

from __future__ import annotations

import ast
import importlib.metadata
import importlib.util
import sys
from pathlib import Path

# Package -> the packages it must never import (imports point cli -> harness -> library).
NEVER = {
    "freqcache_hf": ("freqcache_nav", "freqcache_serve", "freqcache_cli"),
    "freqcache_nav": ("freqcache_serve", "freqcache_cli"),
    "freqcache_serve": ("freqcache_nav", "freqcache_cli", "pickle"),
}


def installed_folder(package: str) -> Path:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(f"{package} is not installed")
    return Path(next(iter(spec.submodule_search_locations)))


def imported_names(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        names += [alias.name for alias in node.names] if isinstance(node, ast.Import) else []
        names += [node.module or ""] if isinstance(node, ast.ImportFrom) else []
    return names


def breaches() -> list[str]:
    found = []
    for package, forbidden in NEVER.items():
        folder = installed_folder(package)
        for path in folder.rglob("*.py"):
            for name in imported_names(path):
                if name.split(".")[0] in forbidden:
                    found.append(f"{path}: imports {name}")
    library = installed_folder("freqcache_hf")
    if (library / "cli").exists():
        found.append(f"{library / 'cli'}: the library holds a command line")
    scripts = [e for e in importlib.metadata.entry_points(group="console_scripts") if e.name == "freqcache"]
    if [e.value for e in scripts] != ["freqcache_cli.app:main"]:
        found.append(f"the freqcache script is {[e.value for e in scripts]}, not freqcache_cli.app:main")
    return found


def main() -> int:
    found = breaches()
    for line in found:
        print(line)
    print(f"installed at {installed_folder('freqcache_hf').parent}: " + (f"{len(found)} breaches" if found else "ok"))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
