"""User-facing errors: the command line prints them as one line and exits non-zero."""


class SeuratError(Exception):
    """Bad input or an unusable environment; the message is the one-line reason shown to the user."""
