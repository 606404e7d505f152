"""The public namespace: every name it lists resolves, and the names renamed in this
release still work, with a warning that gives the new name (see docs/changelog.md)."""

import pytest

import flowjax


def test_every_public_name_resolves():
    public = [n for n in dir(flowjax) if not n.startswith("_")]
    assert len(public) > 100
    for name in public:
        assert getattr(flowjax, name) is not None, name


@pytest.mark.parametrize(
    "old, new", [("particle_mesh", "device_mesh"), ("TargetError", "TargetReport")]
)
def test_renamed_names_warn_and_still_work(old, new):
    with pytest.warns(DeprecationWarning, match=f"flowjax.{old} is now flowjax.{new}"):
        got = getattr(flowjax, old)
    assert got is getattr(flowjax, new)
    assert old not in dir(flowjax)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        flowjax.not_a_name  # noqa: B018
