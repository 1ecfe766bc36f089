"""``experiments.merge``: one method's fresh entry merged into a committed run of the same identity."""

import pytest

from experiments import merge

IDENTITY = {"experiment": "force_gen", "split": "random", "options": {"num_withheld": 5}, "preset": "cpu",
            "seed": 0, "data": "$SSD_JAX_CACHE/sim_paper_seed0_v3.npz"}


def document(methods: dict, finished: str = "2026-01-01T00:00:00+00:00", **changes) -> dict:
    return {**IDENTITY, **changes, "methods": methods, "finished": finished}


def test_the_named_entry_is_replaced_and_the_others_kept_in_registry_order():
    target = document({"virdo": {"cd_mean": 2.0}, "ssd": {"cd_mean": 1.0}, "nearest": {"cd_mean": 9.0}})
    source = document({"nearest": {"cd_mean": 3.0}}, finished="2026-02-02T00:00:00+00:00")
    result = merge.merged(source, target, "nearest")
    assert list(result["methods"]) == ["ssd", "virdo", "nearest"]
    assert result["methods"]["ssd"] == {"cd_mean": 1.0} and result["methods"]["virdo"] == {"cd_mean": 2.0}
    assert result["methods"]["nearest"]["cd_mean"] == 3.0
    assert "2026-02-02T00:00:00+00:00" in result["methods"]["nearest"]["merged_from"]
    assert target["methods"]["nearest"] == {"cd_mean": 9.0}  # the input is not changed


@pytest.mark.parametrize("field, value", [("seed", 1), ("split", "highest"), ("preset", "paper"),
                                          ("data", "$SSD_JAX_CACHE/sim_paper_seed1_v3.npz")])
def test_another_run_is_refused_naming_what_differs(field, value):
    target = document({"ssd": {}})
    source = document({"nearest": {}}, **{field: value})
    with pytest.raises(ValueError, match=field):
        merge.merged(source, target, "nearest")


def test_a_method_the_source_lacks_is_refused():
    with pytest.raises(ValueError, match="no entry of 'nearest'"):
        merge.merged(document({"ssd": {}}), document({"ssd": {}}), "nearest")


def test_a_run_that_records_no_finishing_time_is_merged_and_says_it_ran_alone():
    """The state estimation's documents have no "finished" field."""
    source = {key: value for key, value in document({"nearest": {"cd_mean": 3.0}}).items() if key != "finished"}
    result = merge.merged(source, document({"ssd": {"cd_mean": 1.0}}), "nearest")
    assert result["methods"]["nearest"]["merged_from"].startswith("a run of nearest alone;")
    assert result["methods"]["ssd"] == {"cd_mean": 1.0}
