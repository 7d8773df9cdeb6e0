"""``python -m linebackend`` runs the command line."""

import sys

from linebackend.cli import main

sys.exit(main())
