"""The one error type for malformed ROS messages."""
from __future__ import annotations


class MessageError(ValueError):
    """A message is malformed or unsupported; the text names the message type and the problem."""
