"""The probe search: it climbs its objective, resumes exactly, and RS-selected is its best random draw."""

import pytest
import torch

from intersad.probe_search import SearchSchedule, search_probe
from intersad.probes import OpenLoopSequence

TARGET = torch.linspace(-0.8, 0.8, 10 * 3).reshape(10, 3)


def closeness(probe: OpenLoopSequence) -> float:
    return -float(((probe.actions - TARGET) ** 2).sum())


def test_search_climbs_its_objective():
    result = search_probe(closeness, 10, 3, schedule=SearchSchedule(initial=16, generations=40, population=16, elites=4,
                                                                     mutation_std=0.05), seed=0, progress=False)
    assert result.history == sorted(result.history)  # the best so far never gets worse
    assert result.score > result.rs_selected_score + 5  # far beyond the best of 16 random sequences
    assert result.score == closeness(result.probe)
    assert ((result.probe.actions - TARGET) ** 2).mean() < 0.1  # random sequences: ~0.55
    assert result.probe.actions.abs().max() <= 1.0  # stays in the action box


def test_rs_selected_is_the_best_initial_draw():
    schedule = SearchSchedule(initial=8, generations=0, population=4, elites=2)
    result = search_probe(closeness, 10, 3, schedule=schedule, seed=3, progress=False)
    draws = torch.rand(8, 10, 3, generator=torch.Generator().manual_seed(3)) * 2 - 1
    best = max(draws, key=lambda a: closeness(OpenLoopSequence(a)))
    assert torch.equal(result.rs_selected.actions, best) and torch.equal(result.probe.actions, best)


def test_seeds_give_different_searches():
    schedule = SearchSchedule(initial=4, generations=1, population=4, elites=2)
    a = search_probe(closeness, 10, 3, schedule=schedule, seed=0, progress=False)
    b = search_probe(closeness, 10, 3, schedule=schedule, seed=1, progress=False)
    assert not torch.equal(a.probe.actions, b.probe.actions)


def test_interrupted_search_resumes_exactly(tmp_path):
    calls = []

    def counted(probe):
        calls.append(1)
        return closeness(probe)

    full = SearchSchedule(initial=6, generations=4, population=5, elites=3)
    straight = search_probe(closeness, 10, 3, schedule=full, seed=7, progress=False)
    ckpt = tmp_path / "search.pt"
    search_probe(closeness, 10, 3, schedule=SearchSchedule(initial=6, generations=2, population=5, elites=3), seed=7,
                 checkpoint=ckpt, progress=False)  # stopped after two generations
    resumed = search_probe(counted, 10, 3, schedule=full, seed=7, checkpoint=ckpt, progress=False)
    assert len(calls) == 2 * 5  # only the two missing generations were scored
    assert torch.equal(resumed.probe.actions, straight.probe.actions) and resumed.history == straight.history
    calls.clear()
    again = search_probe(counted, 10, 3, schedule=full, seed=7, checkpoint=ckpt, progress=False)
    assert not calls and torch.equal(again.probe.actions, straight.probe.actions)  # a finished search is read back


def test_a_shorter_search_reads_its_generations_from_a_longer_ones_checkpoint(tmp_path):
    ckpt = tmp_path / "search.pt"
    search_probe(closeness, 10, 3, schedule=SearchSchedule(initial=6, generations=4, population=5, elites=3), seed=2,
                 checkpoint=ckpt, progress=False)
    short = SearchSchedule(initial=6, generations=1, population=5, elites=3)
    straight = search_probe(closeness, 10, 3, schedule=short, seed=2, progress=False)
    read = search_probe(lambda p: 0.0, 10, 3, schedule=short, seed=2, checkpoint=ckpt, progress=False)
    assert torch.equal(read.probe.actions, straight.probe.actions) and read.history == straight.history


@pytest.mark.parametrize("change", [dict(initial=7), dict(population=4), dict(elites=2), dict(mutation_std=0.3)])
def test_resuming_with_other_settings_is_refused(tmp_path, change):
    ckpt = tmp_path / "search.pt"
    base = dict(initial=6, generations=1, population=5, elites=3)
    search_probe(closeness, 10, 3, schedule=SearchSchedule(**base), checkpoint=ckpt, progress=False)
    with pytest.raises(ValueError, match=f"search.{next(iter(change))}"):
        search_probe(closeness, 10, 3, schedule=SearchSchedule(**{**base, **change}), checkpoint=ckpt, progress=False)
    with pytest.raises(ValueError, match="search.seed"):
        search_probe(closeness, 10, 3, schedule=SearchSchedule(**base), seed=5, checkpoint=ckpt, progress=False)


def test_checkpoint_of_another_shape_is_refused(tmp_path):
    ckpt = tmp_path / "search.pt"
    search_probe(closeness, 10, 3, schedule=SearchSchedule(initial=2, generations=0, elites=1), checkpoint=ckpt,
                 progress=False)
    with pytest.raises(ValueError, match="shape"):
        search_probe(lambda p: 0.0, 10, 4, schedule=SearchSchedule(initial=2, generations=0, elites=1), checkpoint=ckpt,
                     progress=False)


@pytest.mark.parametrize("field, value", [("initial", 0), ("generations", -1), ("population", 0), ("elites", 0),
                                          ("elites", 99), ("mutation_std", 0.0), ("initial", 2.5)])
def test_bad_schedule_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"search.{field}"):
        SearchSchedule(**{field: value})


def test_open_loop_sequence_plays_its_steps():
    from tensordict import TensorDict

    from intersad import keys

    probe = OpenLoopSequence(TARGET)
    td = TensorDict({keys.STEP_COUNT: torch.tensor([[0], [9], [4]])}, batch_size=[3])
    assert torch.equal(probe(td)[keys.ACTION], TARGET[[0, 9, 4]])
    with pytest.raises(IndexError, match="step_count"):
        probe(TensorDict({keys.STEP_COUNT: torch.tensor([[10]])}, batch_size=[1]))
    with pytest.raises(ValueError, match="T, action_dim"):
        OpenLoopSequence(torch.zeros(10))


def test_validators_pick_the_finalist_that_holds_up_not_the_lucky_best():
    """A score that only the search's own objective gives (a lucky draw) loses to the finalists' mean."""
    lucky = torch.rand(6, 10, 3, generator=torch.Generator().manual_seed(4))[0] * 2 - 1  # the first initial draw

    def is_lucky(probe):
        return torch.equal(probe.actions, lucky)

    def objective(probe):
        return closeness(probe) + (100.0 if is_lucky(probe) else 0.0)

    calls = []

    def validator(probe):
        calls.append(probe.actions)
        return closeness(probe) - (1000.0 if is_lucky(probe) else 0.0)

    schedule = SearchSchedule(initial=6, generations=2, population=5, elites=3, finalists=3)
    plain = search_probe(objective, 10, 3, schedule=schedule, seed=4, progress=False)
    assert is_lucky(plain.probe) and is_lucky(plain.rs_selected)  # the objective alone keeps the fluke
    checked = search_probe(objective, 10, 3, schedule=schedule, validators=[validator, validator], seed=4,
                           progress=False)
    assert not is_lucky(checked.probe) and not is_lucky(checked.rs_selected)
    assert checked.history == plain.history  # the search itself is the same
    assert checked.score == pytest.approx(closeness(checked.probe))  # mean of the objective's and validators'
    # the finalists: the 3 best of all and the 3 best of the initial draw, each scored once per validator
    assert len(calls) % 2 == 0 and 3 <= len(calls) // 2 <= 6
    off = search_probe(objective, 10, 3, schedule=SearchSchedule(initial=6, generations=2, population=5, elites=3,
                                                                 finalists=0),
                       validators=[validator], seed=4, progress=False)
    assert is_lucky(off.probe)  # finalists=0: validators unused
