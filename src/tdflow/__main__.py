"""``python -m tdflow ...``: the same as the ``tdflow`` command."""

import sys

from tdflow.cli import main

if __name__ == "__main__":
    sys.exit(main())
