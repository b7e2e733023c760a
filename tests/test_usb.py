"""The usb link through pyusb's real code, against simulated NXTs on a simulated bus."""

from __future__ import annotations

import errno
import threading
import time
import uuid
from collections.abc import Iterator

import pytest
import usb.control
import usb.core
import usb.util

from nxtfleet.bridge.client import Brick
from nxtfleet.bridge.link import LinkLost, LinkTimeout, LinkURLError, open_link
from nxtfleet.bridge.link.usb import UsbLink, find_bricks
from nxtfleet.bridge.protocol import EmptyMailboxError, NoActiveProgramError
from nxtfleet.bridge.sim import registry
from nxtfleet.bridge.sim.brick import SimBrick
from nxtfleet.bridge.sim.clock import ManualClock
from nxtfleet.bridge.sim.outputs import NOMINAL_MV
from nxtfleet.bridge.sim.usb_backend import SimUsbBackend
from nxtfleet.bridge.sim.wire import Wire

NXT = {"idVendor": 0x0694, "idProduct": 0x0002}


def fresh_name() -> str:
    return "u" + uuid.uuid4().hex[:8]


def colons(address: bytes) -> str:
    return ":".join(f"{b:02X}" for b in address)


@pytest.fixture
def wires() -> list[Wire]:
    return [Wire(SimBrick(fresh_name())), Wire(SimBrick(fresh_name()))]


@pytest.fixture
def bus(wires: list[Wire]) -> SimUsbBackend:
    return SimUsbBackend(wires)


@pytest.fixture
def reg_name() -> Iterator[str]:
    name = fresh_name()
    yield name
    registry.forget(name)


def device_info_count(wire: Wire) -> int:
    return len(wire.brick.arrivals_of("get_device_info"))


def wait_program(brick: Brick, timeout: float = 5.0) -> str:
    deadline = time.monotonic() + timeout
    while True:
        try:
            return brick.get_current_program_name()["file_name"]
        except NoActiveProgramError:
            assert time.monotonic() < deadline, "echo.rxe never started"
            time.sleep(0.005)


def echoed(brick: Brick, box: int, timeout: float = 5.0) -> bytes:
    """The next message of response box ``box`` once echo.rxe (polling its inboxes every
    5 ms on the VM) has put one there."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return brick.message_read(remote_inbox=box, remove=True)["message"]
        except EmptyMailboxError:
            assert time.monotonic() < deadline, f"nothing arrived in box {box}"
            time.sleep(0.002)


def exercise(brick: Brick) -> None:
    """Real commands, asserted on the values the simulated firmware gives."""
    voltage = brick.get_battery_level()["voltage"]  # nominal, less what running motors drew
    assert NOMINAL_MV - 10 <= voltage <= NOMINAL_MV, voltage  # (outputs.DRAIN_MV_PER_POWER_S)
    brick.set_output_state(port="A", power=75, mode="MOTORON", run_state="RUNNING",
                           tacho_limit=0)  # a no-reply telegram
    state = brick.get_output_state(port="A")
    assert (state["port"], state["power"], state["mode"], state["run_state"]) == (0, 75, 1, 0x20)
    brick.set_output_state(port="A", power=0, mode="BRAKE", run_state="IDLE")
    brick.start_program(file_name="echo.rxe")
    assert wait_program(brick) == "echo.rxe"
    brick.message_write(inbox=1, message="x")
    assert echoed(brick, 11) == b"x"
    with pytest.raises(EmptyMailboxError):  # removed: the response box is empty now
        brick.message_read(remote_inbox=11, remove=True)
    brick.stop_program()


# -- (a) picking a brick by its ID, and running commands through it ---------------------

@pytest.mark.parametrize("how", ["name", "address", "bare", "lower"])
def test_usb_link_picks_each_brick(bus: SimUsbBackend, wires: list[Wire], how: str) -> None:
    for wire, other in (wires, wires[::-1]):
        brick = wire.brick
        ident = {"name": brick.name, "address": colons(brick.address),
                 "bare": brick.address.hex().upper(), "lower": brick.address.hex()}[how]
        asked = [device_info_count(w) for w in wires]
        with Brick(open_link(f"usb:{ident}", backend=bus)) as nxt:
            assert isinstance(nxt.link, UsbLink) and nxt.link.type == "usb"
            if how != "name":  # the serial number is the address: found without a telegram
                assert [device_info_count(w) for w in wires] == asked
            info = nxt.get_device_info()
            assert info["brick_name"] == brick.name
            assert info["bt_address"] == colons(brick.address)
            exercise(nxt)
        assert other.brick.outputs.motors[0].state(0)["power"] == 0  # the other was not driven
        assert other.brick.program is None


def test_usb_link_without_id_takes_the_first(bus: SimUsbBackend, wires: list[Wire]) -> None:
    with Brick(open_link("usb", backend=bus)) as nxt:
        assert nxt.get_device_info()["brick_name"] == wires[0].brick.name


def test_second_link_to_a_claimed_brick_is_refused(bus: SimUsbBackend,
                                                   wires: list[Wire]) -> None:
    name = wires[0].brick.name
    with open_link(f"usb:{name}", backend=bus), \
            pytest.raises(LinkLost, match="in use by another program"):
        open_link(f"usb:{name}", backend=bus)
    with Brick(open_link(f"usb:{name}", backend=bus)) as nxt:  # released on close
        assert nxt.get_battery_level()["voltage"] == 9000


# -- (b) what pyusb itself sees --------------------------------------------------------

def test_pyusb_sees_nxt_descriptors(bus: SimUsbBackend, wires: list[Wire]) -> None:
    devices = list(usb.core.find(find_all=True, backend=bus, **NXT))
    assert len(devices) == 2
    assert usb.core.find(backend=bus, idVendor=0x0694, idProduct=0x0003) is None
    for dev, wire in zip(devices, wires, strict=True):
        assert (dev.bcdUSB, dev.bcdDevice, dev.bDeviceClass, dev.bMaxPacketSize0) == (
            0x0200, 0x0000, 0, 8)
        assert (dev.bus, dev.bNumConfigurations) == (1, 1)
        assert usb.util.get_string(dev, dev.iManufacturer) == "LEGO"
        assert usb.util.get_string(dev, dev.iProduct) == "NXT"
        assert usb.util.get_string(dev, dev.iSerialNumber) == wire.brick.address.hex().upper()
        assert dev.langids == (0x0409,)
        assert (dev.manufacturer, dev.product) == ("LEGO", "NXT")
        raw = usb.control.get_descriptor(dev, 18, usb.util.DESC_TYPE_DEVICE, 0).tobytes()
        assert raw == bytes.fromhex("120100020000000894060200000001020301")
        cfg = dev[0]
        assert (cfg.bConfigurationValue, cfg.bmAttributes, cfg.bMaxPower,
                cfg.bNumInterfaces, cfg.wTotalLength) == (1, 0xC0, 0, 1, 32)
        interfaces = list(cfg)
        assert len(interfaces) == 1
        intf = interfaces[0]
        assert (intf.bInterfaceNumber, intf.bAlternateSetting, intf.bInterfaceClass,
                intf.bInterfaceSubClass, intf.bInterfaceProtocol) == (0, 0, 0xFF, 0xFF, 0xFF)
        assert [(e.bEndpointAddress, e.bmAttributes, e.wMaxPacketSize) for e in intf] == [
            (0x01, usb.util.ENDPOINT_TYPE_BULK, 64), (0x82, usb.util.ENDPOINT_TYPE_BULK, 64)]
        assert "ENDPOINT 0x82: Bulk IN" in str(dev)  # pyusb's full descriptor dump works


def test_pyusb_transfers_one_telegram_each(bus: SimUsbBackend, wires: list[Wire]) -> None:
    dev = usb.core.find(backend=bus, **NXT)
    dev.reset()
    dev.set_configuration()
    assert dev.get_active_configuration().bConfigurationValue == 1
    out, inp = dev.get_active_configuration()[(0, 0)]
    assert out.write(b"\x00\x0b", 1000) == 2  # GETBATTERYLEVEL
    assert inp.read(64, 1000).tobytes() == bytes.fromhex("020b00") + (9000).to_bytes(2, "little")
    out.write(b"\x80\x03\xb8\x01\xc8\x00", 1000)  # PLAYTONE, no reply
    assert list(wires[0].brick.tones) == [(440, 200)]
    t0 = time.monotonic()
    with pytest.raises(usb.core.USBTimeoutError) as timeout:
        inp.read(64, 100)
    assert timeout.value.errno == errno.ETIMEDOUT and timeout.value.backend_error_code == -7
    assert 0.09 <= time.monotonic() - t0 < 2.0
    usb.util.dispose_resources(dev)


def test_find_bricks(bus: SimUsbBackend, wires: list[Wire]) -> None:
    found = find_bricks(bus)
    assert [b["serial"] for b in found] == [w.brick.address.hex().upper() for w in wires]
    assert [b["bt_address"] for b in found] == [colons(w.brick.address) for w in wires]
    assert [b["url"] for b in found] == [f"usb:{colons(w.brick.address)}" for w in wires]
    assert all(b["bus"] == 1 for b in found)
    assert len({b["address"] for b in found}) == 2
    assert "name" not in found[0] and device_info_count(wires[0]) == 0
    named = find_bricks(bus, names=True)
    assert [b["name"] for b in named] == [w.brick.name for w in wires]


# -- (c) no brick with that ID ---------------------------------------------------------

def test_no_matching_name_lists_what_was_found(bus: SimUsbBackend, wires: list[Wire]) -> None:
    with pytest.raises(LinkLost) as lost:
        open_link("usb:nosuchbrick", backend=bus)
    message = str(lost.value)
    assert "'nosuchbrick'" in message
    for wire in wires:
        assert repr(wire.brick.name) in message and colons(wire.brick.address) in message
    with Brick(open_link(f"usb:{wires[0].brick.name}", backend=bus)) as nxt:  # all released
        assert nxt.get_battery_level()["voltage"] == 9000


def test_no_matching_address_costs_no_telegram(bus: SimUsbBackend, wires: list[Wire]) -> None:
    with pytest.raises(LinkLost) as lost:
        open_link("usb:00:16:53:00:00:01", backend=bus)
    for wire in wires:
        assert colons(wire.brick.address) in str(lost.value)
        assert device_info_count(wire) == 0


def test_empty_bus_and_missing_libusb(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(LinkLost, match="no NXT on USB"):
        open_link("usb", backend=SimUsbBackend([]))

    def no_backend(**_: object) -> None:
        raise usb.core.NoBackendError("No backend available")

    monkeypatch.setattr(usb.core, "find", no_backend)
    with pytest.raises(LinkLost, match=r"libusb 1\.0 is missing.*apt install libusb-1\.0-0"):
        open_link("usb:arm")


def test_permission_denied_points_to_udev_rules(wires: list[Wire]) -> None:
    class Locked(SimUsbBackend):
        def open_device(self, dev: object) -> object:
            raise usb.core.USBError("Access denied (insufficient permissions)", -3,
                                    errno.EACCES)

    with pytest.raises(LinkLost, match=r"70-nxtfleet\.rules"):
        open_link("usb", backend=Locked(wires))
    with pytest.raises(LinkLost, match=r"70-nxtfleet\.rules"):  # serials unreadable: fallback
        open_link(f"usb:{colons(wires[0].brick.address)}", backend=Locked(wires))


# -- (d) unplugged, (e) no reply -------------------------------------------------------

def test_dropped_wire_is_link_lost_and_a_new_link_works(bus: SimUsbBackend,
                                                        wires: list[Wire]) -> None:
    wire = wires[1]
    url = f"usb:{wire.brick.name}"
    old = Brick(open_link(url, backend=bus, timeout=0.5))
    assert old.get_battery_level()["voltage"] == 9000
    address = old.link.device.address
    wire.drop()
    t0 = time.monotonic()
    with pytest.raises(LinkLost, match="gone"):
        old.get_battery_level()
    assert time.monotonic() - t0 < 0.5
    left = [d.serial_number for d in usb.core.find(find_all=True, backend=bus, **NXT)]
    assert left == [wires[0].brick.address.hex().upper()]  # unplugged: only the other is left
    with pytest.raises(LinkLost, match="no NXT named"):
        open_link(url, backend=bus)
    wire.restore()
    with Brick(open_link(url, backend=bus, timeout=0.5)) as new:
        assert new.get_battery_level()["voltage"] == 9000
        assert new.link.device.address != address  # replugged: enumerated anew
    with pytest.raises(LinkLost):  # the old handle stays dead, as after a real replug
        old.get_battery_level()
    old.close()


def test_unplugged_while_waiting_for_a_reply(bus: SimUsbBackend, wires: list[Wire]) -> None:
    wire = wires[0]
    nxt = Brick(open_link(f"usb:{wire.brick.name}", backend=bus, timeout=5.0))
    wire.stall(60)  # no reply comes, so the read waits ...
    errors: list[BaseException] = []

    def ask() -> None:
        try:
            nxt.get_battery_level()
        except BaseException as e:
            errors.append(e)

    t0 = time.monotonic()
    asker = threading.Thread(target=ask)
    asker.start()
    wire.drop()  # ... until the brick is unplugged, before or during the read
    asker.join(timeout=10)
    assert not asker.is_alive()
    assert len(errors) == 1 and isinstance(errors[0], LinkLost)
    assert time.monotonic() - t0 < 2.0  # well before the 5 s timeout
    nxt.close()


def test_stalled_brick_is_link_timeout_within_the_timeout() -> None:
    clock = ManualClock()
    wire = Wire(SimBrick(fresh_name(), clock=clock))
    with Brick(open_link(f"usb:{wire.brick.name}", backend=SimUsbBackend([wire]),
                         timeout=0.3)) as nxt:
        assert nxt.get_battery_level()["voltage"] == 9000
        wire.stall(5)
        t0 = time.monotonic()
        with pytest.raises(LinkTimeout):
            nxt.get_battery_level()
        elapsed = time.monotonic() - t0
        assert 0.25 <= elapsed < 1.3
        clock.advance(5)  # the stall is over: the same link works again
        assert nxt.get_battery_level()["voltage"] == 9000


# -- (f) usb:NAME?backend=sim: the in-process registry as a USB bus ----------------------

def test_backend_sim_reaches_registry_bricks(reg_name: str) -> None:
    wire = registry.wire_for(reg_name)
    with Brick(open_link(f"usb:{reg_name}?backend=sim", timeout=2)) as nxt, \
            Brick(open_link(f"sim:{reg_name}")) as direct:
        assert isinstance(nxt.link.device.backend, SimUsbBackend)
        assert nxt.link.timeout == 2.0
        assert nxt.get_device_info()["brick_name"] == reg_name
        nxt.set_output_state(port="C", power=-40, mode="MOTORON", run_state="RUNNING")
        assert direct.get_output_state(port="C")["power"] == -40  # the same brick
        exercise(nxt)
    address = colons(wire.brick.address)
    with Brick(open_link(f"usb:{address}?backend=sim")) as nxt:
        assert nxt.get_device_info()["brick_name"] == reg_name


def test_backend_sim_makes_the_brick_on_first_use(reg_name: str) -> None:
    assert reg_name not in [w.brick.name for w in registry.all_wires()]
    with Brick(open_link(f"usb:{reg_name}?backend=sim")) as nxt:
        assert nxt.get_device_info()["brick_name"] == reg_name
    assert registry.wire_for(reg_name).brick.name == reg_name


def test_backend_sim_lost_and_found(reg_name: str) -> None:
    wire = registry.wire_for(reg_name)
    url = f"usb:{reg_name}?backend=sim"
    with Brick(open_link(url, timeout=0.5)) as nxt:
        wire.drop()
        with pytest.raises(LinkLost):
            nxt.get_battery_level()
    wire.restore()
    with Brick(open_link(url, timeout=0.5)) as nxt:
        assert nxt.get_battery_level()["voltage"] == 9000


def test_unknown_backend_name() -> None:
    with pytest.raises(LinkURLError, match="unknown backend 'libusb0'"):
        open_link("usb:arm?backend=libusb0")
