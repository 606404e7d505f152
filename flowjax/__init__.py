"""flowjax: differentiable design and control of incompressible flow for computer animation.

Every name here is public, and so are those of the four sub-namespaces it imports: the core
is at the top, and `flowjax.io` (files for other programs), `flowjax.render` (the preview
renderer), `flowjax.viz` (streamlines and plots) and `flowjax.parallel` (sharding across
devices) hold the rest. Nothing else is public. See the documentation for the map from the
equations of Gates (1994) to the functions that implement them.
"""

# First: in the `flowjax` command only, Ctrl-C while the libraries load prints one line.
from . import _interrupt  # noqa: F401  # isort: skip

# Then, before JAX starts a backend: wide CPU vectors for every program of the process
# (`flowjax/_kernels/_backend.py` says why, and how to opt out).
from ._kernels import _backend  # noqa: F401  # isort: skip

import importlib.metadata as _metadata
from typing import TYPE_CHECKING as _TYPE_CHECKING

from ._advect import (
    AbstractEmitter as AbstractEmitter,
    DiscEmitter as DiscEmitter,
    MeshEmitter as MeshEmitter,
    ParticleBuffer as ParticleBuffer,
    ParticleState as ParticleState,
    ParticleStatus as ParticleStatus,
    ParticleStepper as ParticleStepper,
    PointEmitter as PointEmitter,
    SphereEmitter as SphereEmitter,
    Trajectories as Trajectories,
    advect as advect,
    advect_mesh as advect_mesh,
    advect_particles as advect_particles,
    emit as emit,
    simulate_particles as simulate_particles,
    step_particles as step_particles,
)
from ._app._scene import (
    FitSettings as FitSettings,
    OutputSettings as OutputSettings,
    Scene as Scene,
    SceneError as SceneError,
    SolverSettings as SolverSettings,
    example_description as example_description,
    example_names as example_names,
    example_scene as example_scene,
    load_scene as load_scene,
    save_scene as save_scene,
)
from ._compilation import (
    default_cache_dir as default_cache_dir,
    enable_compilation_cache as enable_compilation_cache,
)
from ._design import (
    AbstractRegularizer as AbstractRegularizer,
    AbstractTarget as AbstractTarget,
    AvoidTarget as AvoidTarget,
    FitSolution as FitSolution,
    FitStep as FitStep,
    KineticEnergy as KineticEnergy,
    Magnitude as Magnitude,
    PathTarget as PathTarget,
    ReachTarget as ReachTarget,
    Smoothness as Smoothness,
    TargetReport as TargetReport,
    choose_jacobian as choose_jacobian,
    fit as fit,
    parameter_spec as parameter_spec,
)
from ._field import (
    AbstractField as AbstractField,
    AbstractRegion as AbstractRegion,
    Box as Box,
    Dipole as Dipole,
    DirectedFlow as DirectedFlow,
    GeneralizedUniform as GeneralizedUniform,
    LineVortex as LineVortex,
    Option as Option,
    Parameter as Parameter,
    RigidMotion as RigidMotion,
    Sink as Sink,
    Source as Source,
    Sphere as Sphere,
    Superposition as Superposition,
    Uniform as Uniform,
    curl as curl,
    divergence as divergence,
    jacobian as jacobian,
    prepare as prepare,
    rotate as rotate,
    rotation_matrix as rotation_matrix,
    sample as sample,
    translate as translate,
)
from ._field._objects import (
    flow_around_sphere as flow_around_sphere,
    rankine_body as rankine_body,
    rankine_body_parameters as rankine_body_parameters,
    rankine_body_radius as rankine_body_radius,
    rankine_body_size as rankine_body_size,
)
from ._grid import (
    CurlGridField as CurlGridField,
    DivergenceReport as DivergenceReport,
    Grid as Grid,
    GridField as GridField,
    bake as bake,
    lattice_divergence as lattice_divergence,
)
from ._mesh import Mesh as Mesh, mesh_area as mesh_area, mesh_volume as mesh_volume
from ._simulate import (
    BFECC as BFECC,
    AbstractAdvection as AbstractAdvection,
    AbstractPressure as AbstractPressure,
    Boundary as Boundary,
    Buoyancy as Buoyancy,
    CGPressure as CGPressure,
    CGSettings as CGSettings,
    FluidState as FluidState,
    Guidance as Guidance,
    MacCormack as MacCormack,
    MACGrid as MACGrid,
    Obstacle as Obstacle,
    SemiLagrangian as SemiLagrangian,
    SimulatedField as SimulatedField,
    Simulation as Simulation,
    SimulationRecord as SimulationRecord,
    SimulationStatus as SimulationStatus,
    SmokeSource as SmokeSource,
    SpectralPressure as SpectralPressure,
    load_simulation as load_simulation,
    save_simulation as save_simulation,
    simulate as simulate,
)
from ._spline import (
    BSpline as BSpline,
    DirectedFlowSum as DirectedFlowSum,
    SplineFlow as SplineFlow,
    design_from_path as design_from_path,
)
from ._time import Keyframes as Keyframes
from ._turbulence import (
    AbstractDistribution as AbstractDistribution,
    AxisDistribution as AxisDistribution,
    KolmogorovSpectrum as KolmogorovSpectrum,
    LogNormal as LogNormal,
    Turbulence as Turbulence,
    TurbulenceState as TurbulenceState,
    TurbulentField as TurbulentField,
    TurbulentFlow as TurbulentFlow,
    TurbulentSource as TurbulentSource,
    UniformRange as UniformRange,
    VortexBlob as VortexBlob,
    simulate_turbulence as simulate_turbulence,
)

# The peripheral namespaces (as `equinox.nn`): imported here so that `flowjax.io.write_exr`
# works after `import flowjax`.
from . import io as io, parallel as parallel, render as render, viz as viz  # isort: skip

try:
    __version__ = _metadata.version("flowjax-design")
except _metadata.PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0"

if _TYPE_CHECKING:  # for type checkers and the API docs; at run time `__getattr__` below
    from ._app._edit import Editor as Editor


# Names that moved to a sub-namespace in this release: sub-namespace -> names. They keep
# working at the top level, with a warning, until the next release (see the changelog).
_MOVED = {
    "io": (
        "ParticleCache",
        "load_mesh",
        "load_particle_cache",
        "write_exr",
        "write_mesh",
        "write_mesh_sequence",
        "write_multipart_exr",
        "write_particle_cache",
        "write_png",
        "write_point_cloud_sequence",
        "write_render_exr",
        "write_usd",
        "write_velocity_exr",
    ),
    "parallel": (
        "device_mesh",
        "sharded_advect",
        "sharded_advect_particles",
        "sharded_bake",
        "sharded_sample",
    ),
    "render": (
        "Camera",
        "RenderedImage",
        "id_colors",
        "motion_vectors",
        "particle_colors",
        "rasterize_mesh",
        "splat_particles",
    ),
    "viz": (
        "Plane",
        "plane_quantity",
        "plot_arrows",
        "plot_slice",
        "plot_streamlines",
        "plot_trajectories",
        "sample_plane",
        "streamlines",
        "write_animation",
    ),
}

# Names renamed or moved in this release, kept working until the next with a warning (see
# the changelog): old name -> its new path below `flowjax`.
_RENAMED = {
    "particle_mesh": "parallel.device_mesh",
    "TargetError": "TargetReport",
    "save_figure": "viz.write_figure",
    **{name: f"{module}.{name}" for module, names in _MOVED.items() for name in names},
}


def __getattr__(name: str):
    # The editor (the application's browser interface) is imported when first used, not
    # by every `import flowjax`: the command line's `check` and `fit` start sooner.
    if name == "Editor":
        from ._app._edit import Editor

        return Editor
    if name in _RENAMED:
        import warnings

        new = _RENAMED[name]
        warnings.warn(
            f"flowjax.{name} is now flowjax.{new}; the old name goes in the next release.",
            DeprecationWarning,
            stacklevel=2,
        )
        value = globals()[new.split(".")[0]]
        for part in new.split(".")[1:]:
            value = getattr(value, part)
        return value
    raise AttributeError(f"module 'flowjax' has no attribute {name!r}")
