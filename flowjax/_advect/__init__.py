from ._advect import (
    ParticleStatus as ParticleStatus,
    Trajectories as Trajectories,
    advect as advect,
    advect_particles as advect_particles,
)
from ._emitters import (
    AbstractEmitter as AbstractEmitter,
    DiscEmitter as DiscEmitter,
    MeshEmitter as MeshEmitter,
    ParticleBuffer as ParticleBuffer,
    PointEmitter as PointEmitter,
    SphereEmitter as SphereEmitter,
    emit as emit,
    simulate_particles as simulate_particles,
    step_particles as step_particles,
)
from ._mesh import advect_mesh as advect_mesh
from ._step import (
    euler_step as euler_step,
    heun_step as heun_step,
    midpoint_step as midpoint_step,
    rk4_step as rk4_step,
)
from ._stepper import ParticleState as ParticleState, ParticleStepper as ParticleStepper
