"""``python -m fdn_cli COMMAND ...``: the same as the ``fdn`` command."""

import sys

from fdn_cli import main

sys.exit(main())
