"""``python -m solargonio`` is the ``solargonio`` command."""

import sys

from solargonio.cli import main

sys.exit(main())
