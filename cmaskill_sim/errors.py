"""The one exception type for bad input from a user (CLI prints its message on one line, exit 2)."""


class UserError(ValueError):
    """Bad input that the user can fix: the message names the problem and the fix."""
