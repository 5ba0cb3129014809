"""ARCOS wire protocol: framing, commands, robot packets, units (pure, no I/O).

Submodules: `framing` (checksum, `frame`, `StreamParser`), `commands` (`Cmd`, encoders,
`decode_command`), `packets` (SIP, SYNC2 reply, CONFIG, ENCODER packets), `units` (conversion
factors, odometry, `sip_to_state`).
"""

from .commands import Cmd, Command, decode_command, encode_command, vel2_split
from .framing import Frame, ParserStats, StreamParser, checksum, frame

__all__ = ["Cmd", "Command", "Frame", "ParserStats", "StreamParser", "checksum", "decode_command",
           "encode_command", "frame", "vel2_split"]
