"""One error hierarchy for the whole project (STYLE.md: boundaries and errors).

Algorithmic failures (too few matches, ...) are results, not exceptions; these classes are for
bad input, bad configuration and broken infrastructure.
"""


class RideError(Exception):
    """Base of every error RIDE raises on purpose."""


class InvalidInputError(RideError, ValueError):
    """Input that fails validation: wrong shape, dtype, non-finite values, bad pose, bad K."""


class ConfigError(RideError, ValueError):
    """A configuration value out of range or an unknown configuration key."""


class MapFormatError(RideError, ValueError):
    """A 3DGS map file that cannot be read: malformed header, truncated body, missing fields,
    non-finite values, or an empty map. The message names the file."""


class SequenceFormatError(RideError, ValueError):
    """An RGB-D sequence folder that does not follow the TUM layout."""


class ModelUnavailableError(RideError):
    """A configured model (matcher weights, prior, ONNX graph) or its runtime cannot be loaded.
    Raised at start-up; RIDE never falls back to a different model quietly."""


class IdentityMismatchError(RideError):
    """A session snapshot made by a runtime with other weights (calibrator, prior, matcher) or
    another map than this one serves. The message names each field that differs, with both values."""


def quoted(value: object, limit: int = 64) -> str:
    """``repr(value)`` for an error message, cut to ``limit`` characters with the full length
    said: client input is quoted, never echoed whole (a 9,000-character id must not make the
    error itself too large to send)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 1]}… ({len(text)} characters)"
