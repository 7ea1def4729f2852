"""`python -m diffphong`: the same as the `diffphong` command."""

import sys

from ._cli import main

sys.exit(main())
