"""``python -m somlab.cli``: the ``somlab`` command of this interpreter, installed or not."""

import sys

from somlab.cli import main

sys.exit(main())
