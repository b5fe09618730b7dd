"""The ZeroMQ stream from the decoder to the tracking worker and back to the service.

:mod:`rig.stream.wire` defines the versioned multipart wire format;
:mod:`rig.stream.channels` the sockets (lossless credit-based scans, lossy
previews, events).
"""

from rig.stream.channels import (
    LOCALHOST,
    ChannelClosed,
    EventReceiver,
    EventSender,
    HeartbeatThread,
    PreviewPublisher,
    PreviewSubscriber,
    ScanClient,
    ScanServer,
    process_alive,
)
from rig.stream.wire import KINDS, WIRE_VERSION, Message, WireError, decode, encode, topic_of

__all__ = ["WIRE_VERSION", "KINDS", "Message", "WireError", "encode", "decode", "topic_of", "ScanServer",
           "ScanClient", "PreviewPublisher", "PreviewSubscriber", "EventSender", "EventReceiver", "HeartbeatThread", "ChannelClosed",
           "LOCALHOST", "process_alive"]
