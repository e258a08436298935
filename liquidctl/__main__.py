"""``python -m liquidctl``: the same command line as the ``liquidctl`` script."""
import sys

from .cli import main

sys.exit(main())
