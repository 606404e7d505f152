"""The preview renderer against independent references: an OpenGL-style look-at and
projection matrix for where points land, analytic areas, Lambert's cosine law and the
algebra of alpha compositing."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import flowjax

from .helpers import parametrize, product


@eqx.filter_jit
def _project(camera, points):
    # Compiled once per camera kind and number of points (eagerly, every operation of the
    # projection is compiled on its own).
    return camera.project(points)


def _f32(a) -> jnp.ndarray:
    # Made float32 in NumPy: converting a float64 array on the device compiles a program.
    return jnp.asarray(np.asarray(a, np.float32))


def _alpha(img) -> np.ndarray:
    # The checks read the images as NumPy: indexing a JAX array outside `jit` compiles a
    # small program per operation and image shape.
    return np.asarray(img.rgba)[..., 3]


# The small scenes below share one image size (not square, so that the aspect ratio is
# exercised), and the splat tests one number of particles (padding with dead ones): one
# compiled program per compositing mode, and per kind of mesh, draws all of them.
W, H = 160, 100
N_SPLAT = 4


def _padded(values, fill) -> np.ndarray:
    """Per-particle `values` padded to N_SPLAT rows with `fill`."""
    values = np.asarray(values, np.float32)
    pad = np.full((N_SPLAT - len(values), *values.shape[1:]), fill, np.float32)
    return np.concatenate([values, pad])


# Every mesh below has the four random triangles' shape, 12 vertices and 4 faces (the
# smaller ones padded with spare vertices and with degenerate faces, of zero area, which
# the rasterizer skips): its set-up outside the compiled kernel runs eagerly, one small
# program per operation and shape, so one mesh shape compiles it once for all of them.
N_VERTICES, N_FACES = 12, 4


def _mesh(vertices, faces) -> flowjax.Mesh:
    """A mesh of `vertices` and `faces` padded to N_VERTICES and N_FACES."""
    v = np.zeros((N_VERTICES, 3), np.float32)
    v[: len(vertices)] = vertices
    f = np.full((N_FACES, 3), N_VERTICES - 1, np.int32)
    f[: len(faces)] = faces
    return flowjax.Mesh(jnp.asarray(v), jnp.asarray(f))


def _alive(n: int) -> jnp.ndarray:
    """The first `n` of N_SPLAT particles alive, the padding dead."""
    return jnp.asarray(np.arange(N_SPLAT) < n)


def _one_point(cam, p, color, **kw):
    """A tiny half-opaque splat of one point `p` (padded to N_SPLAT particles)."""
    padded = jnp.asarray(_padded([p], 0.0))
    return flowjax.render.splat_particles(
        cam, padded, color, alive=_alive(1), radius=1e-6, opacity=0.5, **kw
    )


def gl_project(eye, target, up, fov, width, height, points):
    """Pixel coordinates and eye-space depth through gluLookAt and gluPerspective."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = s, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    near, far = 0.1, 100.0
    g = 1.0 / np.tan(np.deg2rad(fov) / 2)
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = g * height / width, g
    proj[2, 2], proj[2, 3] = (far + near) / (near - far), 2 * far * near / (near - far)
    proj[3, 2] = -1.0
    ph = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    eye_space = ph @ view.T
    clip = eye_space @ proj.T
    ndc = clip[:, :3] / clip[:, 3:]
    x = (ndc[:, 0] + 1) / 2 * width
    y = (1 - ndc[:, 1]) / 2 * height
    return np.stack([x, y], axis=1), -eye_space[:, 2]


def gl_unproject(eye, target, up, fov, width, height, xy, depth):
    """The world point at pixel coordinates `xy` and eye-space depth `depth`."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    g = 1.0 / np.tan(np.deg2rad(fov) / 2)
    ndc_x = xy[0] / width * 2 - 1
    ndc_y = 1 - xy[1] / height * 2
    a = ndc_x * depth / (g * height / width)
    b = ndc_y * depth / g
    return eye + a * s + b * u + depth * f


CAMERAS = [
    dict(position=[0.0, -5.0, 0.0], target=[0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0], fov=40.0),
    dict(position=[3.0, -4.0, 2.5], target=[0.2, 0.5, -0.3], up=[0.0, 0.0, 1.0], fov=65.0),
    dict(position=[-2.0, 1.0, 6.0], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.2], fov=25.0),
]


@pytest.mark.parametrize("spec", CAMERAS)
def test_project_matches_opengl_matrices(spec):
    cam = flowjax.render.Camera(**spec, width=320, height=200, near=0.1, far=100.0)
    rng = np.random.default_rng(0)
    pts = np.asarray(spec["target"]) + rng.normal(size=(50, 3))
    xy, depth = _project(cam, _f32(pts))
    want_xy, want_depth = gl_project(
        np.asarray(spec["position"], float), spec["target"], spec["up"], spec["fov"], 320, 200, pts
    )
    np.testing.assert_allclose(np.asarray(xy), want_xy, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(np.asarray(depth), want_depth, rtol=1e-5)


# Covering: each camera and each compositing mode at least once by default (the
# projection is the camera's, the pixel's value the mode's), every pair in the slow suite.
@product(composite=["weighted", "depth"], spec=CAMERAS)
def test_point_lands_at_the_analytic_pixel_with_its_depth(spec, composite):
    w, h = W, H
    cam = flowjax.render.Camera(**spec, width=w, height=h, near=0.1, far=100.0)
    eye = np.asarray(spec["position"], float)
    for row, col, d in [(37, 101, 4.0), (5, 3, 7.5), (80, 150, 2.25)]:
        p = gl_unproject(
            eye, spec["target"], spec["up"], spec["fov"], w, h, (col + 0.5, row + 0.5), d
        )
        img = _one_point(cam, p, (1.0, 0.5, 0.25), composite=composite)
        alpha, depth = _alpha(img), np.asarray(img.depth)
        assert np.unravel_index(np.argmax(alpha), alpha.shape) == (row, col)
        # At the pixel centre the gaussian weight is 1: alpha is the opacity.
        np.testing.assert_allclose(alpha[row, col], 0.5, rtol=1e-5)
        np.testing.assert_allclose(
            np.asarray(img.rgba)[row, col, :3], [0.5, 0.25, 0.125], rtol=1e-5
        )
        np.testing.assert_allclose(depth[row, col], d, rtol=1e-5)
        # The coverage is symmetric about the point.
        ys, xs = np.mgrid[:h, :w]
        centroid = (np.sum(alpha * (xs + 0.5)), np.sum(alpha * (ys + 0.5))) / alpha.sum()
        np.testing.assert_allclose(centroid, (col + 0.5, row + 0.5), atol=1e-4)
        # Empty pixels hold the far distance.
        assert depth[0 if row else h - 1, 0 if col > 10 else w - 1] == 100.0


def test_orthographic_projection_is_parallel():
    cam = flowjax.render.Camera(
        [0, -10, 0],
        [0, 0, 0],
        [0, 0, 1],
        width=200,
        height=100,
        projection="orthographic",
        ortho_height=4.0,
    )
    # Scale: 100 pixels / 4 units; depth does not change where a point lands.
    pts = jnp.asarray([[1.0, 0.0, 0.5], [1.0, 3.0, 0.5], [-2.0, -5.0, -1.0]])
    xy, depth = _project(cam, pts)
    np.testing.assert_allclose(np.asarray(xy), [[125, 37.5], [125, 37.5], [50, 75]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(depth), [10, 13, 5], rtol=1e-6)


def shoelace(xy):
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


# Four random triangles, one in each quadrant of the view so that no two overlap on the
# image, drawn as one mesh (one compiled program, not one per triangle's window) in
# colours that tell them apart. The image is large enough that each covers a few hundred
# to a thousand pixels, so the boundary allowance below (which grows as the side, not the
# area) is a small fraction of its area; four times as many pixels only cost the
# rasterizer more time.
QUADRANTS = np.array([[-1.0, 0, -0.8], [1.0, 0, -0.8], [-1.0, 0, 0.8], [1.0, 0, 0.8]])
FACE_COLOURS = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1.0, 0]])


# The default suite checks the coverage of random triangles in perspective; the exact
# coverage of an orthographic view is checked there by test_quad_of_two_triangles_has_no_holes
# (and where its points land by test_orthographic_projection_is_parallel), the slow suite
# checks random triangles in it too.
@parametrize("projection", ["perspective", "orthographic"], default=["perspective"])
def test_triangle_coverage_matches_the_analytic_area(projection):
    cam = flowjax.render.Camera(
        [0.3, -6, 0.2],
        [0, 0, 0],
        [0, 0, 1],
        fov=45,
        width=400,
        height=300,
        projection=projection,
        ortho_height=3.0,
    )
    rng = np.random.default_rng(1)
    tris = rng.uniform(-0.65, 0.65, size=(4, 3, 3)) + QUADRANTS[:, None]
    mesh = _mesh(tris.reshape(12, 3), np.arange(12).reshape(4, 3))
    img = flowjax.render.rasterize_mesh(cam, mesh, FACE_COLOURS, ambient=1.0)
    rgba = np.asarray(img.rgba)
    xy_all, _ = _project(cam, _f32(tris))
    counts = []
    for tri_xy, colour in zip(np.asarray(xy_all, float), FACE_COLOURS):
        area = shoelace(tri_xy)
        perimeter = np.sum(np.linalg.norm(tri_xy - np.roll(tri_xy, 1, 0), axis=1))
        count = float(np.sum(np.all(rgba[..., :3] == colour, axis=-1) & (rgba[..., 3] == 1)))
        # Pixel-centre sampling errs by a fraction of the boundary length, not the area.
        assert abs(count - area) <= 0.25 * perimeter + 2, (count, area, perimeter)
        counts.append(count)
    # Every drawn pixel belongs to one of the triangles.
    assert np.sum(rgba[..., 3]) == sum(counts)


def test_quad_of_two_triangles_has_no_holes():
    cam = flowjax.render.Camera(
        [0, -5, 0],
        [0, 0, 0],
        [0, 0, 1],
        width=W,
        height=H,
        projection="orthographic",
        ortho_height=4.0,
    )
    # The square [-1, 1]^2 in x, z: 50 x 50 pixels exactly (25 to a unit), pixel edges on
    # its sides, in the shared image size.
    v = [[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1.0]]
    img = flowjax.render.rasterize_mesh(cam, _mesh(v, [[0, 1, 2], [0, 2, 3]]))
    alpha = _alpha(img)
    assert alpha.sum() == 50 * 50
    assert np.all(alpha[H // 2 - 25 : H // 2 + 25, W // 2 - 25 : W // 2 + 25] == 1)


# `ambient` is a compile-time constant of the rasterizer. The default suite checks the
# mix of an ambient floor and n . l (a wrong n . l or a lost floor both show there); the
# slow suite checks pure Lambert shading, with no floor, too.
@parametrize("ambient", [0.0, 0.25], default=[0.25])
def test_lambert_shading_is_n_dot_l(ambient):
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=W, height=H)
    # Large enough that the rasterizer's window (a power of two of pixels around the
    # largest face) is the tilted-face test's: one compiled program for both.
    tri = np.array([[-2, 0.6, -2], [2, -0.4, -2], [0, 0.2, 2.0]])
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    n /= np.linalg.norm(n)
    if n @ (np.array([0, -5, 0]) - tri.mean(0)) < 0:
        n = -n  # faces the camera
    mesh = _mesh(tri, [[0, 1, 2]])
    albedo = np.array([0.9, 0.6, 0.3])
    # Lit from the front, and from two directions behind the face (where only the floor
    # is left).
    for light in ([0.3, -1.0, 0.5], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]):
        l_unit = np.asarray(light) / np.linalg.norm(light)
        img = flowjax.render.rasterize_mesh(cam, mesh, albedo, light=light, ambient=ambient)
        rgb = np.asarray(img.rgba)[H // 2, W // 2, :3]
        np.testing.assert_allclose(
            rgb, albedo * (ambient + (1 - ambient) * max(n @ l_unit, 0.0)), rtol=1e-5, atol=1e-7
        )


def test_z_buffer_keeps_the_nearest_face_in_any_order():
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=W, height=H)
    # Faces wider than the image: the rasterizer's window is the whole image, as for the
    # wall in test_particles_behind_a_mesh_are_hidden_and_composited_over_it (one compiled
    # program draws both).
    near = [[-2.5, -1, -2.5], [2.5, -1, -2.5], [0, -1, 2.5]]  # depth 4
    far_ = [[-6, 1, -6], [6, 1, -6], [0, 1, 6]]  # depth 6, larger
    v = near + far_
    colors = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 1.0, 0], [0, 1.0, 0]])  # 2 padding
    a = flowjax.render.rasterize_mesh(cam, _mesh(v, [[0, 1, 2], [3, 4, 5]]), colors, ambient=1.0)
    b = flowjax.render.rasterize_mesh(
        cam, _mesh(v, [[3, 4, 5], [0, 1, 2]]), colors[[1, 0, 2, 3]], ambient=1.0
    )
    np.testing.assert_array_equal(np.asarray(a.rgba), np.asarray(b.rgba))
    np.testing.assert_allclose(np.asarray(a.rgba)[H // 2, W // 2], [1, 0, 0, 1])
    depth = np.asarray(a.depth)
    np.testing.assert_allclose(depth[H // 2, W // 2], 4.0, rtol=1e-5)
    # Perspective-correct depth across the far face: a plane at y = 1 has depth 6.
    covered = np.asarray(a.rgba)[..., 2] == 1
    np.testing.assert_allclose(depth[covered], 6.0, rtol=1e-5)


def test_tilted_face_depth_is_perspective_correct():
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=50, width=W, height=H)
    tri = np.array([[-2, -1, -2], [2, 3, -2], [0, 1, 2.0]])  # a plane tilted in depth
    # Shaded as in the Lambert test (shading does not change the depth): the same program.
    img = flowjax.render.rasterize_mesh(
        cam,
        _mesh(tri, [[0, 1, 2]]),
        light=[0.3, -1.0, 0.5],
        ambient=0.25,
    )
    rows, cols = np.nonzero(_alpha(img))
    depth = np.asarray(img.depth)
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    for i, j in list(zip(rows, cols))[::97]:
        # The ray through the pixel centre meets the plane at the analytic depth.
        p1 = gl_unproject(
            np.array([0, -5.0, 0]), [0, 0, 0], [0, 0, 1], 50, W, H, (j + 0.5, i + 0.5), 1.0
        )
        ray = p1 - np.array([0, -5.0, 0])
        s = n @ (tri[0] - np.array([0, -5.0, 0])) / (n @ ray)
        np.testing.assert_allclose(depth[i, j], s, rtol=1e-4)


@product(composite=["weighted", "depth"], kernel=["gaussian", "disc"])
def test_compositing_is_independent_of_particle_order(composite, kernel):
    cam = flowjax.render.Camera([0, -4, 0.5], [0, 0, 0], [0, 0, 1], fov=50, width=96, height=64)
    rng = np.random.default_rng(2)
    n = 3000
    pts = rng.normal(size=(n, 3)) * 0.5
    col = rng.uniform(size=(n, 3))
    perm = rng.permutation(n)
    a = flowjax.render.splat_particles(
        cam, _f32(pts), _f32(col), radius=0.03, kernel=kernel, composite=composite
    )
    b = flowjax.render.splat_particles(
        cam,
        _f32(pts[perm]),
        _f32(col[perm]),
        radius=0.03,
        kernel=kernel,
        composite=composite,
    )
    np.testing.assert_allclose(np.asarray(a.rgba), np.asarray(b.rgba), rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(b.depth))


def test_weighted_alpha_is_one_minus_product_of_transmittances():
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=W, height=H)
    # Two particles on the ray through pixel (20, 40), at depths 3 and 6.
    eye = np.array([0, -5.0, 0])
    p = [gl_unproject(eye, [0, 0, 0], [0, 0, 1], 40, W, H, (40.5, 20.5), d) for d in (3, 6)]
    two = dict(
        positions=jnp.asarray(_padded(p, 0.0)),
        colors=jnp.asarray(_padded([[1.0, 0, 0], [0, 1.0, 0]], 0.0)),
        alive=_alive(2),
        radius=1e-6,
        opacity=jnp.asarray(_padded([0.3, 0.6], 1.0)),
    )
    img = flowjax.render.splat_particles(cam, **two)
    np.testing.assert_allclose(_alpha(img)[20, 40], 1 - 0.7 * 0.4, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(img.depth)[20, 40], 3.0, rtol=1e-5)
    # Colour: the average weighted by alpha * (near / depth)^4, times the alpha.
    w = np.array([0.3 * 3.0**-4, 0.6 * 6.0**-4])
    np.testing.assert_allclose(
        np.asarray(img.rgba)[20, 40, :3],
        (1 - 0.7 * 0.4) * np.array([w[0], w[1], 0]) / w.sum(),
        rtol=1e-4,
    )
    hard = flowjax.render.splat_particles(cam, **two, composite="depth")
    np.testing.assert_allclose(np.asarray(hard.rgba)[20, 40], [0.3, 0, 0, 0.3], rtol=1e-5)


def test_particles_behind_a_mesh_are_hidden_and_composited_over_it():
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=W, height=H)
    # Padded as every mesh here: one compiled program draws this and the z-buffer test's.
    quad = [[-3, 0, -3], [3, 0, -3], [3, 0, 3], [-3, 0, 3.0]]
    wall = flowjax.render.rasterize_mesh(
        cam, _mesh(quad, [[0, 1, 2], [0, 2, 3]]), (0.0, 0.0, 1.0), ambient=1.0
    )
    # Under two pixels across, as the particle in front below: the same splat window, so
    # one compiled program draws both.
    # (Padded to N_SPLAT particles, as the other splats here: their set-up outside the
    # compiled kernel is compiled once per number of particles.)
    behind = flowjax.render.splat_particles(
        cam,
        jnp.asarray(_padded([[0.0, 1.0, 0.0]], 0.0)),
        (1.0, 0, 0),
        alive=_alive(1),
        radius=0.03,
        background=wall,
    )
    np.testing.assert_array_equal(np.asarray(behind.rgba), np.asarray(wall.rgba))
    i, j = H // 2, W // 2
    p = gl_unproject(np.array([0, -5.0, 0]), [0, 0, 0], [0, 0, 1], 40, W, H, (j + 0.5, i + 0.5), 4)
    front = _one_point(cam, p, (1.0, 0, 0), background=wall)
    # Premultiplied "over": 0.5 red + (1 - 0.5) blue, alpha 1, depth of the particle.
    np.testing.assert_allclose(np.asarray(front.rgba)[i, j], [0.5, 0, 0.5, 1], atol=1e-6)
    depth = np.asarray(front.depth)
    np.testing.assert_allclose(depth[i, j], 4.0, rtol=1e-5)
    assert float(depth[2, 2]) == pytest.approx(5.0, rel=1e-4)


def test_dead_and_clipped_particles_are_not_drawn():
    cam = flowjax.render.Camera(
        [0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=W, height=H, near=1.0, far=8.0
    )
    pts = _f32([[0.0, 0, 0], [0, -4.5, 0], [0, 4, 0], [0, -10, 0]])
    alive = jnp.asarray(np.array([False, True, True, True]))
    img = flowjax.render.splat_particles(cam, pts, alive=alive)
    assert float(_alpha(img).sum()) == 0.0  # dead, nearer than near, beyond far, behind


def test_motion_vectors_follow_nukes_convention():
    cam = flowjax.render.Camera([0, -5, 0], [0, 0, 0], [0, 0, 1], fov=40, width=100, height=100)
    f = 50 / np.tan(np.deg2rad(20))
    cur = _f32([[0.0, 0.0, 0.0]])
    nxt = _f32([[0.1, 0.0, 0.2]])  # right and up
    prv = _f32([[-0.1, 0.0, 0.0]])
    # Compiled: eagerly every operation of the projections would be compiled on its own.
    motion_vectors = eqx.filter_jit(flowjax.render.motion_vectors)
    mv = np.asarray(motion_vectors(cam, cur, prv, nxt))[0]
    np.testing.assert_allclose(mv, [f * 0.1 / 5, f * 0.2 / 5, -f * 0.1 / 5, 0.0], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(motion_vectors(cam, cur)), np.zeros((1, 4)))


def test_colours():
    import matplotlib

    # Compiled (one program each, rather than one per eager operation).
    particle_colors = eqx.filter_jit(flowjax.render.particle_colors)
    id_colors = eqx.filter_jit(flowjax.render.id_colors)
    c = np.asarray(particle_colors(_f32([0.0, 1.0, 2.0]), vmin=0.0, vmax=2.0))
    srgb = np.asarray(matplotlib.colormaps["viridis"]([0.0, 1.0])[:, :3])
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(c[[0, 2]], lin, rtol=1e-5, atol=1e-6)
    # (The ids made in NumPy: each eager operation on them would compile a program.)
    ids = np.arange(50, dtype=np.int32)
    a = np.asarray(id_colors(jnp.asarray(ids)))
    # An id's colour does not depend on where it sits: the ids in another order (in the
    # same number of slots, so the same program) give the same colours, reordered.
    np.testing.assert_array_equal(np.asarray(id_colors(jnp.asarray(ids[::-1]))), a[::-1])
    np.testing.assert_array_equal(
        a[7], np.asarray(id_colors(jnp.asarray(np.full(50, 7, np.int32))))[0]
    )
    assert len(np.unique(np.round(a, 3), axis=0)) == 50
    # A PNG shows the colormap's own colours: linear -> sRGB undoes the conversion.
    img = flowjax.render.RenderedImage(
        _f32(np.concatenate([lin[:1], [[1.0]]], 1)[None]), _f32(np.zeros((1, 1)))
    )
    np.testing.assert_allclose(img.to_srgb8()[0, 0, :3], np.round(srgb[0] * 255), atol=1)


def test_camera_and_renderer_errors_name_the_argument():
    with pytest.raises(ValueError, match="`up`"):
        flowjax.render.Camera([0, 0, 5], [0, 0, 0], up=[0, 0, 1])
    with pytest.raises(ValueError, match="`fov`"):
        flowjax.render.Camera(fov=180)
    with pytest.raises(ValueError, match="`near`"):
        flowjax.render.Camera(near=2.0, far=1.0)
    with pytest.raises(ValueError, match="`projection`"):
        flowjax.render.Camera(projection="fisheye")
    cam = flowjax.render.Camera(width=8, height=8)
    with pytest.raises(ValueError, match="`positions`"):
        flowjax.render.splat_particles(cam, np.zeros((4, 2), np.float32))
    with pytest.raises(ValueError, match="`composite`"):
        flowjax.render.splat_particles(cam, np.zeros((4, 3), np.float32), composite="additive")
    with pytest.raises(ValueError, match="`mesh`"):
        flowjax.render.rasterize_mesh(cam, np.zeros((3, 3), np.float32))
