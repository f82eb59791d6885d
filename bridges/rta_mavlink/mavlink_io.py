"""MAVLink 2 links of the bridge: opening an endpoint, signing, and writing a message unchanged.

A :class:`Link` is one side of the proxy (the offboard controller's, or the
autopilot's): a pymavlink connection string (``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, a serial device
``/dev/ttyUSB0,57600``), optionally signed.

Why the framing is our own (:func:`frame`): pymavlink packs a message with the
*sending* connection's system id, component id and sequence number. A proxy must
keep the original sender's; so a forwarded message is written as the exact bytes
that arrived, and where the outgoing link signs, the same header (sequence,
system and component ids), the same payload and a fresh CRC (the signed flag is
part of the CRC'd header) with this link's signature.

Signing (MAVLink 2, ``SHA-256(key ‖ frame ‖ link id ‖ timestamp)[:6]``): a
link with a key signs what it sends and, where ``require`` is set (the default
with a key), rejects every incoming message that is not signed with that key
(pymavlink checks it: an unsigned or badly signed message is ``BAD_DATA``, which
the bridge counts and drops). The key file holds the 32-byte secret, either as
64 hexadecimal digits or as the 32 raw bytes.
"""

from __future__ import annotations

import hashlib
import os
import struct
import threading
import time
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing (signing, 24-bit ids) before pymavlink loads a dialect

from pymavlink import mavutil  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

if mavutil.mavlink is None or mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect(mavutil.current_dialect or "ardupilotmega")
mavlink = mavutil.mavlink

V2_MAGIC = 253
V1_MAGIC = 254
V2_HEADER_LEN = 10
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
_SIGNING_EPOCH = 1420070400  # 1 January 2015, the MAVLink signing epoch


class LinkError(ValueError):
    """A link that cannot be opened or a key file that cannot be read (names the setting and the fix)."""

    def __init__(self, setting: str, message: str):
        super().__init__(f"{setting}: {message}")
        self.setting = setting


def read_key(path: str, setting: str = "--key") -> bytes:
    """The 32-byte signing secret in ``path`` (64 hex digits, or 32 raw bytes)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise LinkError(setting, f"cannot read the signing key file {path!r}: {exc.strerror}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise LinkError(setting, f"{path!r} holds {len(data)} bytes: a signing key file holds 64 hexadecimal digits "
                             "or the 32 raw bytes of the secret (e.g. `python -c \"import os;print(os.urandom(32).hex())\" > key`)")


class Signer:
    """Signs outgoing frames with one key and link id; the timestamp (10 µs since 2015) never repeats."""

    def __init__(self, key: bytes, link_id: int = 0):
        if len(key) != 32:
            raise LinkError("key", f"a MAVLink signing key is 32 bytes, got {len(key)}")
        self.key = bytes(key)
        self.link_id = int(link_id) & 0xFF
        self._timestamp = 0

    def signature(self, buf: bytes | bytearray) -> bytes:
        now = int((time.time() - _SIGNING_EPOCH) * 1e5)
        self._timestamp = max(now, self._timestamp + 1)
        tail = struct.pack("<BQ", self.link_id, self._timestamp)[:7]
        return tail + hashlib.sha256(self.key + bytes(buf) + tail).digest()[:6]


def crc_extra_of(msg_id: int, buf: bytes) -> int | None:
    """The CRC extra of message ``msg_id``: the dialect's, else the one the frame's own CRC implies (a
    message this dialect does not know keeps its CRC right when re-framed); None if none fits."""
    known = mavlink.mavlink_map.get(msg_id)
    if known is not None:
        return known.crc_extra
    if buf[0] != V2_MAGIC:
        return None
    end = V2_HEADER_LEN + buf[1]
    want = struct.unpack("<H", buf[end:end + 2])[0]
    for extra in range(256):
        crc = x25crc(bytearray(buf[1:end]))
        crc.accumulate(bytes([extra]))
        if crc.crc == want:
            return extra
    return None


def frame(msg_id: int, seq: int, sysid: int, compid: int, payload: bytes, crc_extra: int,
          signer: Signer | None = None) -> bytes:
    """A MAVLink 2 frame with the given header fields (trailing zero bytes of the payload trimmed, as
    MAVLink 2 does), signed by ``signer`` if given."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    payload = bytes(payload[:plen])
    flags = IFLAG_SIGNED if signer is not None else 0
    buf = bytearray(struct.pack("<BBBBBBBHB", V2_MAGIC, plen, flags, 0, seq & 0xFF, sysid & 0xFF, compid & 0xFF,
                                msg_id & 0xFFFF, msg_id >> 16))
    buf += payload
    crc = x25crc(buf[1:])
    crc.accumulate(bytes([crc_extra]))
    buf += struct.pack("<H", crc.crc)
    if signer is not None:
        buf += signer.signature(buf)
    return bytes(buf)


def payload_of(buf: bytes | bytearray) -> bytes:
    """The payload bytes of a MAVLink 1 or 2 frame."""
    start = V2_HEADER_LEN if buf[0] == V2_MAGIC else 6
    return bytes(buf[start:start + buf[1]])


_SCRATCH = mavlink.MAVLink(None)  # packs a message the bridge makes, for its payload only


def encode_payload(msg) -> bytes:
    """The payload of a message object (e.g. ``mavlink.MAVLink_statustext_message(...)``)."""
    return payload_of(msg.pack(_SCRATCH))


@dataclass(frozen=True)
class LinkSpec:
    """One side of the proxy: its connection string and its signing."""

    name: str  # "offboard" or "autopilot": named in errors and STATUSTEXTs
    url: str
    key_file: str | None = None
    require_signing: bool = True  # with a key: reject unsigned incoming messages
    link_id: int = 0


class Link:
    """An open MAVLink endpoint: reads messages, writes frames (one writer at a time)."""

    def __init__(self, spec: LinkSpec):
        self.spec = spec
        self.name = spec.name
        self.signer: Signer | None = None
        key = read_key(spec.key_file, f"{spec.name} key") if spec.key_file else None
        try:
            self.conn = mavutil.mavlink_connection(spec.url, source_system=255, source_component=0,
                                                   autoreconnect=True)
        except Exception as exc:  # noqa: BLE001 - pymavlink raises anything from socket errors to ValueError
            raise LinkError(f"{spec.name} endpoint", f"cannot open {spec.url!r} ({type(exc).__name__}: {exc}); "
                            "use udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or DEVICE,BAUD") from None
        if key is not None:
            self.signer = Signer(key, spec.link_id)
            # pymavlink verifies incoming signatures; without an allow-unsigned callback it rejects the rest
            self.conn.setup_signing(key, sign_outgoing=False,
                                    allow_unsigned_callback=None if spec.require_signing else (lambda mav, msg_id: True),
                                    link_id=spec.link_id)
        self._write_lock = threading.Lock()
        self.rejected = 0  # incoming frames refused (bad data, unsigned or badly signed where required)
        self.sent = 0

    @property
    def requires_signing(self) -> bool:
        return self.signer is not None and self.spec.require_signing

    def recv(self, timeout: float):
        """The next message (pymavlink object), or None after ``timeout`` s. ``BAD_DATA`` (including a
        rejected signature) is counted and dropped."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self.conn.recv_msg()
            if msg is not None:
                if msg.get_type() == "BAD_DATA":
                    self.rejected += 1
                    continue
                return msg
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.conn.select(min(left, 0.05))

    def forward(self, msg) -> bool:
        """Write ``msg`` as it arrived (another link's message): the exact bytes, or on a signing link the
        same header and payload signed with this link's key. False if it cannot be (a MAVLink 1 frame, or an
        unknown message whose CRC extra nothing gives, on a signing link)."""
        buf = msg.get_msgbuf()
        if self.signer is None:
            return self.write(bytes(buf))
        if not buf or buf[0] != V2_MAGIC:
            return False
        hdr = msg.get_header()
        msg_id = buf[7] | (buf[8] << 8) | (buf[9] << 16)
        extra = crc_extra_of(msg_id, bytes(buf))
        if extra is None:
            return False
        return self.write_frame(msg_id, hdr.seq, hdr.srcSystem, hdr.srcComponent, payload_of(buf), extra)

    def send_message(self, msg, sysid: int, compid: int, seq: int) -> bool:
        """Write a message the bridge made, with the given header fields (signed on a signing link)."""
        cls = type(msg)  # the class's id: STATUSTEXT has a field named ``id`` of its own
        return self.write_frame(cls.id, seq, sysid, compid, encode_payload(msg), cls.crc_extra)

    def write_frame(self, msg_id: int, seq: int, sysid: int, compid: int, payload: bytes, crc_extra: int) -> bool:
        with self._write_lock:  # the signer's timestamp and the socket: one frame at a time
            buf = frame(msg_id, seq, sysid, compid, payload, crc_extra, self.signer)
            return self._write_locked(buf)

    def write(self, buf: bytes) -> bool:
        with self._write_lock:
            return self._write_locked(buf)

    def _write_locked(self, buf: bytes) -> bool:
        try:
            self.conn.write(buf)
        except OSError:
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001 - closing twice, or a socket already gone
            pass
