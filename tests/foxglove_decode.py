"""The recording's messages decoded as a Foxglove or `mcap` reader decodes them: protobuf through
mcap-protobuf-support with the descriptors of the message's Schema, JSON parsed; each as a dict
(field names as in the schema, bytes in base64, enums as numbers), whichever encoding it had."""

from __future__ import annotations

import json
from typing import Any

from google.protobuf.json_format import MessageToDict
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

# per schema content: a DecoderFactory keys its types by schema id, which is only unique in one file
_DECODERS: dict[tuple[str, bytes], Any] = {}


def as_dict(proto) -> dict:
    return MessageToDict(proto, preserving_proto_field_name=True, use_integers_for_enums=True,
                         always_print_fields_with_no_presence=True)


def decode(message_encoding: str, schema: Schema | None, data: bytes) -> dict:
    """One message's `data` as a dict; protobuf needs its `schema` (an mcap Schema record)."""
    if message_encoding == "json":
        return json.loads(data)
    assert message_encoding == "protobuf" and schema is not None and schema.encoding == "protobuf", message_encoding
    key = (schema.name, bytes(schema.data))
    if key not in _DECODERS:
        _DECODERS[key] = DecoderFactory().decoder_for(message_encoding, schema)
    return as_dict(_DECODERS[key](data))
