"""The MCAP file of one log and its channels: the recorder's bookkeeping of where bytes go.

:class:`LogFile` opens the file under a temporary name beside its target, opens one channel
per registry entry (:data:`marl_harvest.logging.topics.TOPICS`) and arm, each with its schema
(the SDK's own for a protobuf topic, the registry's JSON schema otherwise), takes the bytes
the recorder encodes, and on ``close`` puts the file in its place. It knows nothing of the
episode: what goes out when is the recorder's job (:mod:`marl_harvest.logging.recorder`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import foxglove
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from marl_harvest.atomic import check_output, give_plain_mode
from marl_harvest.errors import HarvestError
from marl_harvest.logging import topics as tp

#: Target uncompressed chunk size (a live recording also cuts one at each flush). Each chunk is
#: compressed alone, so smaller chunks make a bigger file: the tree episode is 84 KiB with
#: 256 KiB chunks, 103 KiB with 64 KiB, 135 KiB flushing every simulated second
#: (``benchmarks/bench_logging.py --compare``).
CHUNK_SIZE = 256 * 1024

#: The SDK message class of every protobuf schema in the registry (its schema goes in the file).
_SDK_MESSAGES: dict[str, Any] = {
    "foxglove.FrameTransforms": fm.FrameTransforms,
    "foxglove.SceneUpdate": fm.SceneUpdate,
    "foxglove.Log": fm.Log,
    "foxglove.JointStates": fm.JointStates,
}
assert set(_SDK_MESSAGES) == set(tp.PROTOBUF_SCHEMAS)

_SCHEMA_BYTES: dict[str, bytes] = {}  # title -> the JSON schema, serialised once per process

#: Writes one encoded message at a log time (ns): ``channel.base.log``.
Log = Callable[[bytes, int], None]


def _channel(name: str, topic: tp.Topic, ctx: foxglove.Context) -> foxglove.Channel:
    """A channel of registry entry ``topic``: protobuf with the SDK's own schema (it takes the
    bytes of the SDK message's ``encode()``), or JSON with the registry's schema."""
    if topic.encoding == "protobuf":
        schema = _SDK_MESSAGES[topic.schema].get_schema()
        return foxglove.Channel(name, schema=schema, message_encoding="protobuf", context=ctx)
    data = _SCHEMA_BYTES.get(topic.schema)
    if data is None:
        data = _SCHEMA_BYTES[topic.schema] = tp.schema_bytes(tp.JSON_SCHEMAS[topic.schema])
    s = foxglove.Schema(name=topic.schema, encoding="jsonschema", data=data)
    return foxglove.Channel(name, schema=s, message_encoding="json", context=ctx)


class LogFile:
    """``path``'s MCAP file for ``m`` arms, written under a temporary name until ``close``.

    ``channels[registry name]`` is the list of write functions of that entry, one per arm for a
    per-arm topic (``channels["/arm_{k}/status"][k]``), else one: ``base.log(bytes, log_time)``
    (``Channel.log``'s checks cost more than the write), looked up by topic, never by position.
    """

    def __init__(self, path: str | os.PathLike, m: int, chunk_size: int = CHUNK_SIZE) -> None:
        self.path = Path(path)
        check_output(self.path)
        # Private (concurrent recordings never mix), and held: dropping it closes the channels.
        ctx = self._ctx = foxglove.Context()
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=chunk_size, compression_threads=0
        )
        # Our own file object (the SDK closes a writer it opened from a path on helper threads,
        # which costs ~3 ms a file), under a temporary name beside the target: the target is
        # replaced only when the file is closed (see ``close``), so an old log survives a
        # failed rewrite, and a killed process leaves the readable temporary file.
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.stem}.", suffix=f".partial{self.path.suffix}",
                dir=self.path.parent,
            )  # fmt: skip
            self.partial_path = Path(tmp)
            self._file = os.fdopen(fd, "wb")
        except OSError as e:
            raise HarvestError(f"{self.path}: cannot open for writing ({e})") from None
        try:
            self._writer = foxglove.open_mcap(self._file, context=ctx, writer_options=options)
        except Exception as e:  # the SDK's errors are plain exceptions
            self._file.close()
            self.partial_path.unlink(missing_ok=True)
            raise HarvestError(f"{self.path}: cannot open for writing ({e})") from None
        try:
            self.channels: dict[str, list[Log]] = {
                topic.name: [_channel(name, topic, ctx).base.log for name in topic.names(m)]
                for topic in tp.TOPICS
            }
        except BaseException:
            self.close(finished=False)
            raise

    def metadata(self, name: str, record: dict[str, str]) -> None:
        self._writer.write_metadata(name, record)

    def attach(self, name: str, media_type: str, data: bytes, ns: int) -> None:
        """Store a file in the log (an MCAP attachment) at log time ``ns``."""
        self._writer.attach(
            log_time=ns, create_time=ns, name=name, media_type=media_type, data=data
        )

    def flush(self) -> None:
        """End the current chunk and write it out: a SIGKILL keeps everything before."""
        self._writer.flush()

    def close(self, finished: bool, error: BaseException | str | None = None) -> Path:
        """Close, then put the file in its place and return where: a ``finished`` log replaces
        the target; an interrupted one (Ctrl-C, SIGTERM) is deleted, leaving any old log as it
        was; one that aborted for another reason is kept as evidence, at the target when nothing
        is there, else beside it as ``<name>.aborted.mcap`` (``self.path`` then says where)."""
        try:
            self._writer.close()
        finally:
            self._file.close()
            tmp = self.partial_path
            if not finished and isinstance(error, KeyboardInterrupt | SystemExit):
                tmp.unlink(missing_ok=True)
            else:
                if not finished and self.path.exists():
                    self.path = self.path.with_name(f"{self.path.stem}.aborted{self.path.suffix}")
                try:
                    give_plain_mode(tmp)
                    check_output(self.path)
                    os.replace(tmp, self.path)
                except BaseException:
                    tmp.unlink(missing_ok=True)
                    raise
        return self.path
