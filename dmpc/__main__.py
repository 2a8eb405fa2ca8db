"""`python -m dmpc` is the `dmpc` command."""

import sys

from dmpc.cli import main

sys.exit(main())
