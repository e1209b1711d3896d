"""The benchmarks import their timing helper as ``_util`` (the suite's ``--import-mode=importlib``
does not put a test's folder on ``sys.path``; a script run does)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
