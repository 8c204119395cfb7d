"""The shared argument checks of emgps_casadi.errors."""

import numpy as np
import pytest

from emgps_casadi.errors import NumericalError, UsageError, check_nonnegative, check_positive, finite_array


def test_finite_array_returns_the_array():
    a = finite_array("x", [[1, 2], [3, 4]], shape=(2, 2))
    assert a.dtype == float and a.shape == (2, 2)
    np.testing.assert_array_equal(a, [[1.0, 2.0], [3.0, 4.0]])
    assert finite_array("x", np.zeros((5, 2)), shape=(None, 2), ndim=2).shape == (5, 2)
    assert finite_array("k", [1, 2], dtype=None).dtype.kind == "i"
    assert finite_array("s", 3.0, shape=()) == 3.0


@pytest.mark.parametrize(
    "kwargs, value, match",
    [
        ({"shape": (3,)}, [1.0, 2.0], r"^x: must have shape \(3,\), got \(2,\)$"),
        ({"shape": (None, 2)}, np.zeros((4, 3)), r"^x: must have shape \(\*, 2\), got \(4, 3\)$"),
        ({"shape": (2, 2)}, np.zeros(4), r"^x: must have shape \(2, 2\), got \(4,\)$"),
        ({"ndim": 2}, [1.0], r"^x: must have 2 dimensions, got shape \(1,\)$"),
        ({}, [0.0, np.nan], r"^x: must be finite, got NaN or infinite values \(first at index 1\)$"),
        ({}, [[0.0, 1.0], [np.inf, 0.0]], r"^x: must be finite, .*\(first at index \(1, 0\)\)$"),
        ({}, -np.inf, r"^x: must be finite, got -inf$"),
        ({}, "abc", r"^x: expected an array of numbers, got 'abc'$"),
        ({}, [1.0, [2.0, 3.0]], r"^x: expected an array of numbers"),
        ({}, [1.0, None], r"^x: must be finite"),  # None converts to NaN
        ({"dtype": None}, ["a", "b"], r"^x: expected an array of numbers, got dtype <U1$"),
    ],
)
def test_finite_array_refuses(kwargs, value, match):
    with pytest.raises(UsageError, match=match):
        finite_array("x", value, **kwargs)


def test_finite_array_raises_the_chosen_error():
    with pytest.raises(NumericalError, match="^y: must be finite"):
        finite_array("y", [np.nan], error=NumericalError)


@pytest.mark.parametrize("value", [1, 0.5, np.float32(2.0), np.int64(3)])
def test_check_positive_passes(value):
    assert check_positive("v", value) == value
    assert check_nonnegative("v", value) == value


def test_checks_refuse_none_unless_allowed():
    assert check_positive("v", None, allow_none=True) is None
    assert check_nonnegative("v", None, allow_none=True) is None
    with pytest.raises(UsageError, match=r"^v: must be a positive number, got None$"):
        check_positive("v", None)
    with pytest.raises(UsageError, match=r"^v: must be a non-negative number, got None$"):
        check_nonnegative("v", None)


@pytest.mark.parametrize("value", [0, 0.0, -1.0, np.nan, np.inf, True, "1", [1.0], np.array(1.0)])
def test_check_positive_refuses(value):
    with pytest.raises(UsageError, match=r"^v: must be a positive number, got "):
        check_positive("v", value)


@pytest.mark.parametrize("value", [-1e-300, -1, np.nan, np.inf, -np.inf, False, np.bool_(True), "0", 1j])
def test_check_nonnegative_refuses(value):
    with pytest.raises(UsageError, match=r"^v: must be a non-negative number, got "):
        check_nonnegative("v", value)


def test_check_nonnegative_takes_zero_and_the_chosen_error():
    assert check_nonnegative("v", 0) == 0 and check_nonnegative("v", 0.0) == 0.0
    with pytest.raises(NumericalError, match="^v: must be a positive number"):
        check_positive("v", 0.0, error=NumericalError)
