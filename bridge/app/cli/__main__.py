"""`python -m bridge.app.cli`: the `ammt` command line, as before it became a package."""

import sys

from bridge.app.cli import main

sys.exit(main())
