"""`python -m keygnet` is `keygnet`."""

import sys

from .cli import main

sys.exit(main())
