"""`python3 -m touchwalker_study`: the same as the `touchwalker-study` command."""

import sys

from .cli import main

sys.exit(main())
