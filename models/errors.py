"""The user-facing error base: the lowest layer, so every package can raise it.

An exception derived from :class:`SpaError` is the user's doing (bad input, a file that cannot be
read or written): its message is one line, and the ``spa`` command line prints it as
``spa: error: <message>`` with exit status 2, never a traceback. Anything else is a bug.
"""


class SpaError(Exception):
    """Input the program cannot work with: the message is one line for the user."""
