"""``python -m toapos.cli``."""

import sys

from toapos.cli import main

sys.exit(main())
