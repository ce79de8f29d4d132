"""`python -m exhil_dev.uml`: the UML runner's command line (exhil_dev/uml/cli.py)."""

import sys


from exhil_dev.uml.cli import main

sys.exit(main())
