"""`python -m exhil.cli ...`: the same as `exhil ...`."""

import sys

from exhil.cli import main

sys.exit(main())
