"""The architecture, checked: import-linter's layer contracts and public names only across packages.

The contracts live in ``pyproject.toml`` (``[tool.importlinter]``): the shared
layer imports no method, no method imports another, the library imports
neither the experiments nor the benchmarks. Here they are run, and the
experiments and benchmarks are read for any private (``_name``) attribute or
import of ``ssd_jax``.
"""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    command = shutil.which("lint-imports") or str(Path(sys.executable).parent / "lint-imports")
    result = subprocess.run([command, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def private_uses(path: Path) -> list[str]:
    """``ssd_jax`` names starting with an underscore that a file imports or reads as attributes."""
    tree = ast.parse(path.read_text())
    ssd_aliases, found = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ssd_jax"):
            for alias in node.names:
                if alias.name.startswith("_"):
                    found.append(f"{path.name}: from {node.module} import {alias.name}")
                ssd_aliases.add(alias.asname or alias.name)
            if any(part.startswith("_") and part != "__main__" for part in node.module.split(".")):
                found.append(f"{path.name}: from {node.module}")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("ssd_jax"):
                    ssd_aliases.add(alias.asname or alias.name.split(".")[0])
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                and isinstance(node.value, ast.Name) and node.value.id in ssd_aliases):
            found.append(f"{path.name}:{node.lineno}: {node.value.id}.{node.attr}")
    return found


def test_experiments_and_benchmarks_use_public_names_only():
    files = sorted((ROOT / "experiments").glob("*.py")) + sorted((ROOT / "benchmarks").glob("*.py"))
    assert files
    assert [use for path in files for use in private_uses(path)] == []


def test_the_private_name_check_catches_a_private_use(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text("from ssd_jax import ssd\nfrom ssd_jax.ssd.train import _run_record\n"
                      "model = ssd._trained_model(None)\n")
    assert private_uses(sample) == ["sample.py: from ssd_jax.ssd.train import _run_record",
                                    "sample.py:3: ssd._trained_model"]
