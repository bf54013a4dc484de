"""The authenticated packet link between leader and follower.

- :mod:`~encbilat.link.secret` — link secret, HKDF-SHA256 per-direction MAC keys.
- :mod:`~encbilat.link.packet` — the fixed, versioned packet layout and payloads.
- :mod:`~encbilat.link.sender` / :mod:`~encbilat.link.receiver` — pack + MAC;
  the ordered receive checks with per-reason rejection counts.
- :mod:`~encbilat.link.replay` — the 64-packet replay window.
- :mod:`~encbilat.link.transport` — UDP and in-memory datagram transports.
- :mod:`~encbilat.link.impairment` / :mod:`~encbilat.link.proxy` — seeded network
  impairment (wrapper and UDP proxy).
- :mod:`~encbilat.link.peer` — the one step transport protocol, in-memory pair.
- :mod:`~encbilat.link.channel` — per-step ``PeerMessage`` dicts over packets.

See ``docs/link.md`` for the layout table, the receive path and threat notes.
"""

from encbilat.link.channel import PeerChannel as PeerChannel
from encbilat.link.impairment import Impairment as Impairment
from encbilat.link.impairment import ImpairmentConfig as ImpairmentConfig
from encbilat.link.impairment import ImpairmentPipeline as ImpairmentPipeline
from encbilat.link.packet import HEADER_BYTES as HEADER_BYTES
from encbilat.link.packet import JOINTS as JOINTS
from encbilat.link.packet import TAG_BYTES as TAG_BYTES
from encbilat.link.packet import VERSION as VERSION
from encbilat.link.packet import DataPayload as DataPayload
from encbilat.link.packet import HeartbeatPayload as HeartbeatPayload
from encbilat.link.packet import HelloPayload as HelloPayload
from encbilat.link.packet import KeyAckPayload as KeyAckPayload
from encbilat.link.packet import KeyAnnouncePayload as KeyAnnouncePayload
from encbilat.link.packet import LinkConfig as LinkConfig
from encbilat.link.packet import NodeStateCode as NodeStateCode
from encbilat.link.packet import Packet as Packet
from encbilat.link.packet import PacketType as PacketType
from encbilat.link.packet import StopPayload as StopPayload
from encbilat.link.packet import StopReason as StopReason
from encbilat.link.packet import group_fingerprint as group_fingerprint
from encbilat.link.packet import packet_length as packet_length
from encbilat.link.packet import payload_length as payload_length
from encbilat.link.peer import MemoryPeer as MemoryPeer
from encbilat.link.peer import StepTransport as StepTransport
from encbilat.link.peer import memory_pair as memory_pair
from encbilat.link.proxy import ImpairmentProxy as ImpairmentProxy
from encbilat.link.receiver import REJECTION_REASONS as REJECTION_REASONS
from encbilat.link.receiver import LinkReceiver as LinkReceiver
from encbilat.link.replay import ReplayWindow as ReplayWindow
from encbilat.link.secret import DirectionKeys as DirectionKeys
from encbilat.link.secret import derive_direction_keys as derive_direction_keys
from encbilat.link.secret import hkdf_sha256 as hkdf_sha256
from encbilat.link.secret import load_link_secret as load_link_secret
from encbilat.link.secret import new_link_secret as new_link_secret
from encbilat.link.secret import new_session_id as new_session_id
from encbilat.link.secret import write_link_secret as write_link_secret
from encbilat.link.sender import LinkSender as LinkSender
from encbilat.link.transport import DatagramTransport as DatagramTransport
from encbilat.link.transport import InMemoryTransport as InMemoryTransport
from encbilat.link.transport import UdpTransport as UdpTransport

__all__ = [
    "HEADER_BYTES",
    "JOINTS",
    "REJECTION_REASONS",
    "TAG_BYTES",
    "VERSION",
    "DataPayload",
    "DatagramTransport",
    "DirectionKeys",
    "HeartbeatPayload",
    "HelloPayload",
    "Impairment",
    "ImpairmentConfig",
    "ImpairmentPipeline",
    "ImpairmentProxy",
    "InMemoryTransport",
    "KeyAckPayload",
    "KeyAnnouncePayload",
    "LinkConfig",
    "LinkReceiver",
    "LinkSender",
    "MemoryPeer",
    "NodeStateCode",
    "Packet",
    "PacketType",
    "PeerChannel",
    "ReplayWindow",
    "StepTransport",
    "StopPayload",
    "StopReason",
    "UdpTransport",
    "derive_direction_keys",
    "group_fingerprint",
    "hkdf_sha256",
    "load_link_secret",
    "memory_pair",
    "new_link_secret",
    "new_session_id",
    "packet_length",
    "payload_length",
    "write_link_secret",
]
