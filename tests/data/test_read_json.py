"""``read_json`` on a run's records nested 100,000 deep: one ValueError line naming the file, no RecursionError;
through the command line, one ``error:`` line.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ssd_jax.io import read_json

DEPTH = 100_000
REPO_ROOT = Path(__file__).resolve().parents[2]


def nested(depth: int, kind: str) -> str:
    """A JSON document of ``depth`` nested arrays, or objects each holding the next under key 'a'."""
    if kind == "arrays":
        return "[" * depth + "]" * depth
    return '{"a":' * depth + "1" + "}" * depth


@pytest.mark.parametrize("name", ["cli.json", "config.json", "metrics.json"])
@pytest.mark.parametrize("kind", ["arrays", "objects"])
def test_deep_document_is_one_line_naming_the_file(tmp_path, name, kind):
    path = tmp_path / name
    path.write_text(nested(DEPTH, kind))
    with pytest.raises(ValueError) as error:
        read_json(path)
    message = str(error.value)
    assert message.startswith(f"{path}: not a readable JSON record (arrays or objects nested deeper than")
    assert "\n" not in message and not isinstance(error.value.__cause__, RecursionError)


def test_shallow_nesting_still_reads(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text(nested(50, "objects"))
    document = read_json(path)
    for _ in range(50):
        document = document["a"]
    assert document == 1


def test_integer_of_10000_digits_is_one_line_naming_the_file(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text('{"steps": ' + "9" * 10_000 + "}")
    with pytest.raises(ValueError, match=rf"^{path}: not a readable JSON record \(.*digits"):
        read_json(path)


def test_the_command_line_refuses_a_deep_cli_json_in_one_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "cli.json").write_text(nested(DEPTH, "arrays"))
    environment = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-m", "ssd_jax", "evaluate", "--run", str(run)], cwd=REPO_ROOT,
                          env=environment, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {run / 'cli.json'}: not a readable JSON record"), lines
