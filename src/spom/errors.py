"""One exception type for problems the user can fix; the CLI prints it as one line, exit code 2."""


class SpomError(Exception):
    """Bad input, a missing file or split, an incompatible checkpoint: says which file or field."""
