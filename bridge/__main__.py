"""`python -m bridge`: the `ammt` command line."""

import sys

from bridge.app.cli import main

sys.exit(main())
