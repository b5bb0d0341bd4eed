"""Recordings: the MCAP format (FORMAT.md), writer, reader, recovery, replay and exports.

Public surface:
    Recorder                 write a recording without blocking the acquisition loop
    open, Recording          read one: channels as numpy arrays, events, metadata, CAN
    check, recover           is a file complete; rebuild one that was cut off
    RecordingError           every problem with a file, naming the file
"""

from recordings.errors import RecordingError
from recordings.reader import Channel, Event, Recording, open
from recordings.reader import open as open_recording
from recordings.recovery import CheckReport, check, recover
from recordings.writer import ChannelHandle, Recorder

__all__ = ["Channel", "ChannelHandle", "CheckReport", "Event", "Recorder", "Recording",
           "RecordingError", "check", "open", "open_recording", "recover"]
