from ._step import euler_step as euler_step, rk4_step as rk4_step
