"""The one validation stack of the network's messages: msgspec schemas, checked in C, with every
failure turned into a ``ProtocolError`` that names the message, the field and the request.

Two entry points, for the two ways a message arrives:

- ``conform(obj, schema, what, rid)``: an already unpacked map (the repair messages: unpacked
  once under the item and container limits of ``pathmod.codec.unpack_limited``, then each part
  checked against its schema);
- ``decode_with(decoder, blob, what, limit)``: raw bytes decoded and checked in one pass by a
  ``msgspec.msgpack.Decoder`` (the capture side's samples and feedback, thousands a second).

What a schema cannot say (finite floats, arrays, cross-field rules) the decoders check after it,
raising the same ``ProtocolError``.
"""

from __future__ import annotations

import msgspec

from .errors import ProtocolError


def conform(obj, schema, what: str, rid: str | None = None, code: str = "invalid_field"):
    """``obj`` converted to ``schema`` (a TypedDict, Struct or type), or ProtocolError(``code``)."""
    try:
        return msgspec.convert(obj, schema)
    except msgspec.ValidationError as e:
        raise ProtocolError(code, f"invalid {what}: {e}", rid) from None
    except RecursionError:  # msgspec recurses into nested containers
        raise ProtocolError("too_large", f"{what} nests maps and lists too deep", rid) from None


def as_bytes(blob, what: str) -> bytes:
    """``blob`` as bytes, refusing anything else (``bytes(10**12)`` would allocate a terabyte)."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise ProtocolError("invalid_field", f"{what} must be bytes, got {type(blob).__name__}")
    return bytes(blob)


def decode_with(decoder, blob, what: str, limit: int, version: int = 1):
    """``decoder.decode(blob)`` (a msgspec schema, checked in C) with every failure a ProtocolError."""
    blob = as_bytes(blob, what)
    if len(blob) > limit:
        raise ProtocolError("invalid_field", f"{what} of {len(blob)} bytes exceeds the limit of {limit}")
    try:
        return decoder.decode(blob)
    except msgspec.ValidationError as e:
        if str(e).endswith("`$.v`"):
            raise ProtocolError("invalid_field", f"{what} has an unsupported protocol version (this reads {version}): {e}") from None
        raise ProtocolError("invalid_field", f"invalid {what}: {e}") from None
    except msgspec.DecodeError as e:
        raise ProtocolError("invalid_field", f"{what} is not msgpack: {e}") from None
    except RecursionError:  # msgspec recurses into nested containers (free maps nested deep)
        raise ProtocolError("invalid_field", f"{what} nests maps and lists too deep") from None
