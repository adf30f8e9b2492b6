"""Sources (where frames come from) and sinks (where they go), behind small interfaces."""

from .sinks import FileSink, Sink, SinkOptions
from .sources import Frame, Source, StreamInfo, open_source

__all__ = ["FileSink", "Sink", "SinkOptions", "Frame", "Source", "StreamInfo", "open_source"]
