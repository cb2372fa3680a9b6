"""The one exception type the CLI turns into a one-line message (no traceback)."""


class CBLError(Exception):
    """A user-facing error: bad input, a missing or corrupt file, an impossible request."""
