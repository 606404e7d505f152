"""The test tiers: a cross product runs a covering subset by default and the rest as `slow`."""

import itertools

import pytest

from .helpers import _covering, parametrize, product


def _marks(decorator) -> list[bool]:
    """For each case of a `pytest.mark.parametrize` decorator: whether it is marked slow."""
    _, params = decorator.mark.args
    return [any(m.name == "slow" for m in p.marks) for p in params]


@pytest.mark.parametrize("lengths", [(2,), (2, 3), (2, 6, 2), (3, 3, 3), (4, 1, 2, 5)])
def test_covering_has_every_value_and_is_as_small_as_the_longest_axis(lengths):
    rows = list(itertools.product(*[range(n) for n in lengths]))
    keep = _covering(rows)
    for axis, n in enumerate(lengths):
        assert {rows[k][axis] for k in keep} == set(range(n))
    assert len(keep) == max(lengths)


def test_product_marks_all_but_the_covering_subset_slow():
    slow = _marks(product(dim=[2, 3], kind=["a", "b", "c"], flag=[False, True]))
    assert len(slow) == 12 and slow.count(False) == 3


def test_parametrize_keeps_the_named_defaults():
    slow = _marks(parametrize("method", ["euler", "rk4", "tsit5"], default=["rk4"]))
    assert slow == [True, False, True]
    slow = _marks(parametrize("a,b", [(1, 2), (3, 4)], default=[(3, 4)]))
    assert slow == [True, False]
    with pytest.raises(ValueError, match="`default`"):
        parametrize("method", ["euler", "rk4"], default=["heun"])


def test_unhashable_values_are_compared_by_repr():
    slow = _marks(product(f=[[1.0, 2.0], [3.0]], g=[{"a": 1}, {"a": 2}]))
    assert slow.count(False) == 2
