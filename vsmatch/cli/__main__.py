"""``python -m vsmatch.cli``: the same app as the ``vsmatch`` console script."""
import sys

from vsmatch.cli import main

sys.exit(main())
