"""The one exception type the CLI turns into a single stderr line and exit status 1."""


class IblError(Exception):
    """A problem with the user's input or environment, stated in one line naming the file or prim."""


_CONTROL = {c: f"\\x{c:02x}" for c in (*range(32), 127)}
_CONTROL.update({10: "\\n", 13: "\\r", 9: "\\t"})


def printable(text) -> str:
    """``text`` as one printable line: control characters (a newline in a file name) as
    backslash escapes, bytes that are not UTF-8 (names POSIX allows, held as surrogates)
    as ``\\xNN``, so a name can neither split a status line nor fail to print.

    >>> printable("a\\nb"), printable("x\\udcff.usda")
    ('a\\\\nb', 'x\\\\xff.usda')
    """
    s = str(text).translate(_CONTROL)
    return s.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


class Terminated(BaseException):
    """SIGTERM (what ``timeout`` and schedulers send), raised in the main thread like Ctrl-C's
    KeyboardInterrupt so every transaction on the way out is aborted (the CLI installs the
    handler)."""
