"""A simulated drive's connection to the bus: the frames it receives and sends, and its local node.

* :func:`frame_handler` wraps every receive callback of a :class:`~drivers.sim.drive.SimDrive`:
  the drive's lock, the receive drop rules, one publish of the process values at the end, and a
  logged exception instead of a dead notifier thread.
* :class:`DriveLink` is what canopen's SDO server and EMCY producer see as their network, so every
  frame the drive sends goes through :meth:`SimDrive._transmit` (silence, transmit drop rules).
* :class:`DriveNode` is canopen's ``LocalNode`` with writes range-checked against the EDS, checked
  by the drive before they are stored and acted on after; an object declared without any default
  answers :func:`drivers.sim.od_access.fallback_value` (e.g. 0x1018 from [DeviceInfo]). Its SDO server
  (:class:`DriveSdoServer`) answers an empty string (a VISIBLE_STRING or OCTET_STRING of length 0, e.g.
  Nanotec's 0x1009 and 0x6503 defaults) as a real drive does, with a segmented upload of size 0, where
  canopen's own server aborts (0x08000024 "no data available").
* :class:`FrameFaults` (a mixin of the drive) injects bus faults: silence and dropped frames;
  :class:`DropRule` is one rule of :meth:`FrameFaults.drop_frames`.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Callable, Protocol

from canopen import objectdictionary
from canopen.node.local import LocalNode
from canopen.sdo import SdoAbortedError, SdoServer
from canopen.sdo.constants import RESPONSE_UPLOAD, SDO_STRUCT, SIZE_SPECIFIED

from drivers.cia402_objects import SdoAbortCode
from drivers.sim.od_access import fallback_value
from vsgate.errors import RequestError


class LinkedDrive(Protocol):
    """What this module uses of :class:`~drivers.sim.drive.SimDrive` (a protocol, so that this module,
    which the drive imports, does not import the drive back, not even for type checking)."""

    name: str
    _lock: object  # a threading.RLock
    _handling: bool

    def _rx_dropped(self, can_id: int, data: bytes) -> bool: ...

    def _publish(self, update: bool = True) -> None: ...

    def _transmit(self, can_id: int, data: bytes, remote: bool = False) -> None: ...

    def _before_write(self, index: int, subindex: int, value) -> None: ...

    def _after_write(self, index: int, subindex: int, value) -> None: ...


logger = logging.getLogger("drivers.sim.drive")

#: SDO abort "no data available" (CiA 301): canopen's answer for an object without any default
NO_DATA = 0x060A0023

#: a frame handler's return value: process values already updated, only notify
VALUES_CURRENT = object()


@dataclass
class DropRule:
    """Drop frames: the next ``remaining`` ones (predicate None) or all matching ``predicate``."""

    predicate: Callable[[int, bytes], bool] | None
    remaining: int | None

    def take(self, can_id: int, data: bytes) -> bool:
        if self.predicate is not None:
            return bool(self.predicate(can_id, data))
        if self.remaining:
            self.remaining -= 1
            return True
        return False


def frame_handler(fn: Callable) -> Callable:
    """Make ``fn(drive, can_id, data, timestamp)`` a canopen subscriber of the drive (see module
    docstring). ``fn`` returns False (nothing changed), :data:`VALUES_CURRENT` or None (publish)."""

    @functools.wraps(fn)
    def wrapped(self: LinkedDrive, can_id: int, data, timestamp: float) -> None:
        try:
            with self._lock:
                if self._rx_dropped(can_id, data):
                    return
                self._handling = True
                try:
                    publish = fn(self, can_id, bytes(data), timestamp)
                finally:
                    self._handling = False
                if publish is not False:
                    self._publish(update=publish is not VALUES_CURRENT)
        except Exception:  # never let one bad frame kill the notifier silently
            logger.exception("%s: error handling frame 0x%03X %s", self.name, can_id, bytes(data).hex())

    return wrapped


class DriveLink:
    """The network the node's SDO server and EMCY producer send on: the drive's :meth:`_transmit`."""

    def __init__(self, drive: LinkedDrive):
        self._drive = drive

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._drive._transmit(can_id, bytes(data), remote)


class DriveSdoServer(SdoServer):
    """canopen's SDO server, except that an object whose value is zero bytes long is uploaded as CiA 301
    allows (§7.2.4.3.3): initiate response "segmented, size indicated, 0 bytes", then one segment with 7
    unused bytes and "no more segments"; canopen's ``SdoClient`` reads that as ``b""``."""

    def init_upload(self, request) -> None:
        _, index, subindex = SDO_STRUCT.unpack_from(request)
        data = self._node.get_data(index, subindex, check_readable=True)
        if len(data):
            super().init_upload(request)  # reads the object again: cheap, and canopen's path for the rest
            return
        self._index, self._subindex = index, subindex
        response = bytearray(8)  # bytes 4-7: size 0
        SDO_STRUCT.pack_into(response, 0, RESPONSE_UPLOAD | SIZE_SPECIFIED, index, subindex)
        self._buffer = bytearray()  # segmented_upload sends the one empty, final segment
        self._toggle = 0
        self.send_response(response)


class DriveNode(LocalNode):
    """``LocalNode`` whose object dictionary accesses take the drive's lock and whose
    writes are checked before and acted on after they are stored."""

    def __init__(self, node_id: int, object_dictionary, drive: LinkedDrive):
        self._drive = drive
        super().__init__(node_id, object_dictionary)
        self.sdo = DriveSdoServer(self.sdo.rx_cobid, self.sdo.tx_cobid, self)

    def get_data(self, index: int, subindex: int, check_readable: bool = False) -> bytes:
        with self._drive._lock:
            try:
                return super().get_data(index, subindex, check_readable)
            except SdoAbortedError as exc:
                if exc.code != NO_DATA:
                    raise
                obj = self._find_object(index, subindex)  # declared, without any default
                value = fallback_value(self.object_dictionary, obj)
                if value is None:
                    raise
                return obj.encode_raw(value)

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        with self._drive._lock:
            obj = self._find_object(index, subindex)
            if check_writable and not obj.writable:
                raise SdoAbortedError(SdoAbortCode.WRITE_READ_ONLY)
            if obj.data_type in objectdictionary.NUMBER_TYPES and 8 * len(data) != len(obj):
                raise SdoAbortedError(SdoAbortCode.LENGTH)
            value = obj.decode_raw(bytes(data))
            if obj.data_type in objectdictionary.NUMBER_TYPES:
                if obj.min is not None and value < obj.min:
                    raise SdoAbortedError(SdoAbortCode.VALUE_TOO_LOW)
                if obj.max is not None and value > obj.max:
                    raise SdoAbortedError(SdoAbortCode.VALUE_TOO_HIGH)
            self._drive._before_write(index, subindex, value)
            super().set_data(index, subindex, data, check_writable)
            self._drive._after_write(index, subindex, value)


class FrameFaults:
    """Test hooks of :class:`~drivers.sim.drive.SimDrive` for a bad bus: silence, dropped frames."""

    def go_silent(self, silent: bool = True) -> None:
        """Stop (or resume) every frame this drive sends: heartbeat, TPDO, SDO answers, EMCY.
        It keeps receiving and running."""
        with self._lock:
            self._silent = bool(silent)

    def drop_frames(self, what: int | Callable[[int, bytes], bool], direction: str = "tx") -> None:
        """Drop frames: ``what`` = n drops the next n frames, a predicate
        ``(can_id, data) -> bool`` drops every matching frame until :meth:`clear_drops`.
        ``direction`` "tx" = frames this drive sends, "rx" = frames it would process."""
        if direction not in ("tx", "rx"):
            raise RequestError(f"drop_frames direction {direction!r} must be 'tx' or 'rx'")
        if callable(what):
            rule = DropRule(what, None)
        elif isinstance(what, int) and not isinstance(what, bool) and what >= 0:
            rule = DropRule(None, what)
        else:
            raise RequestError(f"drop_frames needs a frame count >= 0 or a predicate, got {what!r}")
        with self._lock:
            self._drops[direction].append(rule)

    def clear_drops(self) -> None:
        with self._lock:
            self._drops = {"tx": [], "rx": []}

    def _rx_dropped(self, can_id: int, data: bytes) -> bool:
        if self._take_drop("rx", can_id, bytes(data)):
            self.frames_dropped += 1
            return True
        return False

    def _take_drop(self, direction: str, can_id: int, data: bytes) -> bool:
        rules = self._drops[direction]
        if not rules:
            return False
        taken = any(rule.take(can_id, data) for rule in rules)
        self._drops[direction] = [r for r in rules if r.predicate is not None or r.remaining]
        return taken
