"""Which code made a result: the commit and a fingerprint of the project code behind it.

A committed result (an experiment's ``metrics.json``, a benchmark's JSON)
records, per method, ``provenance(roots)``:

    {"commit": "4f2c...", "dirty": false, "code_fingerprint": "sha256:...",
     "fingerprint_of": ["experiments.force_gen", "ssd_jax.ssd"], "modules": 41,
     "python": "3.11", "versions": {"jax": "...", ...}}

The fingerprint covers the *import closure* of ``roots`` inside the project's
own packages (``ssd_jax``, ``experiments``, ``benchmarks``), found statically
from the ``import`` statements of each module, package ``__init__`` files
included. A method the harness imports by name through the registry
(``importlib``) is not in another method's closure, so a change to VIRDO's
package leaves SSD's results current. Each module counts by its syntax tree
with docstrings removed (``ast.unparse``), so comments, docstrings and
formatting do not change the fingerprint; any change to what the code does
does. The tree depends on the Python version, which is recorded beside it.

``python -m experiments.report --check`` recomputes each record's
fingerprint over the same roots and lists every result made by other code.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.metadata
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

from ssd_jax.methods import REGISTRY

PROJECT_ROOT = Path(__file__).resolve().parent.parent
PROJECT_PACKAGES = ("ssd_jax", "experiments", "benchmarks")
RECORDED_VERSIONS = ("jax", "jaxlib", "flax", "optax", "numpy", "scipy", "trimesh")


def module_path(name: str) -> Path | None:
    """The source file of project module ``name`` (a package's ``__init__.py``), or None if none."""
    parts = name.split(".")
    if parts[0] not in PROJECT_PACKAGES:
        return None
    base = PROJECT_ROOT.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _imported_names(tree: ast.Module, name: str, is_package: bool) -> set[str]:
    """Every module name an ``import`` statement of module ``name`` may mean (absolute form)."""
    names: set[str] = set()
    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import submodule`
    return names


def _parents(name: str) -> list[str]:
    """The packages a module's import runs first: 'a.b.c' -> ['a', 'a.b']."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


@lru_cache(maxsize=None)
def _parsed(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def import_closure(roots: tuple[str, ...]) -> tuple[str, ...]:
    """The project modules that importing every module of ``roots`` runs, sorted by name."""
    seen: set[str] = set()
    pending = list(roots)
    while pending:
        name = pending.pop()
        if name in seen:
            continue
        path = module_path(name)
        if path is None:
            continue
        seen.add(name)
        pending.extend(_parents(name))
        pending.extend(_imported_names(_parsed(path), name, path.name == "__init__.py"))
    missing = [root for root in roots if root not in seen]
    if missing:
        raise ValueError(f"no project module named {', '.join(missing)}")
    return tuple(sorted(seen))


def _without_docstrings(tree: ast.Module) -> ast.Module:
    """A copy of ``tree`` with the docstring of the module and of every class and function removed."""
    tree = ast.parse(ast.unparse(tree))  # a copy
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def module_text(name: str) -> str:
    """The normalised source of project module ``name``: its syntax tree without docstrings."""
    path = module_path(name)
    if path is None:
        raise ValueError(f"no project module named {name}")
    return ast.unparse(_without_docstrings(_parsed(path)))


def code_fingerprint(roots: tuple[str, ...] | list[str]) -> str:
    """``sha256:<hex>`` of the normalised sources of the import closure of ``roots``."""
    digest = hashlib.sha256()
    for name in import_closure(tuple(roots)):
        digest.update(name.encode() + b"\0" + module_text(name).encode() + b"\0")
    return "sha256:" + digest.hexdigest()


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def commit() -> tuple[str | None, bool]:
    """(HEAD's commit, whether project code differs from it), or (None, False) outside a git checkout."""
    head = _git("rev-parse", "HEAD")
    if head is None:
        return None, False
    changes = _git("status", "--porcelain", "--", *PROJECT_PACKAGES)
    return head, bool(changes)


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def provenance(roots: tuple[str, ...] | list[str]) -> dict:
    """The record a result keeps of the code that made it (module docstring)."""
    head, dirty = commit()
    return {
        "commit": head,
        "dirty": dirty,
        "code_fingerprint": code_fingerprint(roots),
        "fingerprint_of": list(roots),
        "modules": len(import_closure(tuple(roots))),
        "python": f"{sys.version_info.major}.{sys.version_info.minor}",
        "versions": {name: _version(name) for name in RECORDED_VERSIONS},
    }


def staleness(record: dict | None) -> str | None:
    """Why a result's ``provenance`` record does not match this checkout's code, or None if it does."""
    if not isinstance(record, dict) or "code_fingerprint" not in record:
        return "no code fingerprint recorded"
    python = f"{sys.version_info.major}.{sys.version_info.minor}"
    if record.get("python") != python:
        return f"fingerprinted under Python {record.get('python')}, checked under {python}: check it there"
    try:
        current = code_fingerprint(record["fingerprint_of"])
    except (KeyError, TypeError, ValueError, SyntaxError) as error:
        return f"its fingerprint's modules cannot be read here ({error})"
    if current != record["code_fingerprint"]:
        made_by = record.get("commit") or "an unknown commit"
        return f"made by other code (commit {str(made_by)[:10]})"
    return None


def method_roots(experiment_module: str, method: str) -> tuple[str, ...]:
    """The roots of one method's entry in an experiment's results: the experiment and the method."""
    return (experiment_module, REGISTRY[method])
