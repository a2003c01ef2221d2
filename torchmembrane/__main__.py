"""``python -m torchmembrane ...`` is the ``torchmembrane`` command line."""
import sys

from .cli import main

sys.exit(main())
