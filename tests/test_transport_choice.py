"""What `hil run` takes when the user names no bus, and the safety rule of udp_multicast."""
import pytest

from hil import bus as hb
from hil import netns


def test_choice_order(monkeypatch):
    monkeypatch.setattr(hb, "can_interfaces", lambda: ["vcan3", "can0"])
    assert hb.choose_bus().spec == "socketcan:vcan3"
    monkeypatch.setattr(hb, "can_interfaces", lambda: [])
    monkeypatch.setattr(hb, "try_create_vcan", lambda name="vcan0": True)
    assert hb.choose_bus().spec == "socketcan:vcan0"
    monkeypatch.setattr(hb, "try_create_vcan", lambda name="vcan0": False)
    monkeypatch.setattr(netns, "can_create", lambda: True)
    assert hb.choose_bus().interface == "udp_multicast"
    monkeypatch.setattr(netns, "can_create", lambda: False)
    with pytest.raises(hb.BusError) as exc:
        hb.choose_bus()
    for cmd in hb.VCAN_SETUP:
        assert cmd in str(exc.value)


def test_udp_multicast_refuses_to_open_on_the_host(monkeypatch):
    monkeypatch.setattr(hb, "in_private_namespace", lambda: False)
    with pytest.raises(hb.BusError, match="off this machine"):
        hb.open_bus(hb.BusConfig.parse("udp_multicast"))


def test_the_host_is_not_a_private_namespace():
    assert not hb.in_private_namespace()  # this machine has interfaces besides lo


def test_bad_bus_spec_names_it():
    with pytest.raises(hb.BusError, match="'can9'"):
        hb.BusConfig.parse("can9:x")
