"""``python -m btfscan.demo [options]``: the same as ``btfscan demo [options]``."""

import sys

from btfscan.cli import main

sys.exit(main(["demo", *sys.argv[1:]]))
