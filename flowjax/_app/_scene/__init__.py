from ._read import SceneError as SceneError
from ._scene import (
    FitSettings as FitSettings,
    OutputSettings as OutputSettings,
    Scene as Scene,
    SolverSettings as SolverSettings,
    example_description as example_description,
    example_names as example_names,
    example_scene as example_scene,
    load_scene as load_scene,
    save_scene as save_scene,
)
