"""``python -m needlerig`` is the ``needlerig`` command."""
import sys

from needlerig.cli import main

sys.exit(main())
