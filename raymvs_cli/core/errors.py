"""The one exception type the CLI turns into a one-line error message."""


class RaymvsError(Exception):
    """A user-facing error: bad input, unwritable output, missing weights...

    The CLI prints ``str(error)`` on one line and exits with status 1 (tracebacks only with
    --debug).
    Library code raises it with a message that names the file and what is wrong.
    """
