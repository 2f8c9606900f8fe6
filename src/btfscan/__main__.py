import sys

from btfscan.cli import main

sys.exit(main())
