"""Errors a user can fix. The CLI turns each into its message on stderr and exit code 2."""


class UserError(Exception):
    """Bad input, a missing artifact, a refused file: the message says what to change."""

    exit_code = 2


class IntegrityError(UserError):
    """An artifact's files do not match its manifest (corrupt, truncated or tampered)."""
