"""``python -m firmware_host`` is the ``racecar`` command."""

import sys

from firmware_host.cli import main

sys.exit(main())
