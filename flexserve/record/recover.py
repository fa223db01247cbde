"""``flexserve recover``: make a recording cut short (``kill -9``, power loss) readable by every MCAP tool.

A recorder killed mid-write leaves every finished chunk on disk but no summary, index or footer.
flexserve's own reader and ``flexserve replay`` read such a file as it is; indexed readers (the
``mcap`` library's seeking reader, Foxglove's file loader) refuse it. Recovery reads the records in
file order with the ``mcap`` library's stream reader up to the first incomplete one, and writes them
to a new file with a fresh summary and index: the same schemas, channels, messages, metadata and
attachments, nothing invented. (The ``mcap`` command-line tool's ``mcap recover`` does the same.)
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer


@dataclass(frozen=True)
class Recovered:
    """What was copied, and whether the source ended in an incomplete record."""

    messages: int
    channels: int
    truncated: bool


def recover(source: Path, target: Path) -> Recovered:
    """Copy every complete record of ``source`` into a fully indexed MCAP file ``target``."""
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = 0
    truncated = False
    with open(source, "rb") as src, open(target, "wb") as dst:
        writer = Writer(dst, compression=CompressionType.ZSTD)
        started = False
        reader = StreamReader(src, validate_crcs=False)
        try:
            for record in reader.records:
                if not started:
                    header = getattr(record, "profile", None)
                    writer.start(profile=header or "", library="flexserve recover")
                    started = True
                if isinstance(record, Schema):
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), dict(record.metadata))
                elif isinstance(record, Message) and record.channel_id in channel_ids:
                    writer.add_message(channel_ids[record.channel_id], record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        except (McapError, EOFError, ValueError, OSError, RuntimeError):  # the cut: an incomplete record
            truncated = True
        if not started:
            writer.start(profile="", library="flexserve recover")
        writer.finish()
    return Recovered(messages, len(channel_ids), truncated)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="the MCAP file that was cut short")
    parser.add_argument("out", type=Path, help="where to write the recovered, indexed copy")


def run(args: argparse.Namespace) -> int:
    if args.out.resolve() == args.recording.resolve():
        print("flexserve recover: out must differ from the recording (the source is only read)", file=sys.stderr)
        return 2
    try:
        result = recover(args.recording, args.out)
    except FileNotFoundError:
        print(f"flexserve recover: {args.recording}: no such file", file=sys.stderr)
        return 2
    cut = "; the source ended in an incomplete record (cut off)" if result.truncated else ""
    print(f"flexserve recover: {result.messages} messages on {result.channels} channels -> {args.out}{cut}")
    return 0
