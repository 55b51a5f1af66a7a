"""What can go wrong when reading the store, as exception types a task can tell apart.

None of these is an OSError: they say the data is missing or wrong, which no retry
fixes, so a retry-on-I/O policy leaves them alone.
"""


class ArtifactNotFoundError(LookupError):
    """No committed artifact (no manifest) at the stage and key asked for."""


class IntegrityError(Exception):
    """Stored bytes or rows do not match what their manifest or name recorded."""
