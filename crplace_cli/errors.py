"""The one exception type that the CLI turns into a one-line error (exit 1).

Pipeline steps raise `CRPlaceError` for anything the user can fix: a missing file, a malformed
table, a mismatched checkpoint. `db/` and `models/` have their own (`db.DBError`,
`models.ModelError`) so that they stay independent of the CLI; the CLI catches all three.
"""


class CRPlaceError(Exception):
    """A user-facing error: the message names the file and the problem."""
