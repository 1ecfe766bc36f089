"""The code fingerprint of results (``ssd_jax.provenance``) and ``experiments.report --check``.

The fingerprint is checked on a small package written to a temporary folder
(what it covers: the import closure; what it ignores: comments, docstrings,
layout), and the check on a results folder holding one current and one
altered record.
"""

import json

import pytest

from experiments import report
from ssd_jax import provenance


@pytest.fixture
def tiny_project(tmp_path, monkeypatch):
    """A project root with ssd_jax/{__init__,a,b,c}.py: a imports b; c is imported by nobody."""
    package = tmp_path / "ssd_jax"
    package.mkdir()
    (package / "__init__.py").write_text('"""Package."""\n')
    (package / "a.py").write_text('"""Module a."""\nfrom ssd_jax import b\n\n\ndef f(x):\n    return b.g(x) + 1\n')
    (package / "b.py").write_text('"""Module b."""\n\n\ndef g(x):\n    """Doubles."""\n    return 2 * x\n')
    (package / "c.py").write_text("VALUE = 3\n")
    monkeypatch.setattr(provenance, "PROJECT_ROOT", tmp_path)
    provenance._parsed.cache_clear()
    yield package
    provenance._parsed.cache_clear()


def rewrite(path, text):
    path.write_text(text)
    provenance._parsed.cache_clear()


def test_closure_follows_imports_and_parent_packages(tiny_project):
    assert provenance.import_closure(("ssd_jax.a",)) == ("ssd_jax", "ssd_jax.a", "ssd_jax.b")


def test_docstrings_comments_and_layout_leave_the_fingerprint(tiny_project):
    before = provenance.code_fingerprint(("ssd_jax.a",))
    rewrite(tiny_project / "b.py", '"""Another docstring."""\n# a comment\n\ndef g(x):  # twice\n'
                                   '    """Other words."""\n    return (2 *\n            x)\n')
    assert provenance.code_fingerprint(("ssd_jax.a",)) == before


def test_a_change_in_the_closure_changes_it_and_one_outside_does_not(tiny_project):
    before = provenance.code_fingerprint(("ssd_jax.a",))
    rewrite(tiny_project / "c.py", "VALUE = 4\n")
    assert provenance.code_fingerprint(("ssd_jax.a",)) == before
    rewrite(tiny_project / "b.py", "def g(x):\n    return 3 * x\n")
    assert provenance.code_fingerprint(("ssd_jax.a",)) != before


def test_unknown_root_is_refused(tiny_project):
    with pytest.raises(ValueError, match="ssd_jax.nope"):
        provenance.code_fingerprint(("ssd_jax.nope",))


def test_staleness_of_records(tiny_project):
    record = provenance.provenance(("ssd_jax.a",))
    assert provenance.staleness(record) is None
    assert provenance.staleness(None) == "no code fingerprint recorded"
    rewrite(tiny_project / "b.py", "def g(x):\n    return 3 * x\n")
    assert provenance.staleness(record).startswith("made by other code")


def test_report_check_lists_only_the_stale_method(tmp_path, capsys):
    current = provenance.provenance(provenance.method_roots("experiments.force_gen", "nearest"))
    altered = {**current, "code_fingerprint": "sha256:" + "0" * 64}
    folder = tmp_path / "results" / "force_gen" / "highest"
    folder.mkdir(parents=True)
    document = {"experiment": "force_gen", "methods": {"nearest": {"provenance": current},
                                                       "ssd": {"provenance": altered}}}
    (folder / "metrics.json").write_text(json.dumps(document))
    assert report.check(tmp_path / "results") == 1
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("force_gen/highest/metrics.json [ssd]: made by other code")
    assert printed[-1].startswith("1 stale result(s)")
    document["methods"]["ssd"]["provenance"] = current
    (folder / "metrics.json").write_text(json.dumps(document))
    assert report.check(tmp_path / "results") == 0
