"""``python -m toolkit`` runs the rcmkit command line."""

import sys

from toolkit.apps.cli import main

sys.exit(main())
