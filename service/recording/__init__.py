"""Recording to MCAP: the writer (the server's Recorder), the crash-tolerant reader, the layout."""
from ffcomp.service.recording.layout import KINDS, SERVER_EVENTS_TOPIC, log_files, parse_topic, topic_for
from ffcomp.service.recording.writer import McapRecorder

__all__ = ["KINDS", "SERVER_EVENTS_TOPIC", "McapRecorder", "log_files", "parse_topic", "topic_for"]
