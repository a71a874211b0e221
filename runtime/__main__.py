"""`python -m runtime ...`: the `runtime` console script, for environments where the script
is not on PATH (a venv used without activating it, a Jetson with a user install)."""
import sys

from runtime.cli import main

sys.exit(main())
