"""The exception tree of plcsafe. Every error a caller is expected to handle lives here.

::

    PlcsafeError
    ├── ConfigError            a cell/stack/layout file is invalid (file, field, value, expected)
    ├── JointError             (common.robot) joint names/values unknown, NaN or out of limits
    └── DecodeError            a wire payload was rejected (field, reason)
        ├── MalformedPayload   not a msgpack map, or truncated
        ├── UnknownSchema      the schema string names no registered message
        ├── PayloadTooLarge    over the size limit of the channel or the message type
        ├── FieldTypeError     a field is missing, extra, or of the wrong type
        ├── ArrayDtypeError    an array field has the wrong dtype
        ├── ArrayShapeError    an array field has the wrong shape (or disagrees with a sibling)
        └── NonFiniteError     NaN or inf where the field does not allow it

``decode`` raises only ``DecodeError`` subclasses, whatever the bytes: the safety path turns
any of them into "no valid input", which the watchdogs turn into a stop.
"""

from __future__ import annotations


class PlcsafeError(Exception):
    """Base of every error plcsafe raises on purpose."""


class ConfigError(PlcsafeError):
    """A configuration file is invalid. The message names the file, the field, the value and
    what was expected, so the integrator can fix it without reading code."""

    def __init__(self, file: str, field: str, value: object, expected: str):
        self.file, self.field, self.value, self.expected = str(file), field, value, expected
        super().__init__(f"{self.file}: field '{field}' = {value!r}: {expected}")


class DecodeError(PlcsafeError):
    """A payload was rejected. ``field`` is the dotted path of the offending field
    (``"<payload>"`` when the payload as a whole is at fault)."""

    def __init__(self, field: str, reason: str):
        self.field, self.reason = field, reason
        super().__init__(f"{type(self).__name__} in field '{field}': {reason}")


class MalformedPayload(DecodeError):
    """The bytes are not a msgpack map with a schema."""


class UnknownSchema(DecodeError):
    """The schema string is not one this build knows (or a version it does not speak)."""


class PayloadTooLarge(DecodeError):
    """The payload exceeds the size limit."""


class FieldTypeError(DecodeError):
    """A field is missing, unexpected, or of the wrong type."""


class ArrayDtypeError(DecodeError):
    """An array field carries the wrong dtype."""


class ArrayShapeError(DecodeError):
    """An array field has the wrong shape, or a shape that disagrees with a sibling field."""


class NonFiniteError(DecodeError):
    """NaN or infinity in a field that must be finite."""
