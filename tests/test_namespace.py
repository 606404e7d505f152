"""The public namespace: the core at the top, the peripheral APIs in sub-namespaces
(`flowjax.io`, `flowjax.render`, `flowjax.viz`, `flowjax.parallel`), every name in one
place, and the names renamed or moved in this release still working, with a warning that
gives the new path (see docs/changelog.md)."""

import types

import pytest

import flowjax

SUBMODULES = (flowjax.io, flowjax.parallel, flowjax.render, flowjax.viz)
# The top level holds the core a reader learns first; a new name there should be one
# (120 until the frame-by-frame `ParticleStepper` and its `ParticleState` joined the
# advection core).
MAX_TOP_LEVEL = 122


def _public(module) -> list[str]:
    return [n for n in dir(module) if not n.startswith("_")]


def _exported(module) -> list[str]:
    """The names a module re-exports: its public attributes other than modules."""
    return [n for n in _public(module) if not isinstance(getattr(module, n), types.ModuleType)]


def test_every_public_name_resolves():
    public = _public(flowjax)
    assert 80 < len(public) <= MAX_TOP_LEVEL, len(public)
    for name in public:
        assert getattr(flowjax, name) is not None, name


@pytest.mark.parametrize("module", SUBMODULES, ids=lambda m: m.__name__)
def test_every_sub_namespace_name_resolves(module):
    assert module.__doc__
    assert getattr(flowjax, module.__name__.removeprefix("flowjax.")) is module
    names = _exported(module)
    assert names
    for name in names:
        obj = getattr(module, name)
        assert obj is not None, name
        # Re-exported from a private module, never defined in the facade itself.
        assert obj.__module__.startswith("flowjax._"), (name, obj.__module__)


def test_no_name_is_exported_from_two_places():
    where = {}
    for module in (flowjax, *SUBMODULES):
        for name in _exported(module):
            obj = getattr(module, name)
            # Objects, not names: an alias under another name counts as well.
            key = ("obj", id(obj)) if callable(obj) else ("name", name)
            assert key not in where, f"{module.__name__}.{name} is also {where[key]}"
            where[key] = f"{module.__name__}.{name}"


def test_every_moved_name_warns_and_resolves_to_the_same_object():
    moved = {n: f"{m}.{n}" for m, names in flowjax._MOVED.items() for n in names}
    # Every name of a sub-namespace was a top-level name before, except `write_figure`
    # (the old `save_figure`) and the names new in the sub-namespaces.
    in_submodules = {
        f"{m.__name__.removeprefix('flowjax.')}.{n}" for m in SUBMODULES for n in _exported(m)
    }
    new = {"viz.write_figure", "parallel.gather", "io.write_vdb", "io.write_velocity_vdb"}
    assert set(moved.values()) | new == in_submodules
    assert moved.items() <= flowjax._RENAMED.items()
    for old, new in moved.items():
        _check_renamed(old, new)


@pytest.mark.parametrize(
    "old, new",
    [
        ("particle_mesh", "parallel.device_mesh"),
        ("TargetError", "TargetReport"),
        ("save_figure", "viz.write_figure"),
    ],
)
def test_renamed_names_warn_and_still_work(old, new):
    _check_renamed(old, new)


def _check_renamed(old, new):
    with pytest.warns(
        DeprecationWarning,
        match=f"flowjax.{old} is now flowjax.{new}; the old name goes in the next release",
    ):
        got = getattr(flowjax, old)
    want = flowjax
    for part in new.split("."):
        want = getattr(want, part)
    assert got is want
    assert old not in dir(flowjax)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        flowjax.not_a_name  # noqa: B018
