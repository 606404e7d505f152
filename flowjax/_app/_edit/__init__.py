"""The interactive editor (`flowjax edit`): Gates (1994), section 5.2, in a web browser."""

from ._app import Editor as Editor
from ._fitting import (
    FitOutcome as FitOutcome,
    FitProgress as FitProgress,
    FitWorker as FitWorker,
)
from ._model import (
    Control as Control,
    EditError as EditError,
    SceneModel as SceneModel,
    new_emitter as new_emitter,
    new_primitive as new_primitive,
)
from ._preview import Preview as Preview, PreviewFrame as PreviewFrame
