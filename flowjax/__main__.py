"""`python -m flowjax`: the same as the `flowjax` command."""

from ._app._cli import run

run()
