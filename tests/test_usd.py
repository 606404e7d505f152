"""USD export, opened again with pxr: time samples, frame rate, axes, ids, meshes, camera."""

import sys

import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402


def particles(T=4, N=5):
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(T, N, 3))
    vel = rng.normal(size=(T, N, 3))
    alive = np.ones((T, N), bool)
    alive[0, 3:] = False  # two particles are released after frame 0
    alive[3, 0] = False  # and one expires
    ids = np.broadcast_to(np.arange(N) + 100, (T, N))
    return pos, vel, alive, ids


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_points_time_samples_fps_axes_and_ids(tmp_path, suffix):
    pos, vel, alive, ids = particles()
    path = flowjax.io.write_usd(
        tmp_path / f"p{suffix}",
        fps=24,
        points=pos,
        velocities=vel,
        ids=ids,
        alive=alive,
        widths=0.05,
        meters_per_unit=0.01,
    )
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == 24 and stage.GetFramesPerSecond() == 24
    assert stage.GetStartTimeCode() == 1 and stage.GetEndTimeCode() == 4
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.01)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/particles"))
    assert pts.GetPointsAttr().GetTimeSamples() == [1.0, 2.0, 3.0, 4.0]
    for k in range(4):
        tc = Usd.TimeCode(1 + k)
        sel = alive[k]
        np.testing.assert_allclose(
            np.asarray(pts.GetPointsAttr().Get(tc)), pos[k][sel], rtol=1e-6, atol=1e-6
        )
        np.testing.assert_allclose(
            np.asarray(pts.GetVelocitiesAttr().Get(tc)), vel[k][sel], rtol=1e-6, atol=1e-6
        )
        assert list(pts.GetIdsAttr().Get(tc)) == list(ids[k][sel])
        # ...and as the int primvar `id` (what Blender imports as the `id` attribute).
        id_var = UsdGeom.PrimvarsAPI(pts).GetPrimvar("id")
        assert id_var.GetTypeName() == Sdf.ValueTypeNames.IntArray
        assert id_var.GetInterpolation() == UsdGeom.Tokens.vertex
        assert list(id_var.Get(tc)) == list(ids[k][sel])
        np.testing.assert_allclose(np.asarray(pts.GetWidthsAttr().Get(tc)), 0.05)
        lo, hi = np.asarray(pts.GetExtentAttr().Get(tc))
        np.testing.assert_allclose(lo, pos[k][sel].min(0) - 0.025, atol=1e-5)
        np.testing.assert_allclose(hi, pos[k][sel].max(0) + 0.025, atol=1e-5)
    assert len(pts.GetPointsAttr().Get(Usd.TimeCode(1))) == 3  # varying point counts
    assert pts.GetWidthsInterpolation() == UsdGeom.Tokens.vertex


def test_y_up_rotates_positions_and_velocities(tmp_path):
    pos, vel, alive, ids = particles()
    path = flowjax.io.write_usd(
        tmp_path / "y.usda", fps=30, points=pos, velocities=vel, up_axis="Y", start_frame=0
    )
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == 3
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/particles"))
    got = np.asarray(pts.GetPointsAttr().Get(Usd.TimeCode(2)))
    # Z-up (x, y, z) is Y-up (x, z, -y): the height stays the height.
    want = np.stack([pos[2, :, 0], pos[2, :, 2], -pos[2, :, 1]], -1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    gv = np.asarray(pts.GetVelocitiesAttr().Get(Usd.TimeCode(2)))
    np.testing.assert_allclose(gv[:, 1], vel[2, :, 2], rtol=1e-6, atol=1e-6)


def test_mesh_and_camera(tmp_path):
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    frames = np.stack([verts + [0.1 * k, 0, 0] for k in range(3)])
    mesh = flowjax.Mesh(jnp.asarray(frames), jnp.asarray(faces))
    cam = flowjax.render.Camera(
        [3, -4, 2], [0, 0, 0.5], [0, 0, 1], fov=35, width=640, height=360, near=0.1, far=50
    )
    path = flowjax.io.write_usd(tmp_path / "m.usda", fps=12, meshes={"tet": mesh}, camera=cam)
    stage = Usd.Stage.Open(str(path))
    m = UsdGeom.Mesh(stage.GetPrimAtPath("/World/meshes/tet"))
    assert m.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert m.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
    assert list(m.GetFaceVertexCountsAttr().Get()) == [3] * 4
    assert list(m.GetFaceVertexIndicesAttr().Get()) == faces.reshape(-1).tolist()
    assert m.GetPointsAttr().GetTimeSamples() == [1.0, 2.0, 3.0]
    np.testing.assert_allclose(
        np.asarray(m.GetPointsAttr().Get(Usd.TimeCode(3))), frames[2], atol=1e-6
    )
    ucam = UsdGeom.Camera(stage.GetPrimAtPath("/World/camera"))
    gf = ucam.GetCamera(Usd.TimeCode.Default())
    # The vertical field of view and the eye position come back.
    assert gf.GetFieldOfView(gf.FOVVertical) == pytest.approx(35.0, rel=1e-5)
    # Lens values are in tenths of a scene unit (here metres): a 36 mm aperture is 0.36,
    # and the focal length that gives 35 degrees over the 20.25 mm vertical aperture.
    focal_mm = (36.0 * 360 / 640 / 2) / np.tan(np.deg2rad(35.0) / 2)
    assert ucam.GetHorizontalApertureAttr().Get() == pytest.approx(0.36, rel=1e-6)
    assert ucam.GetFocalLengthAttr().Get() == pytest.approx(focal_mm / 100, rel=1e-6)
    # In centimetre units a tenth of a unit is a millimetre: the values are in mm.
    cm = flowjax.io.write_usd(
        tmp_path / "cm.usda", fps=12, meshes={"tet": mesh}, camera=cam, meters_per_unit=0.01
    )
    cm_stage = Usd.Stage.Open(str(cm))
    ccam = UsdGeom.Camera(cm_stage.GetPrimAtPath("/World/camera"))
    assert ccam.GetHorizontalApertureAttr().Get() == pytest.approx(36.0, rel=1e-6)
    assert ccam.GetFocalLengthAttr().Get() == pytest.approx(focal_mm, rel=1e-6)
    xf = np.asarray(UsdGeom.Xformable(ucam).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    np.testing.assert_allclose(xf[3, :3], [3, -4, 2], atol=1e-6)
    # The camera looks down its local -z: towards the target.
    look = -xf[2, :3]
    want = np.array([-3, 4, -1.5]) / np.linalg.norm([-3, 4, -1.5])
    np.testing.assert_allclose(look, want, atol=1e-6)
    assert tuple(ucam.GetClippingRangeAttr().Get()) == pytest.approx((0.1, 50.0))


def test_errors(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="`fps`"):
        flowjax.io.write_usd(tmp_path / "a.usda", fps=0, points=np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="suffix|end in"):
        flowjax.io.write_usd(tmp_path / "a.abc", fps=24, points=np.zeros((1, 2, 3)))
    with pytest.raises(ValueError, match="`ids` must fit in 32 bits"):
        flowjax.io.write_usd(
            tmp_path / "a.usda", fps=24, points=np.zeros((1, 2, 3)), ids=[0, 2**31]
        )
    with pytest.raises(ValueError, match="`up_axis`"):
        flowjax.io.write_usd(tmp_path / "a.usda", fps=24, points=np.zeros((1, 2, 3)), up_axis="X")
    blocker = tmp_path / "f"
    blocker.write_text("")
    with pytest.raises(ValueError, match="cannot write"):
        flowjax.io.write_usd(blocker / "a.usda", fps=24, points=np.zeros((1, 2, 3)))
    monkeypatch.setitem(sys.modules, "pxr", None)
    with pytest.raises(ImportError, match=r"flowjax-design\[usd\]"):
        flowjax.io.write_usd(tmp_path / "a.usda", fps=24, points=np.zeros((1, 2, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]
