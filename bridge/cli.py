"""`python -m bridge.cli`: the `ammt` command line (the same as `python -m bridge`)."""

import sys

from bridge.app.cli import main

if __name__ == "__main__":
    sys.exit(main())
