"""``python -m hil.serve ...``: the same as ``hil serve ...``."""

import sys

from hil.serve.cli import main

if __name__ == "__main__":
    sys.exit(main())
