"""The one exception type the CLI turns into a single stderr line and exit status 1."""


class IblError(Exception):
    """A problem with the user's input or environment, stated in one line naming the file or prim."""
