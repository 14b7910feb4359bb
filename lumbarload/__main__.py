"""``python -m lumbarload``."""

import sys

from lumbarload.cli import main

sys.exit(main())
