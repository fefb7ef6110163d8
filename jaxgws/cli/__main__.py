"""``python -m jaxgws.cli``: the command line."""

import sys

from jaxgws.cli import main

sys.exit(main())
