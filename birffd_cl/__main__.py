"""`python -m birffd_cl ...` is the `birffd` command."""

import sys

from .cli import main

sys.exit(main())
