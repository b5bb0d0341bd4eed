"""Schemas of every prvbench topic, embedded in each file (see FORMAT.md).

Sample blocks are protobuf (``prvbench.SampleBlock``, schema encoding ``protobuf``:
a FileDescriptorSet), so the official MCAP readers and Foxglove decode them without
prvbench. Everything low-rate (events, CAN frames, decoded CAN signals, loop
statistics) is ``json`` with a ``jsonschema`` schema.
"""

from __future__ import annotations

import json
from functools import cache

from google.protobuf import descriptor_pb2

PROFILE = "prvbench"
FORMAT_VERSION = "2"   # 2: data-section and summary CRCs always written
# 3: sample blocks may hold values_f32delta (written only with that codec; a float32
# recording stays format 2, readable by every prvbench since)
KNOWN_FORMAT_VERSIONS = ("1", "2", "3")

SAMPLE_BLOCK = "prvbench.SampleBlock"
EVENT = "prvbench.Event"
CAN_FRAME = "prvbench.CanFrameBlock"
CAN_SIGNALS = "prvbench.CanSignalBlock"
LOOP_STATS = "prvbench.LoopStats"

TOPIC_EVENTS = "/events"
TOPIC_CAN_FRAMES = "/can/frames"
TOPIC_CAN_SIGNALS = "/can/signals"
TOPIC_LOOP_STATS = "/loop/stats"
# the CAN database the frames were decoded with, kept in the recording as an attachment
# (metadata prvbench.can names it and its SHA-256), so its frames decode without the rig
DBC_MEDIA_TYPE = "text/x-dbc"
DBC_ENCODING = "cp1252"       # how a DBC's bytes are text (cantools' default for DBC)
CAN_METADATA = "prvbench.can"
RECORDING_METADATA = "prvbench.recording"   # every recording's first: format, codec, start
RUN_METADATA = "prvbench.run"               # a knock's run (kind: bench or simulation)
END_METADATA = "prvbench.end"               # how it ended, written when its writer closes
RECOVERED_METADATA = "prvbench.recovered"   # a file rebuilt by recordings.recover
TWIN_PARAMETERS_METADATA = "prvbench.twin_parameters"   # the twin a knock is judged with
# how the bench's CAN path fared while a recording was open: the gateway reader's
# counters over it (frames, frames lost by the alive counters, undecodable, error frames)
CAN_PATH_METADATA = "prvbench.can_path"
SAMPLE_SOURCES = ("daq", "twin", "residual")  # topic prefix of sample blocks

# SampleBlock field numbers (wire format written by recordings.encoding).
F_CHANNEL, F_UNIT, F_RATE, F_FIRST_INDEX, F_VALUES, F_SOURCE = 1, 2, 3, 4, 5, 6
F_VALUES_F32DELTA = 7


@cache
def sample_block_descriptor() -> bytes:
    """FileDescriptorSet of ``prvbench.SampleBlock`` (proto3; ``values`` is packed)."""
    F = descriptor_pb2.FieldDescriptorProto
    msg = descriptor_pb2.DescriptorProto(name="SampleBlock")
    for name, num, typ, label in (
        ("channel", F_CHANNEL, F.TYPE_STRING, F.LABEL_OPTIONAL),
        ("unit", F_UNIT, F.TYPE_STRING, F.LABEL_OPTIONAL),
        ("rate_hz", F_RATE, F.TYPE_DOUBLE, F.LABEL_OPTIONAL),
        ("first_index", F_FIRST_INDEX, F.TYPE_UINT64, F.LABEL_OPTIONAL),
        ("values", F_VALUES, F.TYPE_FLOAT, F.LABEL_REPEATED),
        ("source", F_SOURCE, F.TYPE_STRING, F.LABEL_OPTIONAL),
        ("values_f32delta", F_VALUES_F32DELTA, F.TYPE_BYTES, F.LABEL_OPTIONAL),
    ):
        msg.field.add(name=name, number=num, type=typ, label=label, json_name=name)
    fd = descriptor_pb2.FileDescriptorProto(
        name="prvbench/sample_block.proto", package="prvbench", syntax="proto3",
        message_type=[msg])
    return descriptor_pb2.FileDescriptorSet(file=[fd]).SerializeToString()


def _obj(props: dict, required: list[str], title: str) -> bytes:
    return json.dumps({"$schema": "https://json-schema.org/draft/2020-12/schema",
                       "title": title, "type": "object", "properties": props,
                       "required": required}).encode()


NUM = {"type": "number"}
INT = {"type": "integer"}
STR = {"type": "string"}

JSON_SCHEMAS: dict[str, bytes] = {
    EVENT: _obj({"kind": STR, "t_s": {**NUM, "description": "s since acquisition start"},
                 "sample_index": INT, "message": STR, "data": {"type": "object"}},
                ["kind", "t_s", "message"], EVENT),
    CAN_FRAME: _obj({"t_s": {"type": "array", "items": NUM,
                             "description": "s on the DAQ sample clock (host arrival time "
                                            "mapped, see metadata prvbench.clock)"},
                     "arbitration_id": {"type": "array", "items": INT},
                     "is_extended_id": {"type": "array", "items": {"type": "boolean"}},
                     "dlc": {"type": "array", "items": INT},
                     "data": {"type": "array", "items": STR, "description": "payloads, hex"},
                     "direction": {"type": "array", "items": {"enum": ["rx", "tx"]}},
                     "channel": {"type": "array", "items": STR},
                     "decoded": {"type": "array", "items": {"type": "boolean"}},
                     "interface_timestamp": {
                         "type": "array", "items": {"type": ["number", "null"]},
                         "description": "the CAN interface's own timestamp (python-can "
                                        "msg.timestamp: epoch or adapter clock), as given"},
                     "error_frame": {"type": "array", "items": {"type": "boolean"}}},
                    ["t_s", "arbitration_id", "dlc", "data", "direction"], CAN_FRAME),
    CAN_SIGNALS: _obj({"t_s": {"type": "array", "items": NUM},
                       "message": {"type": "array", "items": STR},
                       "signals": {"type": "array", "items": {"type": "object"}}},
                      ["t_s", "message", "signals"], CAN_SIGNALS),
    LOOP_STATS: _obj({"t_s": NUM, "chunk_period_s": NUM, "proc_p50_s": NUM,
                      "proc_p99_s": NUM, "proc_max_s": NUM, "queue_depth": INT,
                      "twin_queue_depth": INT, "utilisation_p99": NUM,
                      "dropped_samples": INT, "twin_lag_s": NUM},
                     ["t_s"], LOOP_STATS),
}
