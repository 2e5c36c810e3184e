"""``python -m clients.cli``: how the service and the experiment grid start ``shepherd train``."""

import sys

from clients.cli import main

sys.exit(main())
