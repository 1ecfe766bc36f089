"""The front door stays a front door: the README's length, its generated table, its set-up lines, and
no measurement history in the code's docstrings and comments (it lives in docs/)."""

import ast
import io
import re
import subprocess
import tokenize
from pathlib import Path

from experiments import report

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
CODE_FOLDERS = ("ssd_jax", "experiments", "benchmarks")
DATE = re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b|\b(January|February|March|April|May|June|July|August|September"
                  r"|October|November|December) 20\d\d\b")
TIMING = re.compile(r"\b\d+(\.\d+)? ?ms\b")


def setup_lines_as_ci_reads_them() -> list[str]:
    script = ("mapfile -t lines < <(sed -n '/^## Set-up/,/^## /p' README.md | "
              "sed -n '/^```bash$/,/^```$/{/^```/d;p}'); printf '%s\\n' \"${lines[@]}\"")
    done = subprocess.run(["bash", "-c", script], cwd=ROOT, capture_output=True, text=True, check=True)
    return done.stdout.splitlines()


def prose_of(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every comment and docstring of a Python file."""
    source = path.read_text()
    found = [(token.start[0], token.string) for token in tokenize.generate_tokens(io.StringIO(source).readline)
             if token.type == tokenize.COMMENT]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            docstring = ast.get_docstring(node, clean=False)
            if docstring:
                found.append((getattr(node, "lineno", 1), docstring))
    return found


def test_readme_is_a_front_door_of_at_most_300_lines():
    assert len(README.read_text().splitlines()) <= 300


def test_readme_headline_table_is_the_generated_one():
    text = README.read_text()
    table = text.split(report.HEADLINE_START, 1)[1].split(report.HEADLINE_END, 1)[0]
    assert table.strip() == report.headline_table(ROOT / "docs" / "results").strip(), \
        "the README's headline table is stale: python -m experiments.report --readme"


def test_setup_block_is_install_main_job_tests_and_ci_runs_it():
    lines = setup_lines_as_ci_reads_them()
    assert len(lines) == 3
    assert lines[0].startswith("./setup.sh")
    assert lines[1].split("#")[0].split() == ["python", "-m", "experiments.force_gen", "--split", "highest"]
    assert lines[2].split("#")[0].split() == ["python", "-m", "pytest", "-q"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'eval "$install"' in ci and ci.rstrip().endswith("python -m pytest -q")


def test_no_dated_measurement_in_docstrings_or_comments():
    offending = []
    for folder in CODE_FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for line, text in prose_of(path):
                if DATE.search(text) or TIMING.search(text):
                    offending.append(f"{path.relative_to(ROOT)}:{line}: {text.strip()[:80]}")
    assert not offending, "measurement history belongs in docs/:\n" + "\n".join(offending)


def test_performance_page_is_the_generated_one():
    from benchmarks import summary

    page = (ROOT / "docs" / "performance.md").read_text()
    assert page == summary.build_page(ROOT / "docs" / "results" / "benchmarks"), \
        "docs/performance.md is stale: python -m benchmarks.summary"
