"""``python -m jaxgws``: the command line (see :mod:`jaxgws.cli`)."""

import sys

from jaxgws.cli import main

sys.exit(main())
