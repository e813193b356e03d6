"""The public API of :mod:`spa.io` under its former module name, for ``spa/cli.py`` and
``spa/bench.py`` until their imports say ``from spa import io``."""

from spa.io import *  # noqa: F401,F403
from spa.io import __all__  # noqa: F401
