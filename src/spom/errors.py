"""One exception type for problems the user can fix; the CLI prints it as one line, exit code 2."""


class SpomError(Exception):
    """Bad input, a missing file or split, an incompatible checkpoint: says which file or field."""


def require(ok: bool, field: str, what: str, value) -> None:
    """A config check: SpomError "field 'decoder.n_heads' must divide d_model (128) (got 3)"."""
    if not ok:
        raise SpomError(f"field {field!r} {what} (got {value!r})")
