"""``python -m pcreg`` runs the command line (see :mod:`pcreg.cli`)."""

import sys

from .cli import main

sys.exit(main())
