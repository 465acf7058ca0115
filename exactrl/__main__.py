"""``python -m exactrl`` is the ``exactrl`` command."""

import sys

from exactrl.cli import main

sys.exit(main())
