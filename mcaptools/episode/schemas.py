"""Foxglove's published protobuf schemas, as MCAP schema records (FileDescriptorSet bytes)."""

from __future__ import annotations

import json
from functools import cache
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from google.protobuf.descriptor import FileDescriptor


def _file_descriptor_set(root: FileDescriptor) -> bytes:
    from google.protobuf import descriptor_pb2  # 15 ms to import; only writers need it

    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()
    stack = [root]
    while stack:
        fd = stack.pop()
        if fd.name in seen:
            continue
        seen.add(fd.name)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)
        stack.extend(fd.dependencies)
    return fds.SerializeToString()


@cache
def protobuf_schema(message_cls: Any) -> tuple[str, bytes]:
    """(full name, FileDescriptorSet) of a generated protobuf message class."""
    desc = message_cls.DESCRIPTOR
    return desc.full_name, _file_descriptor_set(desc.file)


def json_schema_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()
