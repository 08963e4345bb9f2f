"""`python -m dem_warp ...` is the `dem-warp` command."""

import sys

from .cli import main

sys.exit(main())
