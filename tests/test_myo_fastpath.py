"""The BLE driver's notification short path (``drivers.myo.bumble_backend.NotificationFastPath``):
exactly the packets that are one whole ATT notification of a routed handle on the current link
skip bumble's stack; everything else reaches bumble's host unchanged and in order. The packets
are built with bumble's own classes, so the byte offsets are checked against the stack's."""

from __future__ import annotations

from bumble import att, hci, l2cap

from drivers.myo.bumble_backend import NotificationFastPath

LINK, OTHER_LINK = 0x0040, 0x0041
EMG0, EMG1 = 0x0027, 0x002A
VALUE = bytes(range(16))


class _Host:
    """Stands in for bumble's host: records what it is handed."""

    def __init__(self) -> None:
        self.packets: list[bytes] = []
        self.lost = 0

    def on_packet(self, packet: bytes) -> None:
        self.packets.append(packet)

    def on_transport_lost(self) -> None:
        self.lost += 1


def acl(pdu: att.ATT_PDU | bytes, link: int = LINK, pb: int = 0b10, bc: int = 0,
        cid: int = 0x0004) -> bytes:
    data = bytes(l2cap.L2CAP_PDU(cid, bytes(pdu)))
    return bytes(hci.HCI_AclDataPacket(link, pb, bc, len(data), data))


def notification(handle: int, value: bytes = VALUE) -> att.ATT_PDU:
    return att.ATT_Handle_Value_Notification(attribute_handle=handle, attribute_value=value)


def routed() -> tuple[NotificationFastPath, _Host, list[tuple[int, bytes]]]:
    host, got = _Host(), []
    fast = NotificationFastPath(host)
    fast.route(LINK, EMG0, lambda v: got.append((EMG0, v)))
    fast.route(LINK, EMG1, lambda v: got.append((EMG1, v)))
    return fast, host, got


def test_a_whole_notification_of_a_routed_handle_reaches_its_callback_and_not_bumble():
    fast, host, got = routed()
    fast.on_packet(acl(notification(EMG1)))
    fast.on_packet(acl(notification(EMG0, b"\x01\x02")))
    assert got == [(EMG1, VALUE), (EMG0, b"\x01\x02")]
    assert host.packets == [] and fast.delivered == 2


def test_every_other_packet_goes_to_bumble_unchanged_and_in_order():
    fast, host, got = routed()
    others = [
        acl(notification(0x0031)),                                  # a handle not routed
        acl(notification(EMG0), link=OTHER_LINK),                   # another link
        acl(att.ATT_Handle_Value_Indication(attribute_handle=EMG0, attribute_value=VALUE)),
        acl(att.ATT_Write_Response()),                              # the CCCD write's answer
        acl(notification(EMG0), cid=0x0005),                        # the signalling channel
        acl(notification(EMG0), pb=0b01),                           # a continuing fragment
        acl(notification(EMG0), bc=0b01),                           # broadcast flags set
        bytes(hci.HCI_Command_Complete_Event(num_hci_command_packets=1,
                                             command_opcode=hci.HCI_RESET_COMMAND,
                                             return_parameters=b"\x00")),
    ]
    # The start of a notification split over two ACL packets: its L2CAP length is the
    # whole PDU's, longer than this packet carries, so bumble must reassemble it.
    whole = bytes(l2cap.L2CAP_PDU(0x0004, bytes(notification(EMG0))))
    first = bytes(hci.HCI_AclDataPacket(LINK, 0b10, 0, 10, whole[:10]))
    rest = bytes(hci.HCI_AclDataPacket(LINK, 0b01, 0, len(whole) - 10, whole[10:]))
    others += [first, rest]
    for packet in others:
        fast.on_packet(packet)
    assert host.packets == others and got == [] and fast.delivered == 0


def test_a_new_link_or_a_lost_link_forgets_the_old_routes():
    fast, host, got = routed()
    fast.route(OTHER_LINK, EMG0, lambda v: got.append((OTHER_LINK, v)))
    fast.on_packet(acl(notification(EMG1)))                  # EMG1 was the old link's
    fast.on_packet(acl(notification(EMG0), link=OTHER_LINK))
    assert got == [(OTHER_LINK, VALUE)] and len(host.packets) == 1
    fast.on_transport_lost()
    fast.on_packet(acl(notification(EMG0), link=OTHER_LINK))
    assert host.lost == 1 and len(host.packets) == 2 and fast.delivered == 1
