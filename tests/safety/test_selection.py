"""The active selection: immutable, versioned, bounded jogs."""

from __future__ import annotations

import pytest

from rtctl.protocol.language import CommandLanguage
from safety.selection import ActiveSelection, SelectionError

LANG = CommandLanguage()


def _apply(sel, text, max_jog_mm=2.0):
    return sel.apply(LANG.parse(text), n_depths=9, jog_step_mm=1.0, max_jog_offset_mm=max_jog_mm)


def test_versions_and_immutability():
    s0 = ActiveSelection()
    s1 = _apply(s0, "AA3")
    assert (s0.target, s1.target, s1.hole, s1.version) == (None, "AA3", "AA", 1)
    with pytest.raises(AttributeError):
        s1.depth = 4  # frozen


def test_offset_kept_on_same_path_reset_on_new_hole():
    s = _apply(_apply(ActiveSelection(), "AA3"), "left")
    assert s.jog_offset_mm == (-1.0, 0.0, 0.0)
    assert _apply(s, "AA5").jog_offset_mm == (-1.0, 0.0, 0.0)
    assert _apply(s, "BA5").jog_offset_mm == (0.0, 0.0, 0.0)
    assert _apply(s, "down").jog_offset_mm == (-1.0, -1.0, 0.0)


def test_cancel_clears_target_keeps_display():
    s = _apply(_apply(ActiveSelection(), "AA3"), "hide path")
    c = _apply(s, "cancel")
    assert (c.target, c.path_visible, c.jog_offset_mm, c.version) == (
        None,
        False,
        (0.0, 0.0, 0.0),
        s.version + 1,
    )


@pytest.mark.parametrize(
    "start,text,code",
    [
        (None, "next", "no_target"),
        ("AA9", "next", "no_next_target"),
        ("AA1", "back", "no_previous_target"),
        (None, "go", "not_a_display_command"),
    ],
)
def test_refusals(start, text, code):
    s = ActiveSelection() if start is None else _apply(ActiveSelection(), start)
    with pytest.raises(SelectionError) as err:
        _apply(s, text)
    assert err.value.code == code


def test_jog_limit_per_axis():
    s = _apply(_apply(_apply(ActiveSelection(), "AA3"), "up"), "up")
    with pytest.raises(SelectionError) as err:
        _apply(s, "up")
    assert err.value.code == "jog_limit" and "2.0 mm" in str(err.value)
    assert _apply(s, "right").jog_offset_mm == (1.0, 2.0, 0.0)
