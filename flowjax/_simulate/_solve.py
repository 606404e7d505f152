"""Linear solves of the grid solver: the pressure projection and implicit viscosity.

The projection (Chorin; Stam 1999, "Stable Fluids") makes the velocity discretely
divergence-free: solve `D G phi = D u` for `phi` on the cells, then `u <- u - G phi`. Since
`D G phi` equals `D u` to the accuracy of the solve, the divergence left is the solver's
residual. Three solvers, chosen per boundary:

- **FFT** (every axis periodic) and **DCT** (walls, no obstacles, no open sides): the
  operator `D G` is diagonalised by the discrete Fourier transform along periodic axes
  and the type-II discrete cosine transform along walled axes (the cell-centred Neumann
  Laplacian), with the exact discrete eigenvalues `-(4 / h^2) sin^2(pi k / N)` and
  `-(4 / h^2) sin^2(pi k / (2 N))`. A direct solve in `O(n log n)`, exact to round-off,
  and the transforms mix freely (periodic in x, walls in y).
- **Preconditioned conjugate gradients** (obstacles or open sides): obstacles break the
  separable structure, so `-D G` restricted to the fluid cells is solved matrix-free by
  conjugate gradients in a `lax.while_loop` (differentiated implicitly through
  `lax.custom_linear_solve`), preconditioned by its diagonal (Jacobi). The divergence
  left is the CG tolerance (`1e-12` relative in float64).
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.fft as jfft
import numpy as np
from jaxtyping import Array, Bool

from ._mac import (
    Boundary,
    Faces,
    divergence,
    face_weights,
    gradient,
    vector_laplacian,
)


def _eigenvalues(
    shape: tuple[int, ...], h: Array, periodic: tuple[bool, ...], half: int | None = None
) -> Array:
    """The eigenvalues of the cell Laplacian `D G` on the separable FFT/DCT basis; along
    axis `half` only the wavenumbers `0 .. n // 2` of a real FFT."""
    lam = 0.0
    for a, n in enumerate(shape):
        k = np.arange(n // 2 + 1 if a == half else n)
        theta = np.pi * k / n if periodic[a] else np.pi * k / (2 * n)
        s = jnp.asarray(np.sin(theta) ** 2, h.dtype)
        bshape = [1] * len(shape)
        bshape[a] = len(k)
        lam = lam + (-4.0 / h[a] ** 2) * s.reshape(bshape)
    return lam


def spectral_solve(
    rhs: Array, h: Array, periodic: tuple[bool, ...], shift: Array | float = 0.0, scale=1.0
) -> Array:
    """Solve `(shift - scale * L) x = rhs` (or `L x = rhs` with the defaults and `scale = -1`)
    for the separable periodic/Neumann cell Laplacian `L`.

    Where the operator's eigenvalue is zero (the constant mode of `L`) the solution's
    component is set to zero.
    """
    shape = rhs.shape
    neumann_axes = tuple(a for a in range(rhs.ndim) if not periodic[a])
    periodic_axes = tuple(a for a in range(rhs.ndim) if periodic[a])
    x = rhs
    if neumann_axes:
        x = jfft.dctn(x, type=2, axes=neumann_axes, norm="ortho")
    # The data is real, so a real FFT (half the spectrum along the last periodic axis)
    # does the periodic axes at about half the cost of a complex one.
    half = periodic_axes[-1] if periodic_axes else None
    if periodic_axes:
        x = jnp.fft.rfftn(x, axes=periodic_axes)
    eig = shift - scale * _eigenvalues(shape, h, periodic, half)
    zero = eig == 0
    x = jnp.where(zero, 0.0, x / jnp.where(zero, 1.0, eig))
    if periodic_axes:
        x = jnp.fft.irfftn(x, s=[shape[a] for a in periodic_axes], axes=periodic_axes)
    if neumann_axes:
        x = jfft.idctn(x, type=2, axes=neumann_axes, norm="ortho")
    return x.astype(rhs.dtype)


class CGSettings(eqx.Module):
    """Tolerances of the conjugate-gradient solves (pressure with obstacles, viscosity).

    **Arguments:**

    - `rtol`: stop when the largest residual is below `rtol` times the largest entry of
      the right-hand side. `None` picks from the dtype: `1e-5` (float32) or `1e-12`
      (float64).
    - `max_steps`: the most CG iterations per solve; a solve that stops there without
      reaching `rtol` is reported (`SimulationStatus.SOLVER_FAILED`).

    A solve whose right-hand side or residual is NaN or inf (a NaN force, wall speed or
    velocity reaching it) returns NaN, so that the step reports the quantity as non-finite
    (`SimulationStatus.NONFINITE_VELOCITY`) rather than a resting fluid.

    **Example:**

    ```python
    flowjax.Simulation(grid, obstacles=rock, cg=flowjax.CGSettings(rtol=1e-7, max_steps=500))
    ```
    """

    rtol: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=2000)

    def __check_init__(self):
        if self.rtol is not None and not (
            isinstance(self.rtol, int | float | np.floating | np.integer)
            and not isinstance(self.rtol, bool)
            and np.isfinite(self.rtol)
            and self.rtol > 0
        ):
            raise ValueError(
                f"CGSettings: `rtol` must be a positive finite number or None, got {self.rtol!r}."
            )
        if (
            isinstance(self.max_steps, bool)
            or not isinstance(self.max_steps, int | np.integer)
            or self.max_steps < 1
        ):
            raise ValueError(
                f"CGSettings: `max_steps` must be a positive int, got {self.max_steps!r}."
            )

    def tolerance(self, dtype) -> float:
        if self.rtol is not None:
            return float(self.rtol)
        return 1e-12 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def _pcg(matvec, b: Array, inv_diag: Array, rtol: float, max_steps: int) -> Array:
    """Jacobi-preconditioned CG for a symmetric positive (semi-)definite `matvec`, in a
    `lax.while_loop`. The residual is recomputed from scratch every 16 steps, so that
    float32 round-off in the recursive residual does not stop it early."""
    tol = rtol * jnp.max(jnp.abs(b))

    def cond(c):
        _, r, _, _, k = c
        return (k < max_steps) & (jnp.max(jnp.abs(r)) > tol)

    def body(c):
        x, r, p, rz, k = c
        ap = matvec(p)
        pap = jnp.vdot(p, ap)
        alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x = x + alpha * p
        r = jax.lax.cond((k + 1) % 16 == 0, lambda: b - matvec(x), lambda: r - alpha * ap)
        z = inv_diag * r
        rz_new = jnp.vdot(r, z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z + beta * p, rz_new, k + 1

    x0 = jnp.zeros_like(b)
    z0 = inv_diag * b
    x, *_ = jax.lax.while_loop(cond, body, (x0, b, z0, jnp.vdot(b, z0), 0))
    return x


def _cg(matvec, rhs: Array, diag: Array, settings: CGSettings) -> tuple[Array, Array]:
    """Solve `matvec(x) = rhs`, differentiable by the implicit function theorem
    (`lax.custom_linear_solve`: the adjoint of a symmetric solve is the same solve).

    **Returns:** the solution and whether the residual missed the tolerance. A NaN or
    inf right-hand side makes the tolerance NaN, so CG stops at once at its zero starting
    guess, and no comparison with NaN is true: a non-finite residual is therefore tested
    for apart, counts as failed, and the solution is returned as NaN so that the caller's
    check for non-finite state reports it (a zero velocity would pass for a fluid at rest).
    """
    rtol = settings.tolerance(rhs.dtype)
    inv_diag = 1.0 / diag

    def solve(mv, b):
        return _pcg(mv, b, inv_diag, rtol, settings.max_steps)

    x = jax.lax.custom_linear_solve(matvec, rhs, solve, symmetric=True)
    residual = jax.lax.stop_gradient(jnp.max(jnp.abs(matvec(x) - rhs)))
    finite = jnp.isfinite(residual)
    x = jnp.where(finite, x, jnp.nan)
    # "Not within" rather than "above", so that a NaN tolerance fails too; an inf residual
    # is within an inf tolerance, hence `~finite`.
    tol = 10 * rtol * jnp.max(jnp.abs(rhs)) + jnp.finfo(rhs.dtype).tiny
    failed = ~finite | ~(residual <= tol)
    return x, jax.lax.stop_gradient(failed)


class AbstractPressure(eqx.Module):
    """How the pressure projection solves its Poisson problem, `L phi = D u` (`L = D G`
    with the walls, obstacles and open sides of the boundary).

    `Simulation(pressure=...)` takes one. A solver of your own subclasses this and
    writes `solve`.

    **Arguments of `solve`:** `rhs` (the divergence `D u`, one value per cell), `h` (the
    cell size per axis), `boundary`, `solid` (the obstacles' cells, or `None`),
    `face_open` (the faces open to the outside, or `None`), `cg` (the simulation's
    [`flowjax.CGSettings`][]).

    **Returns:** `(phi, failed)`: the solution per cell, and whether an iterative solve
    failed to converge (a boolean scalar).
    """

    @abc.abstractmethod
    def solve(self, rhs, h, boundary, solid, face_open, cg) -> tuple[Array, Array]:
        raise NotImplementedError


class SpectralPressure(AbstractPressure):
    """The exact solve by fast transforms (FFT for periodic axes, DCT for walls): for a
    box without obstacles or open sides, whose Poisson problem is separable."""

    def solve(self, rhs, h, boundary, solid, face_open, cg):
        periodic = tuple(boundary.is_periodic(a) for a in range(rhs.ndim))
        # `shift - scale * L` with scale -1 is `L`: phi solves `L phi = rhs`.
        return spectral_solve(rhs, h, periodic, shift=0.0, scale=-1.0), jnp.array(False)


class CGPressure(AbstractPressure):
    """Preconditioned conjugate gradients (Jacobi) to the tolerances of the simulation's
    `cg` settings: any boundary, obstacles and open sides included."""

    def solve(self, rhs, h, boundary, solid, face_open, cg):
        fluid = jnp.ones(rhs.shape, bool) if solid is None else ~solid
        weights = face_weights(rhs.shape, boundary, face_open)
        diag = sum(
            (jnp.take(w, jnp.arange(n), axis=d) + jnp.take(w, jnp.arange(1, n + 1), axis=d))
            / h[d] ** 2
            for d, (w, n) in enumerate(zip(weights, rhs.shape))
        )
        diag = jnp.where(fluid & (diag > 0), diag, 1.0)
        b = jnp.where(fluid, -rhs, 0.0)
        if not boundary.has_open:
            # Closed fluid: `D G` has the constants in its null space, and the right-hand
            # side must sum to zero over the fluid for the system to have a solution. It
            # does up to round-off (the walls' and obstacles' net flux is zero); remove
            # that round-off so CG converges.
            count = jnp.maximum(jnp.sum(fluid), 1)
            b = jnp.where(fluid, b - jnp.sum(b) / count, 0.0)

        def matvec(p):
            p = jnp.where(fluid, p, 0.0)
            lap = divergence(gradient(p, h, boundary, face_open), h)
            return jnp.where(fluid, -lap, p)

        phi, failed = _cg(matvec, b, diag, cg)
        phi = jnp.where(fluid, phi, 0.0)
        return phi, failed


def project(
    faces: Faces,
    h: Array,
    boundary: Boundary,
    solid: Bool[Array, "*cells"] | None,
    face_open: Faces | None,
    pressure: AbstractPressure,
    cg: CGSettings,
) -> tuple[Faces, Array, Array]:
    """Make `faces` discretely divergence-free: `u - G phi` with `D G phi = D u`.

    The faces closed by walls and obstacles must already hold the walls' and obstacles'
    normal velocity; they are left as they are.

    **Returns:** the projected faces, `phi` (the pressure times `dt / rho`), and whether
    the iterative solve failed to converge.
    """
    rhs = divergence(faces, h)
    phi, failed = pressure.solve(rhs, h, boundary, solid, face_open, cg)
    grad = gradient(phi, h, boundary, face_open)
    return tuple(u - g for u, g in zip(faces, grad)), phi, failed


def diffuse(
    faces: Faces,
    h: Array,
    boundary: Boundary,
    free: Faces,
    nu_dt: Array,
    theta: float,
    spectral: bool,
    cg: CGSettings,
    add_explicit: bool = True,
) -> tuple[Faces, Array]:
    """Implicit viscosity: solve `u' - theta nu dt L u' = u + (1 - theta) nu dt L u` per
    component (`theta = 1` backward Euler, `theta = 1/2` Crank-Nicolson).

    `free` marks the unknown faces; the others (walls' and obstacles' normal velocity)
    keep their values and enter the right-hand side. With `spectral` (every axis
    periodic, no obstacles) each component is solved exactly by FFT; otherwise by
    Jacobi-preconditioned CG (`I - theta nu dt L` is symmetric positive definite and
    well conditioned, so few iterations are needed).
    With `add_explicit=False` the caller has already added the explicit part.
    """
    out = []
    failed = jnp.array(False)
    for d, u in enumerate(faces):
        explicit = u
        if theta != 1.0 and add_explicit:
            explicit = u + (1.0 - theta) * nu_dt * vector_laplacian(u, d, h, boundary, False)
        if spectral:
            core = jnp.take(explicit, jnp.arange(explicit.shape[d] - 1), axis=d)
            periodic = (True,) * u.ndim
            new = spectral_solve(core, h, periodic, shift=1.0, scale=theta * nu_dt)
            new = jnp.concatenate([new, jnp.take(new, jnp.array([0]), axis=d)], axis=d)
            out.append(new)
            continue
        m = free[d]
        fixed = jnp.where(m, 0.0, u)
        # The affine part: fixed faces and moving walls, moved to the right-hand side.
        b = jnp.where(
            m, explicit + theta * nu_dt * vector_laplacian(fixed, d, h, boundary, False), 0.0
        )
        diag = 1.0 + theta * nu_dt * 2.0 * jnp.sum(1.0 / h**2)

        def matvec(x, m=m, d=d):
            xm = jnp.where(m, x, 0.0)
            lap = vector_laplacian(xm, d, h, boundary, True)
            return jnp.where(m, xm - theta * nu_dt * lap, x)

        x, bad = _cg(matvec, b, jnp.full(u.shape, diag, u.dtype), cg)
        out.append(jnp.where(m, x, u))
        failed = failed | bad
    return tuple(out), failed
