"""`python -m flowjax`: the same as the `flowjax` command."""

import sys

from ._cli import main

sys.exit(main())
