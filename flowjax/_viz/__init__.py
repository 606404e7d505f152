from ._output import write_animation as write_animation, write_figure as write_figure
from ._plot import (
    plot_arrows as plot_arrows,
    plot_slice as plot_slice,
    plot_streamlines as plot_streamlines,
    plot_trajectories as plot_trajectories,
)
from ._sampling import (
    Plane as Plane,
    plane_quantity as plane_quantity,
    sample_plane as sample_plane,
    streamlines as streamlines,
)
