"""`python -m birffd_cl ...` is the `birffd` command."""

import sys

from .apps.cli import main

sys.exit(main())
