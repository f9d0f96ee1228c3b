"""The error `models/` raises for things a user can fix (a checkpoint that does not fit, a bad preset)."""


class ModelError(Exception):
    """A user-facing model error: the message says what does not fit."""
