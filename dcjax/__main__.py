"""`python -m dcjax`: the same command line as `dcjax`."""

import sys

from dcjax.commands.cli import main

sys.exit(main())
