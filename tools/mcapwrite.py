"""The recorder's MCAP writer: the file ``mcap.writer.Writer`` writes, at a fraction of its cost per message.

The recorder writes one kind of file: schemaless channels, zstd chunks, message indexes, a summary with
channels, statistics and chunk indexes. ``mcap``'s writer builds a dataclass and makes a dozen Python calls
for every message (6.5 µs a message on a 16-robot flight's ~5 700 messages a fleet second; 2.5 µs here,
docs/performance.md stop 21). Here a message is one ``struct.pack`` and two list appends into the open chunk,
and a chunk's message indexes are packed in one call each. Everything written once per chunk or once per
file (header, channels, chunk, chunk index, statistics, summary, footer) is still written by ``mcap``'s own
record classes, so the layout is the library's: tests/test_record.py checks that the two writers give the
same bytes for the same messages.
"""

from __future__ import annotations

import struct
import zlib
from typing import IO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Statistics, SummaryOffset
from mcap.writer import MCAP0_MAGIC

__all__ = ["RecordingWriter"]

# A Message record's head (MCAP spec: opcode, record length, channel id, sequence, log time, publish time).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS_LEN = 2 + 4 + 8 + 8


class RecordingWriter:
    """A chunked, zstd-compressed MCAP file of schemaless channels, written to ``stream``.

    The calls are those of ``mcap.writer.Writer`` that the recorder uses: ``start``, ``register_channel``,
    ``add_message``, ``flush`` (close the open chunk and flush the stream) and ``finish`` (the summary;
    the stream stays open).
    """

    def __init__(self, stream: IO[bytes], chunk_size: int = 1024 * 1024) -> None:
        self._stream = stream
        self._chunk_size = int(chunk_size)
        self._records = RecordBuilder()
        self._channels: list[Channel] = []
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[int]] = {}  # channel id -> [log_time, offset, ...] in this chunk
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._chunk_count = 0
        self._message_count = 0
        self._start_time = self._end_time = 0
        self._channel_counts: dict[int, int] = {}

    def start(self, profile: str = "", library: str = "formflight-recorder") -> None:
        self._stream.write(MCAP0_MAGIC)
        Header(profile, library).write(self._records)
        self._write_records()

    def register_channel(self, topic: str, message_encoding: str, schema_id: int = 0) -> int:
        """A new channel (ids from 1, in order); its record goes into the open chunk, as mcap's does."""
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        builder = RecordBuilder()
        channel.write(builder)
        self._chunk += builder.end()
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """One message into the open chunk; the chunk is closed once it holds more than ``chunk_size`` bytes."""
        chunk = self._chunk
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIELDS_LEN + len(data), channel_id, sequence,
                                    log_time, publish_time)
        chunk += data
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        counts = self._channel_counts
        counts[channel_id] = counts.get(channel_id, 0) + 1
        if len(chunk) > self._chunk_size:
            self._finish_chunk()

    def flush(self) -> None:
        """Close the open chunk (if it has a message) and flush the stream (no fsync)."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end and the summary (schemas, channels, statistics, chunk indexes)."""
        self._finish_chunk()
        DataEnd(0).write(self._records)
        self._write_records()
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            start = summary.count
            for r in records:
                r.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        group(Opcode.SCHEMA, ())
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=0, channel_count=len(self._channels), channel_message_counts=self._channel_counts,
            chunk_count=self._chunk_count, message_count=self._message_count, metadata_count=0,
            message_start_time=self._start_time, message_end_time=self._end_time, schema_count=0)])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, ())
        group(Opcode.METADATA_INDEX, ())
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start if data else 0,
                                     summary_offset_start), zlib.crc32(data))
        self._stream.write(data)
        Footer(summary_start=summary_start if data else 0, summary_offset_start=summary_offset_start,
               summary_crc=crc).write(self._records)
        self._write_records()
        self._stream.write(MCAP0_MAGIC)

    def _write_records(self) -> None:
        self._stream.write(self._records.end())

    def _finish_chunk(self) -> None:
        if self._chunk_messages == 0:
            return
        raw = self._chunk  # compressed and checksummed as it is (no copy); a new one is started below
        compressed = zstandard.compress(raw)
        start, end = self._chunk_start, self._chunk_end
        if self._message_count == 0:
            self._start_time, self._end_time = start, end
        else:
            self._start_time, self._end_time = min(self._start_time, start), max(self._end_time, end)
        self._message_count += self._chunk_messages
        self._chunk_count += 1
        chunk_offset = self._stream.tell()
        Chunk(compression="zstd", data=compressed, message_start_time=start, message_end_time=end,
              uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw)).write(self._records)
        chunk_length = self._records.count
        self._write_records()
        index_start = self._stream.tell()
        index_offsets: dict[int, int] = {}
        parts: list[bytes] = []
        at = 0
        for channel_id, entries in self._chunk_index.items():
            index_offsets[channel_id] = index_start + at
            n = len(entries) // 2
            part = struct.pack(f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 2 + 4 + 16 * n, channel_id, 16 * n, *entries)
            parts.append(part)
            at += len(part)
        self._stream.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=index_offsets, message_index_length=at,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(raw)))
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_messages = 0
