"""Questionnaire scoring against hand-computed values, validation, and the pygame form."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest

from carp_bench.human.questionnaires import (ALL_ITEMS, LIKELIHOOD_ITEM, SCORE_RANGES,
                                             SUS_ITEMS, TLX_ITEMS, QuestionnaireForm, ScriptedAnswers, ask,
                                             plausible_answers, raw_tlx, score_answers,
                                             sus_score, validate_answers)

TLX = {"tlx_mental": 12, "tlx_physical": 3, "tlx_temporal": 9, "tlx_performance": 6,
       "tlx_effort": 15, "tlx_frustration": 9}


def _sus(values):
    return {f"sus_{i + 1}": v for i, v in enumerate(values)}


def test_item_sets_are_the_standard_ones():
    assert len(TLX_ITEMS) == 6 and all((i.low, i.high) == (0, 20) for i in TLX_ITEMS)
    assert len(SUS_ITEMS) == 10 and all((i.low, i.high) == (1, 5) for i in SUS_ITEMS)
    assert (LIKELIHOOD_ITEM.low, LIKELIHOOD_ITEM.high) == (1, 5)
    assert [i.key for i in ALL_ITEMS][-1] == "likelihood"


def test_raw_tlx_is_the_mean_of_the_six_scales():
    assert raw_tlx(TLX) == pytest.approx((12 + 3 + 9 + 6 + 15 + 9) / 6) == pytest.approx(9.0)
    assert raw_tlx(dict.fromkeys(TLX, 20)) == 20.0


@pytest.mark.parametrize("values,expected", [
    ([4, 2, 5, 1, 4, 2, 5, 1, 4, 2], 85.0),  # odd: 3+4+3+4+3, even: 3+4+3+4+3 -> 34 * 2.5
    ([3] * 10, 50.0),
    ([5, 1] * 5, 100.0),
    ([1, 5] * 5, 0.0),
    ([2, 4, 3, 3, 5, 1, 4, 2, 1, 5], 50.0),  # odd: 1+2+4+3+0 = 10, even: 1+2+4+3+0 = 10
])
def test_sus_follows_brookes_scoring(values, expected):
    assert sus_score(_sus(values)) == expected


def test_score_answers_combines_all():
    answers = {**TLX, **_sus([4, 2, 5, 1, 4, 2, 5, 1, 4, 2]), "likelihood": 4}
    assert score_answers(answers) == {"tlx_raw": 9.0, "tlx_raw_100": 45.0, "sus": 85.0,
                                      "likelihood": 4}


def test_the_score_ranges_are_the_scores_least_and_greatest():
    """The ranges a study's CSV is checked against (``SCORE_RANGES``) are what the
    scoring gives for the least and the greatest answers."""
    least = {**dict.fromkeys(TLX, 0), **_sus([1, 5] * 5), "likelihood": 1}
    greatest = {**dict.fromkeys(TLX, 20), **_sus([5, 1] * 5), "likelihood": 5}
    low, high = score_answers(least), score_answers(greatest)
    assert {k: (low[k], high[k]) for k in SCORE_RANGES} == SCORE_RANGES


@pytest.mark.parametrize("key,value,allowed", [
    ("tlx_effort", 21, r"\[0, 20\]"), ("tlx_mental", -1, r"\[0, 20\]"),
    ("sus_3", 6, r"\[1, 5\]"), ("sus_3", 0, r"\[1, 5\]"), ("likelihood", 2.5, r"\[1, 5\]"),
    ("likelihood", True, r"\[1, 5\]")])
def test_out_of_range_answers_name_the_item_and_the_range(key, value, allowed):
    answers = {**TLX, **_sus([3] * 10), "likelihood": 3, key: value}
    with pytest.raises(ValueError, match=rf"answers\['{key}'\]={value!r} is invalid; allowed: an int in {allowed}"):
        score_answers(answers)


def test_missing_and_unknown_items_are_errors():
    with pytest.raises(ValueError, match=r"answers\['likelihood'\] is missing"):
        score_answers({**TLX, **_sus([3] * 10)})
    with pytest.raises(ValueError, match=r"unknown items \['tlx_fun'\]"):
        score_answers({**TLX, **_sus([3] * 10), "likelihood": 3, "tlx_fun": 1})
    with pytest.raises(ValueError, match="is invalid"):
        ScriptedAnswers({**TLX, **_sus([3] * 10), "likelihood": 9})


def test_the_form_records_what_the_keys_say():
    pytest.importorskip("pygame")
    from carp_bench.human.view import open_window

    surface = open_window(headless=True)
    wanted = {**plausible_answers(3), "comments": "jumpy advice"}
    got = ask(surface, answerer=ScriptedAnswers(wanted), fps=0)
    assert got == validate_answers(wanted)


def test_form_keys_mouse_and_back():
    pygame = pytest.importorskip("pygame")
    pygame.display.init()
    form = QuestionnaireForm(TLX_ITEMS[:2] + (LIKELIHOOD_ITEM,), comments=False)

    def key(k):
        form.handle(pygame.event.Event(pygame.KEYDOWN, key=k))

    key(pygame.K_RETURN)  # nothing chosen yet: no answer, no progress
    assert form.index == 0
    key(pygame.K_RIGHT)  # first press: mid-scale
    assert form.selection == 10
    key(pygame.K_RIGHT)
    key(pygame.K_RETURN)
    x = form.tick_x(TLX_ITEMS[1], 4)
    form.handle(pygame.event.Event(pygame.MOUSEBUTTONDOWN, pos=(x + 3, form.SCALE_Y + 5), button=1))
    assert form.selection == 4
    key(pygame.K_RETURN)
    key(pygame.K_BACKSPACE)  # back to the second item, its answer shown
    assert form.index == 1 and form.selection == 4
    key(pygame.K_END)
    key(pygame.K_RETURN)
    key(pygame.K_5)
    key(pygame.K_RETURN)
    assert form.done and form.answers == {"tlx_mental": 11, "tlx_physical": 20, "likelihood": 5}
