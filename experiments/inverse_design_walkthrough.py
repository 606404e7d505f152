# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Inverse design, step by step: the hose, the loop and the bucket
#
# Gates (1994), section 4.1, names the problem: *water from a hose making a loop and
# landing in a bucket* is hard to get by pushing the fluid with forces. Here the animator
# draws the path instead, and `flowjax.fit` finds a flow that carries the water along it.
#
# This walk-through loads the built-in scene file, looks at what it asks for, fits it,
# checks the result against the goals (under 2% relative rms error), checks that the
# fitted flow is still incompressible, and writes the fitted scene back to a file.
#
# It runs top to bottom as a plain script (`python experiments/inverse_design_walkthrough.py`)
# or as a notebook (jupytext). Set `FLOWJAX_WALKTHROUGH_STEPS` to fewer solver steps for a
# quick look. Pictures go to `out/walkthrough/`.

# %%
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import flowjax

OUT = Path(os.environ.get("FLOWJAX_WALKTHROUGH_OUT", "out/walkthrough"))
OUT.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## 1. The scene file
#
# A scene is data: a TOML file with the primitives, the targets and the settings. The
# format is described in `docs/scene-format.md`. `flowjax.load_scene` checks the whole file
# before building anything, and reports every problem at once.

# %%
path = flowjax.example_scene("hose")
print(path.read_text()[:1500], "...")

# %%
scene = flowjax.load_scene(path)
print("primitives:", list(zip(scene.primitives, scene.kinds)))
print("targets:   ", [t.name for t in scene.targets])
print("fitted:    ", scene.fit.parameters)
print(f"frames:     {scene.n_steps} at dt = {scene.dt:.4f} s ({scene.n_steps * scene.dt:.1f} s)")
print("solver:    ", scene.solver)

# %% [markdown]
# The field is a `flowjax.Superposition` (eq. 4.19) of one primitive: a spline flow
# (eq. 4.17) whose 14 control points start on the drawn path. The targets are a
# *time-free* path (only the shape matters: each particle should stay near the loop and
# cover all of it) and a box the particles should end in.

# %%
loop, bucket = scene.targets
(hose,) = scene.field.fields
drawn = np.asarray(loop.path)
seeds = np.asarray(loop.seeds)
print("path points:", drawn.shape, " seeds:", seeds.shape, " loop size:", loop.size)
print("spline control points:", hose.spline.control_points.shape, " strength:", hose.strength)


# %%
def draw(ax, trajectories=None, control_points=None, title=""):
    ax.plot(*drawn.T, "k--", lw=1.5, label="drawn path")
    lo, hi = np.asarray(bucket.region.lower), np.asarray(bucket.region.upper)
    for a in range(8):
        for b in range(a + 1, 8):
            ca = np.array([(a >> i) & 1 for i in range(3)])
            cb = np.array([(b >> i) & 1 for i in range(3)])
            if np.sum(np.abs(ca - cb)) == 1:
                seg = np.stack([lo + ca * (hi - lo), lo + cb * (hi - lo)])
                ax.plot(*seg.T, color="tab:green", lw=1)
    if control_points is not None:
        ax.plot(
            *np.asarray(control_points).T,
            "o-",
            color="tab:red",
            ms=3,
            lw=0.8,
            label="control points",
        )
    if trajectories is not None:
        for i in range(trajectories.shape[1]):
            ax.plot(*trajectories[:, i].T, color="tab:blue", lw=0.7, alpha=0.7)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z (up)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)


fig = plt.figure(figsize=(6, 5))
draw(
    fig.add_subplot(projection="3d"),
    control_points=hose.spline.control_points,
    title="what the animator drew",
)
fig.savefig(OUT / "1-scene.png", dpi=100)

# %% [markdown]
# ## 2. Before the fit
#
# Advect the seeds through the starting field: the spline follows the path, but the
# streamlines of a spline flow cut its corners, so the water does not make the loop.


# %%
def trajectories(field):
    out = flowjax.advect_particles(field, loop.seeds, scene.t0, scene.dt, scene.n_steps)
    return np.asarray(out.positions)


def distance_to_path(traj):
    # Independent of the fit's own loss: the distance of every trajectory point to the
    # densely resampled path, in NumPy.
    s = np.linspace(0, 1, 2000)
    seg = np.linalg.norm(np.diff(drawn, axis=0), axis=1)
    cum = np.concatenate([[0], np.cumsum(seg)]) / seg.sum()
    dense = np.stack([np.interp(s, cum, drawn[:, i]) for i in range(3)], 1)
    d = np.linalg.norm(traj.reshape(-1, 1, 3) - dense[None], axis=-1).min(axis=1)
    return np.sqrt(np.mean(d**2))


before = trajectories(scene.field)
rms = distance_to_path(before)
print(f"before: rms distance to the path {rms:.3f} = {100 * rms / loop.size:.1f}% of the loop")

# %% [markdown]
# ## 3. The fit
#
# `scene.fit_arguments()` turns the scene's settings into the arguments of `flowjax.fit`:
# the time interval, which parameters to fit (here the control points and the strength at
# each of them), the solver (Levenberg-Marquardt) and its tolerance.

# %%
steps = int(os.environ.get("FLOWJAX_WALKTHROUGH_STEPS", scene.solver.max_steps))
losses = []
start = time.perf_counter()
sol = flowjax.fit(
    scene.field,
    scene.targets,
    callback=lambda s: losses.append(s.loss),
    **scene.fit_arguments(max_steps=steps),
)
print(f"{sol.result}: {sol.message}")
print(f"{sol.iterations} steps in {time.perf_counter() - start:.1f} s")
for t in sol.targets:
    print(
        f"  {t.name}: rms {t.rms_error:.4f} = {100 * t.relative_rms_error:.2f}% of {t.target_size}"
    )

# %%
fig, ax = plt.subplots(figsize=(5, 3.5))
ax.semilogy(np.arange(len(sol.loss_history)), sol.loss_history, "o-", ms=3)
ax.set_xlabel("solver step")
ax.set_ylabel("loss")
ax.set_title("Levenberg-Marquardt on the hose scene")
fig.tight_layout()
fig.savefig(OUT / "3-loss.png", dpi=100)

# %% [markdown]
# ## 4. After the fit
#
# The goal for this example is a relative rms error under 2% (of the loop's diameter,
# 1.6). The fit's own error (above) also counts how well each particle covers the whole
# loop; here we measure, independently of the fit's code, how far the trajectories stray
# from the path, with the NumPy distance of section 2.

# %%
after = trajectories(sol.field)
rms_after = distance_to_path(after)
print(
    f"after: rms distance to the path {rms_after:.4f} = {100 * rms_after / loop.size:.2f}% "
    f"of the loop (goal: 2%)"
)
end = after[-1]
inside = np.all(
    (end >= np.asarray(bucket.region.lower)) & (end <= np.asarray(bucket.region.upper)), axis=1
)
print(f"particles in the bucket at the end: {inside.sum()} of {len(inside)}")

fig = plt.figure(figsize=(11, 5))
draw(fig.add_subplot(1, 2, 1, projection="3d"), before, hose.spline.control_points, "before")
fitted_hose = sol.field.fields[0]
draw(
    fig.add_subplot(1, 2, 2, projection="3d"),
    after,
    fitted_hose.spline.control_points,
    f"after {sol.iterations} steps",
)
fig.tight_layout()
fig.savefig(OUT / "4-before-after.png", dpi=100)

# %% [markdown]
# ## 5. Still incompressible
#
# The fit moved control points and strengths, but every spline flow is a sum of
# divergence-free directed flows, so the fitted field must still satisfy the continuity
# equation (eq. 3.10). Check it by autodiff at points along the trajectories:
# `|div v|` relative to the size of the velocity gradient.

# %%
points = jnp.asarray(after[::10].reshape(-1, 3))
jac = jax.vmap(lambda x: flowjax.jacobian(sol.field, x, 0.0))(points)
div = jnp.abs(jnp.trace(jac, axis1=1, axis2=2))
scale = jnp.linalg.norm(jac, axis=(1, 2))
print(f"max |div v| / |J| over {points.shape[0]} points: {float(jnp.max(div / scale)):.2e}")

# %% [markdown]
# ## 6. The fitted scene, back to a file
#
# `Scene.with_field` puts the fitted values in and `flowjax.save_scene` writes them. Numbers
# are written exactly, so loading the file gives the fitted field back bit for bit; the
# file can be fitted further, rendered (`flowjax render`) or edited by hand.

# %%
fitted = scene.with_field(sol.field)
flowjax.save_scene(fitted, OUT / "hose-fitted.toml")
again = flowjax.load_scene(OUT / "hose-fitted.toml")
same = all(
    np.array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(sol.field), jax.tree.leaves(again.field))
)
print("reloaded the fitted scene exactly:", same)
print((OUT / "hose-fitted.toml").read_text().split("[primitives.spline]")[1][:600])

# %% [markdown]
# ## 7. The same from the command line
#
# ```bash
# flowjax demo --out out/demo          # this example, with report.json and plots
# flowjax fit my-scene.toml --out out/mine
# flowjax render out/mine/scene.toml --out out/mine-render
# ```
#
# Ctrl-C during `flowjax fit` leaves `out/mine/checkpoint.npz`; `--resume` continues to the
# same result as an uninterrupted run.
