"""Strict encoding and decoding of bus messages.

Decoding rejects wrong types, missing or unknown fields, wrong vector
lengths, NaN and infinity (JSON cannot carry them, and `null` is not a
float) with a SchemaError that says where. Encoding validates too: msgspec
would silently write NaN as `null` (docs/libraries.md), so an outgoing message
is converted back through its type before it leaves, and a bad one is
refused at the sender, where the bug is.
"""

from __future__ import annotations

from functools import cache
from typing import TypeVar

import msgspec

from .messages import Message

T = TypeVar("T", bound=Message)

_encoder = msgspec.json.Encoder()


class SchemaError(ValueError):
    """A message that does not match its schema (bad bytes, type, range or shape)."""


@cache
def _decoder(tp: type[T]) -> msgspec.json.Decoder:
    return msgspec.json.Decoder(tp)


def decode(tp: type[T], data: bytes | bytearray | memoryview) -> T:
    """Decode JSON bytes into `tp`, strictly; raise SchemaError with the reason."""
    try:
        return _decoder(tp).decode(data)
    except msgspec.DecodeError as exc:  # ValidationError is a subclass
        raise SchemaError(f"{tp.__name__}: {exc}") from None


def validate(msg: T) -> T:
    """Check a constructed message against its own type (constructors do not)."""
    try:
        return msgspec.convert(msgspec.to_builtins(msg), type(msg))
    except msgspec.ValidationError as exc:
        raise SchemaError(f"{type(msg).__name__}: {exc}") from None


def encode(msg: Message, check: bool = True) -> bytes:
    """Encode to JSON; by default validate first so NaN/inf never leave as null."""
    if check:
        validate(msg)
    return _encoder.encode(msg)
