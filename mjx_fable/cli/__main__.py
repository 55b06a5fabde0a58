"""`python -m mjx_fable.cli`: the command line (mjx_fable.cli.main)."""

import sys

from mjx_fable.cli import main

sys.exit(main())
