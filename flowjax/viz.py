"""Looking at a flow: streamlines, samples on a plane, matplotlib plots of slices, arrows,
streamlines and trajectories, and the figures and animations written from them.

The numerics (`streamlines`, `sample_plane`, `plane_quantity`) are jit-compiled JAX; the
plotting functions draw what they sample on an off-screen canvas and return a matplotlib
`Figure`.
"""

from ._viz import (
    Plane as Plane,
    plane_quantity as plane_quantity,
    plot_arrows as plot_arrows,
    plot_slice as plot_slice,
    plot_streamlines as plot_streamlines,
    plot_trajectories as plot_trajectories,
    sample_plane as sample_plane,
    streamlines as streamlines,
    write_animation as write_animation,
    write_figure as write_figure,
)
