"""The EUI-64 a device is keyed by when its network server sent no DevEUI.

The Things Stack registers ABP devices without a DevEUI (it is optional for them), so their
messages carry only ``end_device_ids.application_ids.application_id`` and
``end_device_ids.device_id``, which TTS guarantees unique together within a tenant. The backend
keys every badge by a 16-hex-digit EUI (storage, API paths, alerts, the live stream), so such a
device gets one derived from that pair: the first 8 bytes of SHA-256 over the network, the
application id and the device id, made a *locally administered, unicast* EUI-64 (IEEE 802: bit 1
of the first octet set, bit 0 clear). DevEUIs are allocated from IEEE-assigned blocks, which have
that bit clear, so a derived key cannot equal a real DevEUI; between derived keys, 62 random
bits make a collision negligible. The key is stable: the same application and device id always
give the same key, over webhooks and over MQTT.
"""

from __future__ import annotations

import hashlib
from typing import Final

from ingest.messages import Network

_LOCALLY_ADMINISTERED: Final = 0x02
_GROUP: Final = 0x01


def derived_dev_eui(network: Network, application_id: str, device_id: str) -> str:
    """The locally administered EUI-64 (16 lower-case hex digits) of ``application_id/device_id``."""
    if not application_id or not device_id:
        raise ValueError("a derived DevEUI needs both the application id and the device id")
    digest = bytearray(hashlib.sha256(f"{network}\0{application_id}\0{device_id}".encode()).digest()[:8])
    digest[0] = (digest[0] | _LOCALLY_ADMINISTERED) & ~_GROUP
    return digest.hex()
