"""``python -m common`` is ``graspq``."""

import sys

from common.cli import main

sys.exit(main())
