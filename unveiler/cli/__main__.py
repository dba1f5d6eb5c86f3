"""``python -m unveiler.cli``: the ``unveiler`` command."""

import sys

from unveiler.cli import main

sys.exit(main())
