"""``python -m l2l.cli``: the ``l2l`` command (``torchrun … -m l2l.cli maml train``)."""

import sys

from l2l.cli import console_main

sys.exit(console_main())
