"""Simulated bricks as USB devices: a pyusb backend, so pyusb's own code runs.

``SimUsbBackend`` stands where libusb would: ``usb.core.find(backend=...)``,
``set_configuration()``, ``get_active_configuration()``, ``usb.util.get_string``,
``dev.reset()`` and endpoint ``write``/``read`` all go through pyusb's real
code and end up here. Each simulated brick (a ``Wire``) is one NXT on bus 1.

What this module owns:

- the NXT's USB descriptors (device, one configuration, one vendor-class
  interface with bulk OUT 0x01 and bulk IN 0x82 of 64 bytes; strings "LEGO",
  "NXT" and the Bluetooth address as the serial number), served both as
  objects (what pyusb reads from a backend) and as bytes (GET_DESCRIPTOR);
- the device side of a bulk exchange: one OUT transfer is one telegram, handed
  to ``wire.transact``; its reply waits on the IN endpoint until read;
- libusb's error semantics as pyusb shows them: ``USBTimeoutError``
  (ETIMEDOUT) when nothing arrives in time, ``USBError`` ENODEV once the brick
  is unplugged or off, EBUSY for an interface another handle holds, EPIPE
  (a stall) for control requests the device does not know.

A brick whose wire is down (``wire.drop()``, or it switched itself off) is
unplugged: it leaves ``enumerate_devices``, and a handle that saw it gone stays
dead even after ``wire.restore()``, which plugs it in again at a new address,
as a real replug does.

Latency and faults are the wire's: ``bulk_write`` runs ``wire.transact``
before it returns. A stalled brick queues no reply, so the read times out.
"""

from __future__ import annotations

import array
import errno
import itertools
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import usb.backend
from usb.core import USBError, USBTimeoutError

from .registry import all_wires, wire_for
from .wire import Wire, WireDropped

VENDOR, PRODUCT = 0x0694, 0x0002
EP_OUT, EP_IN = 0x01, 0x82
PACKET = 64  # wMaxPacketSize of both bulk endpoints; the firmware's SIZE_OF_USBBUF
LANGID = 0x0409  # US English, the one language of the string descriptors
I_MANUFACTURER, I_PRODUCT, I_SERIAL = 1, 2, 3
BUS = 1

# libusb return codes as pyusb's libusb1 backend raises them: (code, errno, text)
TIMEOUT = (-7, errno.ETIMEDOUT, "Operation timed out")
NO_DEVICE = (-4, errno.ENODEV, "No such device (it may have been disconnected)")
NOT_FOUND = (-5, errno.ENOENT, "Entity not found")
BUSY = (-6, errno.EBUSY, "Resource busy")
PIPE = (-9, errno.EPIPE, "Pipe error")
OVERFLOW = (-8, errno.EOVERFLOW, "Overflow")


def _error(kind: tuple[int, int, str]) -> USBError:
    code, err, text = kind
    return (USBTimeoutError if kind is TIMEOUT else USBError)(text, code, err)


# -- descriptors: one table per kind gives both the object and its bytes ---------------

class Descriptor:
    """A USB descriptor: the standard field names as attributes, ``pack()`` as bytes."""

    def __init__(self, layout: tuple[tuple[str, str, int], ...], **extra: Any) -> None:
        self._layout = layout
        for name, _, value in layout:
            setattr(self, name, value)
        self.extra_descriptors: list[int] = []
        for name, value in extra.items():
            setattr(self, name, value)

    def pack(self) -> bytes:
        fmt = "<" + "".join(f for _, f, _ in self._layout)
        return struct.pack(fmt, *(getattr(self, n) for n, _, _ in self._layout))


def device_descriptor() -> Descriptor:
    return Descriptor((
        ("bLength", "B", 18), ("bDescriptorType", "B", 0x01), ("bcdUSB", "H", 0x0200),
        ("bDeviceClass", "B", 0), ("bDeviceSubClass", "B", 0), ("bDeviceProtocol", "B", 0),
        ("bMaxPacketSize0", "B", 8), ("idVendor", "H", VENDOR), ("idProduct", "H", PRODUCT),
        ("bcdDevice", "H", 0x0000), ("iManufacturer", "B", I_MANUFACTURER),
        ("iProduct", "B", I_PRODUCT), ("iSerialNumber", "B", I_SERIAL),
        ("bNumConfigurations", "B", 1)))


CONFIGURATION = Descriptor((
    ("bLength", "B", 9), ("bDescriptorType", "B", 0x02), ("wTotalLength", "H", 9 + 9 + 7 + 7),
    ("bNumInterfaces", "B", 1), ("bConfigurationValue", "B", 1), ("iConfiguration", "B", 0),
    ("bmAttributes", "B", 0xC0), ("bMaxPower", "B", 0)))
INTERFACE = Descriptor((
    ("bLength", "B", 9), ("bDescriptorType", "B", 0x04), ("bInterfaceNumber", "B", 0),
    ("bAlternateSetting", "B", 0), ("bNumEndpoints", "B", 2), ("bInterfaceClass", "B", 0xFF),
    ("bInterfaceSubClass", "B", 0xFF), ("bInterfaceProtocol", "B", 0xFF),
    ("iInterface", "B", 0)))
ENDPOINTS = tuple(Descriptor((
    ("bLength", "B", 7), ("bDescriptorType", "B", 0x05), ("bEndpointAddress", "B", address),
    ("bmAttributes", "B", 0x02), ("wMaxPacketSize", "H", PACKET), ("bInterval", "B", 0)),
    bRefresh=0, bSynchAddress=0) for address in (EP_OUT, EP_IN))
CONFIGURATION_BYTES = b"".join(d.pack() for d in (CONFIGURATION, INTERFACE, *ENDPOINTS))


def string_descriptor(text: str) -> bytes:
    body = text.encode("utf-16-le")
    return bytes((2 + len(body), 0x03)) + body


def serial_number(address: bytes) -> str:
    """The USB serial number of a brick: its Bluetooth address, 12 upper-case hex digits."""
    return address[:6].hex().upper()


# -- devices and handles ---------------------------------------------------------------

class SimDevice:
    """One plug-in of a simulated brick: what ``enumerate_devices`` yields."""

    def __init__(self, wire: Wire, address: int) -> None:
        self.wire = wire
        self.bus, self.address, self.port_number = BUS, address, address
        self.gone = False  # unplugged: stays gone; a replug is a new SimDevice
        self.configuration = 1  # the host OS configures a single-configuration device
        self.claimed_by: SimHandle | None = None
        self.replies: deque[bytes] = deque()  # waiting on the IN endpoint
        self.arrived = threading.Condition()

    @property
    def serial(self) -> str:
        return serial_number(self.wire.brick.address)

    def alive(self) -> bool:
        if not self.gone and not self.wire.up:
            with self.arrived:
                self.gone = True
                self.arrived.notify_all()
        return not self.gone

    def __repr__(self) -> str:
        return f"<SimDevice {self.wire.brick.name!r} bus {self.bus} address {self.address}>"


class SimHandle:
    def __init__(self, device: SimDevice) -> None:
        self.device = device
        self.closed = False


class SimUsbBackend(usb.backend.IBackend):
    """A USB bus holding simulated NXTs.

    ``wires`` is the bricks plugged in: a list, or a function returning the
    current ones (asked at every enumeration, e.g. ``registry.all_wires``).
    """

    POLL = 0.05  # s: how often a waiting read looks whether its brick was unplugged

    def __init__(self, wires: Iterable[Wire] | Callable[[], Iterable[Wire]] = ()) -> None:
        self._source = wires if callable(wires) else list(wires).copy
        self._lock = threading.Lock()
        self._devices: dict[Wire, SimDevice] = {}
        self._addresses = itertools.count(2)  # address 1 is the root hub

    def attach(self, wire: Wire) -> None:
        """Plug one more brick in."""
        current = self._source
        self._source = lambda: [*current(), wire]

    # -- enumeration and descriptors -------------------------------------------------

    def enumerate_devices(self) -> list[SimDevice]:
        with self._lock:
            wires = list(self._source())
            for wire in list(self._devices):
                if wire not in wires:
                    self._devices.pop(wire).gone = True  # forgotten: unplugged for good
            present = []
            for wire in wires:
                device = self._devices.get(wire)
                if device is not None and not device.alive():
                    device = None
                if device is None and wire.up:
                    device = self._devices[wire] = SimDevice(wire, next(self._addresses))
                if device is not None:
                    present.append(device)
            return present

    def get_parent(self, dev: SimDevice) -> None:
        return None

    def get_device_descriptor(self, dev: SimDevice) -> Descriptor:
        desc = device_descriptor()
        desc.bus, desc.address, desc.port_number = dev.bus, dev.address, dev.port_number
        desc.port_numbers, desc.speed = (dev.port_number,), 2  # LIBUSB_SPEED_FULL: 12 Mbit/s
        return desc

    def get_configuration_descriptor(self, dev: SimDevice, config: int) -> Descriptor:
        if config != 0:
            raise _error(NOT_FOUND)
        return CONFIGURATION

    def get_interface_descriptor(self, dev: SimDevice, intf: int, alt: int,
                                 config: int) -> Descriptor:
        self.get_configuration_descriptor(dev, config)
        if intf != 0 or alt != 0:  # pyusb walks alternate settings until IndexError
            raise IndexError(f"Invalid interface index {intf}, alternate setting {alt}")
        return INTERFACE

    def get_endpoint_descriptor(self, dev: SimDevice, ep: int, intf: int, alt: int,
                                config: int) -> Descriptor:
        self.get_interface_descriptor(dev, intf, alt, config)
        if not 0 <= ep < len(ENDPOINTS):
            raise IndexError(f"Invalid endpoint index {ep}")
        return ENDPOINTS[ep]

    # -- handles, configuration, interfaces -------------------------------------------

    def _device(self, handle: SimHandle) -> SimDevice:
        if handle.closed or not handle.device.alive():
            raise _error(NO_DEVICE)
        return handle.device

    def open_device(self, dev: SimDevice) -> SimHandle:
        if not dev.alive():
            raise _error(NO_DEVICE)
        return SimHandle(dev)

    def close_device(self, dev_handle: SimHandle) -> None:
        device = dev_handle.device
        if device.claimed_by is dev_handle:
            device.claimed_by = None
        dev_handle.closed = True

    def set_configuration(self, dev_handle: SimHandle, config_value: int) -> None:
        device = self._device(dev_handle)
        if config_value not in (0, CONFIGURATION.bConfigurationValue):
            raise _error(NOT_FOUND)
        if device.claimed_by not in (None, dev_handle):
            raise _error(BUSY)  # libusb: another handle holds an interface
        device.configuration = config_value

    def get_configuration(self, dev_handle: SimHandle) -> int:
        return self._device(dev_handle).configuration

    def set_interface_altsetting(self, dev_handle: SimHandle, intf: int,
                                 altsetting: int) -> None:
        self._device(dev_handle)
        if (intf, altsetting) != (0, 0):
            raise _error(NOT_FOUND)

    def claim_interface(self, dev_handle: SimHandle, intf: int) -> None:
        device = self._device(dev_handle)
        if intf != 0 or device.configuration == 0:
            raise _error(NOT_FOUND)
        with self._lock:
            if device.claimed_by not in (None, dev_handle):
                raise _error(BUSY)  # another program (bridge) has this brick
            device.claimed_by = dev_handle

    def release_interface(self, dev_handle: SimHandle, intf: int) -> None:
        device = self._device(dev_handle)
        if intf != 0 or device.claimed_by is not dev_handle:
            raise _error(NOT_FOUND)
        device.claimed_by = None

    def reset_device(self, dev_handle: SimHandle) -> None:
        device = self._device(dev_handle)
        with device.arrived:
            device.replies.clear()  # a bus reset loses what the IN endpoint held

    def clear_halt(self, dev_handle: SimHandle, ep: int) -> None:
        self._device(dev_handle)

    def is_kernel_driver_active(self, dev_handle: SimHandle, intf: int) -> bool:
        self._device(dev_handle)
        return False  # a vendor-class interface: no kernel driver binds to an NXT

    def detach_kernel_driver(self, dev_handle: SimHandle, intf: int) -> None:
        raise _error(NOT_FOUND)

    # -- transfers --------------------------------------------------------------------

    def _claimed(self, dev_handle: SimHandle, ep: int, expected: int) -> SimDevice:
        device = self._device(dev_handle)
        if ep != expected:
            raise _error(PIPE)
        if device.claimed_by is not dev_handle:
            raise _error(NOT_FOUND)  # libusb wants the interface claimed first
        return device

    def bulk_write(self, dev_handle: SimHandle, ep: int, intf: int, data: array.array,
                   timeout: int) -> int:
        """One transfer is one telegram for the firmware; its reply waits on EP 0x82."""
        device = self._claimed(dev_handle, ep, EP_OUT)
        telegram = data.tobytes()
        try:
            reply = device.wire.transact(telegram, "usb")
        except WireDropped:
            device.alive()
            raise _error(NO_DEVICE) from None
        if reply is not None:
            with device.arrived:
                device.replies.append(reply)
                device.arrived.notify_all()
        return len(telegram)

    def bulk_read(self, dev_handle: SimHandle, ep: int, intf: int, buff: array.array,
                  timeout: int) -> int:
        """The waiting reply into ``buff``; its length. ``timeout`` in ms, 0 = forever."""
        device = self._claimed(dev_handle, ep, EP_IN)
        deadline = time.monotonic() + timeout / 1000 if timeout else float("inf")
        with device.arrived:
            while not device.replies:
                if not device.alive():
                    raise _error(NO_DEVICE)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise _error(TIMEOUT)
                device.arrived.wait(min(remaining, self.POLL))
            reply = device.replies.popleft()
        room = len(buff) * buff.itemsize
        if len(reply) > room:
            raise _error(OVERFLOW)
        memoryview(buff).cast("B")[:len(reply)] = reply
        return len(reply)

    def ctrl_transfer(self, dev_handle: SimHandle, bmRequestType: int, bRequest: int,
                      wValue: int, wIndex: int, data: array.array, timeout: int) -> int:
        """Standard requests on endpoint 0: descriptors, configuration, status."""
        device = self._device(dev_handle)
        if bmRequestType == 0x80 and bRequest == 0x06:  # GET_DESCRIPTOR
            answer = self._descriptor(device, wValue >> 8, wValue & 0xFF, wIndex)
        elif bmRequestType == 0x80 and bRequest == 0x08:  # GET_CONFIGURATION
            answer = bytes((device.configuration,))
        elif bmRequestType == 0x80 and bRequest == 0x00:  # GET_STATUS: self-powered
            answer = b"\x01\x00"
        elif bmRequestType == 0x00 and bRequest == 0x09:  # SET_CONFIGURATION
            self.set_configuration(dev_handle, wValue)
            return 0
        else:
            raise _error(PIPE)  # the device stalls what it does not know
        size = min(len(answer), len(data) * data.itemsize)
        memoryview(data).cast("B")[:size] = answer[:size]
        return size

    def _descriptor(self, device: SimDevice, kind: int, index: int, langid: int) -> bytes:
        if kind == 0x01 and index == 0:
            return device_descriptor().pack()
        if kind == 0x02 and index == 0:
            return CONFIGURATION_BYTES
        if kind == 0x03:
            if index == 0:
                return struct.pack("<BBH", 4, 0x03, LANGID)
            strings = {I_MANUFACTURER: "LEGO", I_PRODUCT: "NXT", I_SERIAL: device.serial}
            if index in strings and langid == LANGID:
                return string_descriptor(strings[index])
        raise _error(PIPE)


_shared: SimUsbBackend | None = None
_shared_lock = threading.Lock()


def registry_backend() -> SimUsbBackend:
    """The one simulated USB bus of this process: every brick of the sim registry."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = SimUsbBackend(all_wires)
        return _shared


def for_link(target: str | None) -> tuple[SimUsbBackend, str | None]:
    """``usb:NAME?backend=sim`` (registered in __init__.py): the shared bus, with the brick
    NAME plugged in on first use as ``sim:NAME`` makes it (``usb?backend=sim`` means
    ``usb:NXT?backend=sim``); ``target`` None only lists the bus (``nxtfleet scan``)."""
    from ..link.usb import address_key

    if target is None:
        return registry_backend(), None
    name = target or "NXT"
    if address_key(name) is None:
        wire_for(name)
    return registry_backend(), name
