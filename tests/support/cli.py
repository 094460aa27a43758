"""The `experact` command line of this environment, for tests that run it as a subprocess."""

import sys
from pathlib import Path

EXPERACT = str(Path(sys.executable).parent / "experact")
