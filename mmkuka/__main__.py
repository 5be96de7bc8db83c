"""``python -m mmkuka``: the same as the ``mmkuka`` command."""

import sys

from mmkuka._cli import main

sys.exit(main())
