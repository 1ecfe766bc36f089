"""The experiments' command line: a refused output folder is one line, ``--debug`` shows the exception."""

import pytest

from experiments import cli, common, force_gen


@pytest.fixture
def folder_with_a_user_file(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("my own notes\n")
    return out


def test_a_foreign_file_in_the_output_folder_is_one_line_and_kept(folder_with_a_user_file):
    out = folder_with_a_user_file
    with pytest.raises(SystemExit) as stop:
        cli.run(force_gen.main, ["--split", "highest", "--preset", "smoke", "--out", str(out), "--quiet"])
    message = str(stop.value.code)
    assert message.startswith(f"error: {out / 'metrics.json'}: not written by the harness")
    assert message.endswith("(add --debug for the traceback)") and "\n" not in message
    assert (out / "metrics.json").read_text() == "my own notes\n"


def test_debug_lets_the_exception_through(folder_with_a_user_file):
    with pytest.raises(common.OutputConflictError, match="not written by the harness"):
        cli.run(force_gen.main, ["--split", "highest", "--preset", "smoke", "--out", str(folder_with_a_user_file),
                                 "--quiet", "--debug"])
