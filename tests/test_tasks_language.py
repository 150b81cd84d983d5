import pytest

from trivla_min.sim import language, tasks


def test_suites_have_the_sizes_of_spec():
    assert len(tasks.SUITES["mt10"]) == 10
    assert len(tasks.SUITES["mt50"]) == 50
    assert (len(tasks.EASY), len(tasks.MIDDLE), len(tasks.HARD)) == (28, 11, 11)
    assert set(tasks.EASY) | set(tasks.MIDDLE) | set(tasks.HARD) == set(tasks.MT50)
    assert set(tasks.MT10) <= set(tasks.MT50)


def test_task_names_with_and_without_suffix():
    assert tasks.canonical_task_name("drawer-open-v3") == "drawer-open"
    assert tasks.resolve_tasks(tasks="reach-v3,push") == ["reach", "push"]
    assert tasks.resolve_tasks(suite="MT10") == list(tasks.MT10)


def test_unknown_task_and_suite_are_clear_errors():
    with pytest.raises(KeyError, match="unknown task 'drawer-opn'.*drawer-open"):
        tasks.canonical_task_name("drawer-opn")
    with pytest.raises(KeyError, match="unknown suite 'mt11'.*mt10"):
        tasks.resolve_tasks(suite="mt11")
    with pytest.raises(ValueError, match="exactly one"):
        tasks.resolve_tasks()
    with pytest.raises(ValueError, match="twice"):
        tasks.resolve_tasks(tasks="reach,reach-v3")


def test_every_task_has_instructions_and_heldout_phrasings_are_unseen():
    for t in tasks.MT50:
        train = language.train_instructions(t)
        held = language.heldout_instructions(t)
        assert train[0] == language.canonical_instruction(t)
        assert len(train) == 3 and len(held) >= 2
        assert not set(train) & set(held)
    with pytest.raises(KeyError, match="unknown"):
        language.canonical_instruction("not-a-task")
