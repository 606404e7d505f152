"""Benchmark suite `render`: the preview renderer's frames per second.

Rows: particle splatting at 640x360 (weighted and depth compositing) against a NumPy
implementation of the same algorithm (the same kernel, weights and compositing, with
`np.bincount` sums and `np.minimum.at` / `np.maximum.at` for the depth test, the kernel
evaluated only inside the splats), measured in the same run and checked to agree; and
mesh rasterization of a sphere. See `experiments/bench_render.py`.
"""

import time

import numpy as np

_GOAL_FPS = 5.0


def _timeit(fn, repeats: int) -> float:
    fn()  # compile / warm up
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def numpy_splat(camera, positions, colors, radius, opacity, R, composite):
    """The algorithm of `flowjax.render.splat_particles` (gaussian kernel) in plain, vectorised
    NumPy (float64): the same window, kernel, weights and compositing, with the kernel
    evaluated only at the pixels inside a splat's disc, `np.bincount` for the sums and
    `np.minimum.at` / `np.maximum.at` for the depth test (nearest depth, then the highest
    index at that depth)."""
    H, W = camera.height, camera.width
    basis = np.asarray(camera.basis(), np.float64)
    c = (positions - np.asarray(camera.position)) @ basis.T
    d = c[:, 2]
    f = float(camera.focal_pixels)
    near, far = float(camera.near), float(camera.far)
    ok = (d >= near) & (d <= far)
    sd = np.where(ok, d, 1.0)
    x = W / 2 + f * c[:, 0] / sd
    y = H / 2 - f * c[:, 1] / sd
    rpx = radius * f / sd
    S = int(min(2 * R, max(2, np.ceil(2 * np.max(np.where(ok, rpx, 0.0))))))
    rpx = np.clip(rpx, 0.9, min(R, S / 2))
    k = np.arange(S)
    px = np.floor(x - (S - 1) / 2).astype(np.int64)[:, None] + k  # (N, S) window columns
    py = np.floor(y - (S - 1) / 2).astype(np.int64)[:, None] + k  # (N, S) window rows
    dist2 = ((py + 0.5 - y[:, None]) ** 2)[:, :, None] + ((px + 0.5 - x[:, None]) ** 2)[:, None]
    inside = (dist2 <= (rpx**2)[:, None, None]) & ok[:, None, None]
    inside &= ((py >= 0) & (py < H))[:, :, None] & ((px >= 0) & (px < W))[:, None, :]
    flat = np.flatnonzero(inside)
    part, offset = np.divmod(flat, S * S)
    w = np.exp(-0.5 * dist2.ravel()[flat] / (rpx[part] / 2.5) ** 2)
    keep = w > 1 / 256
    part, offset, w = part[keep], offset[keep], w[keep]
    pix = py[part, offset // S] * W + px[part, offset % S]
    alpha = np.clip(opacity * w, 0, 1 - 1e-6)
    dd = d[part]
    n = H * W
    depth = np.full(n, far)
    np.minimum.at(depth, pix, dd)
    if composite == "weighted":
        wz = alpha * np.maximum((near / dd) ** 4, 1e-30)
        den = np.bincount(pix, wz, n)
        rgb = np.stack([np.bincount(pix, colors[part, i] * wz, n) for i in range(3)], -1)
        a = -np.expm1(np.bincount(pix, np.log1p(-alpha), n))
        rgb = np.where(den[:, None] > 0, rgb / np.where(den > 0, den, 1)[:, None], 0) * a[:, None]
    else:
        front = dd <= depth[pix]
        winner = np.full(n, -1)
        np.maximum.at(winner, pix[front], part[front])
        won = front & (part == winner[pix])
        a = np.zeros(n)
        rgb = np.zeros((n, 3))
        a[pix[won]] = alpha[won]
        rgb[pix[won]] = colors[part[won]] * alpha[won, None]
    return np.concatenate([rgb, a[:, None]], -1).reshape(H, W, 4), depth.reshape(H, W)


def run(*, quick: bool = False) -> list[dict]:
    import jax
    import jax.numpy as jnp
    import trimesh

    import flowjax

    n = 20_000 if quick else 100_000
    repeats = 2 if quick else 5
    width, height = 640, 360
    cam = flowjax.render.Camera(
        [0, -5, 1], [0, 0, 0], [0, 0, 1], fov=40, width=width, height=height, near=0.1, far=50.0
    )
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(n, 3)) * 0.8
    col = rng.uniform(size=(n, 3))
    jpos, jcol = jnp.asarray(pos, jnp.float32), jnp.asarray(col, jnp.float32)
    rows = []
    device = jax.devices()[0].platform
    for composite in ("weighted", "depth"):

        def ours():
            img = flowjax.render.splat_particles(cam, jpos, jcol, radius=0.01, composite=composite)
            jax.block_until_ready(img.rgba)
            return img

        def base():
            return numpy_splat(cam, pos, col, 0.01, 0.8, 3, composite)

        t_ours = _timeit(ours, repeats)
        t_base = _timeit(base, max(1, repeats // 2))
        img, (ref_rgba, ref_depth) = ours(), base()
        err = float(np.max(np.abs(np.asarray(img.rgba, np.float64) - ref_rgba)))
        derr = float(np.max(np.abs(np.asarray(img.depth, np.float64) - ref_depth)))
        fps = 1.0 / t_ours
        rows.append(
            {
                "suite": "render",
                "name": f"splat {n} particles {width}x{height} ({composite})",
                "value": fps,
                "unit": "frames/s",
                "baseline": "NumPy, same algorithm (bincount / ufunc.at scatters)",
                "baseline_value": 1.0 / t_base,
                "ratio": t_base / t_ours,
                "peak_fraction": None,
                "goal": f">= {_GOAL_FPS:g} frames/s (every frame of a preview)",
                "met": fps >= _GOAL_FPS,
                "notes": f"{device}; max |rgba - NumPy| = {err:.1e}, |depth - NumPy| = {derr:.1e}",
            }
        )
    sphere = trimesh.creation.icosphere(4 if not quick else 3, radius=1.0)
    mesh = flowjax.Mesh(jnp.asarray(sphere.vertices, jnp.float32), jnp.asarray(sphere.faces))

    def raster():
        img = flowjax.render.rasterize_mesh(cam, mesh, light=[1, -1, 2])
        jax.block_until_ready(img.rgba)

    t_mesh = _timeit(raster, repeats)
    rows.append(
        {
            "suite": "render",
            "name": f"rasterize {len(sphere.faces)}-face sphere {width}x{height}",
            "value": 1.0 / t_mesh,
            "unit": "frames/s",
            "baseline": None,
            "baseline_value": None,
            "ratio": None,
            "peak_fraction": None,
            "goal": f">= {_GOAL_FPS:g} frames/s",
            "met": 1.0 / t_mesh >= _GOAL_FPS,
            "notes": f"{device}; z-buffer, flat Lambert shading",
        }
    )
    return rows
