"""A field called outside every trace (a notebook's `field(x)`) runs as one compiled
program per field structure, and a new point or time compiles nothing more; inside a
trace the call is inlined, with the same values."""

import contextlib

import jax
import jax.monitoring
import numpy as np

import flowjax

_COMPILED: list[str] = []


def _listener(event, duration, **kwargs):
    if event.endswith("backend_compile_duration"):
        _COMPILED.append(kwargs.get("fun_name", "?"))


jax.monitoring.register_event_duration_secs_listener(_listener)


@contextlib.contextmanager
def _compiles():
    start = len(_COMPILED)
    seen: list[str] = []
    yield seen
    seen.extend(_COMPILED[start:])


def test_a_top_level_call_is_one_program():
    curve = flowjax.BSpline(np.array([[0, 0, 0], [1, 0, 0], [2, 1, 0], [3, 1, 1.0]]))
    field = flowjax.SplineFlow(curve, strength=1.5, radius=0.5) + flowjax.Source(
        np.array([0.0, 0.0, 1.0]), 0.3
    )
    with _compiles() as first:
        v = field(np.array([0.5, 0.1, 0.0]), 0.25)
    assert first == ["jit(__call__)"]
    with _compiles() as later:
        w = field([1.5, 0.2, 0.1], 2)  # a list and an integer time: staged, not retraced
    assert later == []
    # The same values as the call inlined in a user's trace, to round-off: that program
    # holds the field as constants, which XLA may fold and fuse otherwise.
    inside = jax.jit(lambda x, t: field(x, t))
    np.testing.assert_allclose(
        np.asarray(v), np.asarray(inside(np.array([0.5, 0.1, 0.0]), 0.25)), rtol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(w), np.asarray(inside(np.array([1.5, 0.2, 0.1]), 2.0)), rtol=1e-6
    )
