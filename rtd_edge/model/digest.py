"""A model file's content digest: what lets a backend tell a damaged ONNX file from the one rtd-edge wrote.

Every ONNX file rtd-edge writes (export, int8 quantization, the bundle) ends with one
metadata_props entry, ``rtd_edge.content_sha256``: the sha256 of all of the file's other bytes.
Appending a top-level field is valid protobuf (a repeated field's entries may come anywhere), so
sealing never re-serialises a model and checking needs neither the onnx package nor a session.
Every backend checks each file it opens (``verify_model``): a flipped byte anywhere in weights,
graph or metadata is refused in one line naming the file, instead of silently changing the answer.
Torch-free.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from rtd_edge.model.contract import DIGEST_KEY
from rtd_edge.errors import InputError
from rtd_edge.files.inputs import content_key, open_regular_file
from rtd_edge.model.protobuf import (KEY, METADATA_PROPS, VALUE, OnnxFile, length_delimited, metadata_entries,
                                    read_onnx, view_fields)


def seal(serialized: bytes) -> bytes:
    """A serialised ModelProto with its digest entry (any older one dropped) appended."""
    entries = _digest_entries(metadata_entries(view_fields(memoryview(serialized)), len(serialized)))
    body = b"".join(_pieces_without(serialized, entries))
    digest = hashlib.sha256(body).hexdigest().encode("ascii")
    entry = length_delimited(KEY, DIGEST_KEY.encode("ascii")) + length_delimited(VALUE, digest)
    return body + length_delimited(METADATA_PROPS, entry)


def write_sealed(model, path: str | os.PathLike) -> None:
    """Write the ONNX ModelProto ``model`` to ``path``, sealed (the one way rtd-edge writes an ONNX file)."""
    Path(path).write_bytes(seal(model.SerializeToString()))


# Files verified in this process, by what identifies their bytes on disk: (device, inode, size, mtime, ctime)
# -> digest. Opening a bundle checks each graph once, not at each step that reads it (each is tens of MB); any
# write to the file changes its mtime and ctime, and so its key. Bounded: a long-running process forgets.
_VERIFIED: dict[tuple[int, ...], str] = {}
_VERIFIED_MAX = 64


def verify_model(path: str | os.PathLike) -> str:
    """The sha256 of ``path``'s content after checking it against the digest the file carries;
    InputError naming the file where it carries none or its bytes have changed since it was written."""
    with open_regular_file(path, "model file") as f:
        key = content_key(os.fstat(f.fileno()))
    if key in _VERIFIED:
        return _VERIFIED[key]
    try:
        model = read_onnx(path)   # the reading every other step takes the file's fields from
    except ValueError:
        raise InputError(f"{path}: damaged model: not a complete ONNX file") from None
    digest = _checked_digest(model, path)
    if len(_VERIFIED) >= _VERIFIED_MAX:
        _VERIFIED.clear()
    _VERIFIED[model.key] = digest
    return digest


def _checked_digest(model: OnnxFile, path: str | os.PathLike) -> str:
    """The digest of ``model``'s bytes (the file ``path``'s) without its digest entry, checked against that entry."""
    try:
        entries = _digest_entries(model.metadata_entries)
    except ValueError:
        raise InputError(f"{path}: damaged model: not a complete ONNX file") from None
    if not entries:
        raise InputError(f"{path}: carries no content digest ({DIGEST_KEY}): not written by this rtd-edge, "
                         f"or damaged; re-export it (rtd-edge export)")
    digest = hashlib.sha256()
    for piece in _pieces_without(model.view, entries):
        digest.update(piece)
    if len(entries) > 1 or entries[0][2] != digest.hexdigest().encode("ascii"):
        raise InputError(f"{path}: damaged model: its bytes differ from the content digest written with it; "
                         f"reinstall or re-export it")
    return digest.hexdigest()


def refuse_damaged(path: str | os.PathLike) -> None:
    """InputError where ``path`` carries a content digest that its bytes no longer match; a file carrying
    none, or no ONNX file at all, passes (for the caller to say why it cannot load it)."""
    try:
        sealed = bool(_digest_entries(read_onnx(path).metadata_entries))
    except ValueError:
        return
    if sealed:
        verify_model(path)


def _digest_entries(entries: list[tuple]) -> list[tuple[int, int, bytes]]:
    """(start, end, value) of each metadata_props entry (protobuf.metadata_entries') keyed DIGEST_KEY."""
    return [(start, end, value) for key, value, start, end in entries if key == DIGEST_KEY.encode("ascii")]


def _pieces_without(data: bytes | memoryview, spans: list[tuple[int, int, bytes]]) -> list[memoryview]:
    view, pieces, at = memoryview(data), [], 0
    for start, end, _ in spans:
        pieces.append(view[at:start])
        at = end
    pieces.append(view[at:])
    return pieces
