import sys

from exhil.live.cli import main

sys.exit(main())
