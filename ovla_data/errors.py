"""The errors ovla-data raises on bad input.

Every error a user can cause is an ``OvlaError``: its message is one line that says what is wrong
and, where there is one, the fix. The CLI maps these to a one-line message and exit code 2;
anything else is a bug and keeps its traceback.
"""


class OvlaError(Exception):
    """Base class of every expected, user-facing error."""


class TemplateError(OvlaError):
    """A grounding template or a rendered string is wrong."""


class UnknownTemplateError(TemplateError):
    """No template of that name ships with ovla-data."""


class InvalidObjectNameError(TemplateError):
    """An object name that would poison a training set (special tokens, newlines, controls)."""


class BoxError(OvlaError):
    """A box that is not a valid pixel xyxy box on its image."""


class ShardSetError(OvlaError):
    """A shard set that cannot be read or written as asked."""


class IncompleteShardSetError(ShardSetError):
    """A shard set directory without a manifest: the run that wrote it did not finish."""


class SchemaMismatchError(ShardSetError):
    """A shard file's schema differs from its manifest or from the row model."""


class MissingDependencyError(OvlaError):
    """An optional dependency is not installed; the message names the install command."""
