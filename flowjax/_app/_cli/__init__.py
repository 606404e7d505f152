"""The `flowjax` command line, one module per command. Thin: it parses, validates, calls
the library and reports."""

from ._common import (
    EXIT_INVALID as EXIT_INVALID,
    EXIT_NOT_REACHED as EXIT_NOT_REACHED,
    EXIT_OK as EXIT_OK,
    EXIT_USAGE as EXIT_USAGE,
    Progress as Progress,
)
from ._fit import run_fit as run_fit
from ._main import build_parser as build_parser, main as main, run as run
