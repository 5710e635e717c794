"""``python -m calibbev`` is the ``calibbev`` command."""

import sys

from calibbev.cli import main

sys.exit(main())
