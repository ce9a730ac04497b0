"""The shared checks of outside values: each bound, open and closed, each kind, and the caller's error class."""

import math

import pytest

from defocus_common import validate
from defocus_common.errors import InputError


class DocumentError(InputError):
    pass


@pytest.mark.parametrize(
    ("value", "bounds", "message"),
    [
        (0.0, {"minimum": 0.0, "open_min": True}, "x must be a finite number > 0, got 0.0"),
        (math.inf, {"minimum": 0.0, "open_min": True}, "x must be a finite number > 0, got inf"),
        (math.nan, {}, "x must be a finite number, got nan"),
        (True, {}, "x must be a finite number, got True"),
        ("3", {}, "x must be a finite number, got '3'"),
        (2.0, {"minimum": 0, "maximum": 2, "open_max": True}, "x must be a number in [0, 2), got 2.0"),
        (-1, {"minimum": 0, "maximum": 1, "open_min": True, "open_max": True, "unit": "m"},
         "x must be a number in (0, 1) m, got -1"),
        (5.0, {"maximum": 4}, "x must be a finite number ≤ 4, got 5.0"),
        (2.5, {"minimum": 1, "integer": True}, "x must be an integer ≥ 1, got 2.5"),
        (0, {"minimum": 1, "maximum": 10, "integer": True}, "x must be an integer in [1, 10], got 0"),
        (False, {"integer": True}, "x must be an integer, got False"),
    ],
)  # fmt: skip
def test_a_number_out_of_its_bounds_or_of_another_kind_is_named_with_its_bound(value, bounds, message):
    with pytest.raises(DocumentError) as caught:
        validate.number(value, "x", DocumentError, **bounds)
    assert str(caught.value) == message


def test_a_number_inside_its_bounds_comes_back_as_its_kind():
    assert validate.number(2, "x", minimum=0, maximum=2) == 2.0 and isinstance(validate.number(2, "x"), float)
    assert validate.number(1e-9, "x", minimum=0, open_min=True) == 1e-9
    assert validate.number(7, "x", minimum=1, integer=True) == 7 and isinstance(validate.number(7, "x", integer=True),
                                                                                 int)  # fmt: skip
    with pytest.raises(InputError):  # the default error class
        validate.number(-1, "x", minimum=0)


def test_the_other_kinds_name_the_field_and_raise_the_callers_error():
    assert validate.boolean(False, "b", DocumentError) is False
    with pytest.raises(DocumentError, match=r"^b must be true or false, got 1$"):
        validate.boolean(1, "b", DocumentError)
    with pytest.raises(DocumentError, match=r"^s must be a string, got 3$"):
        validate.string(3, "s", DocumentError)
    with pytest.raises(DocumentError, match=r"^m must be an object, got list$"):
        validate.mapping([], "m", DocumentError)
    assert validate.required({"k": None}, "k", "doc.", DocumentError) is None
    with pytest.raises(DocumentError, match=r"^doc\.k is missing$"):
        validate.required({}, "k", "doc.", DocumentError)


def test_positive_finite_tells_a_wrong_type_from_a_wrong_value():
    assert validate.positive_finite("n", 8) == 8.0
    with pytest.raises(TypeError, match="n must be a real number, got str"):
        validate.positive_finite("n", "8")
    with pytest.raises(InputError, match=r"n must be a finite number > 0, got -8.0"):
        validate.positive_finite("n", -8)


def test_bounds_read_as_intervals_or_comparisons():
    assert validate.bounds_text(0, 1, open_min=True) == "in (0, 1]"
    assert validate.bounds_text(minimum=1) == "≥ 1" and validate.bounds_text(maximum=3, open_max=True) == "< 3"
    assert validate.bounds_text() == ""
