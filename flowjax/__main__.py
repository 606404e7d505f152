"""`python -m flowjax`: the same as the `flowjax` command."""

from ._cli import run

run()
