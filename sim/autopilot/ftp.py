"""MAVFTP (FILE_TRANSFER_PROTOCOL) refused at once, so that a ground station falls back to PARAM_* at once.

ArduPilot serves its parameters as ``@PARAM/param.pck`` over MAVFTP; MAVProxy asks for that file first and
reads the parameters one PARAM_VALUE at a time only when the transfer fails, after its retries time out
(many seconds) if the vehicle says nothing. The simulated vehicle has no file system: every request but
"reset sessions" and "terminate session" is answered at once with a NAK (ERR_FileNotFound for opens and
listings, ERR_UnknownCommand for the rest), which MAVProxy takes as a failed transfer.

Payload layout (MAVLink FTP): seq u16, session u8, opcode u8, size u8, req_opcode u8, burst_complete u8,
padding u8, offset u32, data[239].
"""

from __future__ import annotations

import struct

HEADER = struct.Struct("<HBBBBBBI")
PAYLOAD_BYTES = 251
OP_TERMINATE_SESSION, OP_RESET_SESSIONS, OP_LIST_DIRECTORY, OP_OPEN_FILE_RO = 1, 2, 3, 4
OP_OPEN_FILE_WO, OP_CREATE_FILE = 11, 6
OP_ACK, OP_NAK = 128, 129
ERR_FAIL, ERR_UNKNOWN_COMMAND, ERR_FILE_NOT_FOUND = 1, 4, 10
NOT_FOUND_OPS = {OP_LIST_DIRECTORY, OP_OPEN_FILE_RO, OP_OPEN_FILE_WO, OP_CREATE_FILE}


def ftp_refusal(payload) -> list[int] | None:
    """The reply payload (251 bytes) to one request payload; None for a reply or a malformed request."""
    data = bytes(payload)
    if len(data) < HEADER.size:
        return None
    seq, session, opcode, *_ = HEADER.unpack_from(data)
    if opcode in (OP_ACK, OP_NAK):
        return None  # a reply, not a request: nothing to answer
    if opcode in (OP_TERMINATE_SESSION, OP_RESET_SESSIONS):
        reply, body = OP_ACK, b""
    else:
        reply = OP_NAK
        body = bytes([ERR_FILE_NOT_FOUND if opcode in NOT_FOUND_OPS else ERR_UNKNOWN_COMMAND])
    header = HEADER.pack((seq + 1) & 0xFFFF, session, reply, len(body), opcode, 0, 0, 0)
    return list((header + body).ljust(PAYLOAD_BYTES, b"\0"))
