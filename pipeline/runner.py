"""Former home of the runner, now :mod:`pipeline.run`; kept so existing imports still work."""

from pipeline.run import *  # noqa: F403
from pipeline.run import __all__  # noqa: F401
