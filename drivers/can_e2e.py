"""End-to-end protection of CAN frames: an alive counter and a CRC-8 per message.

A bus checksum protects a frame on the wire; it does not catch a node that froze and
keeps repeating its last frame, a gateway that drops frames, or a payload corrupted in
a gateway's memory. The usual remedy (AUTOSAR E2E, J1939-style counters) is two signals
in the payload: a counter the sender increments every frame (a repeat means the sender
is stuck, a jump means frames were lost) and a checksum the receiver recomputes.

The checksum here is CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR
0xFF; check value 0x4B for b"123456789") over the frame's payload encoded with the CRC
signal set to 0, so it works for a CRC signal anywhere in the frame. Both the
controller's driver and the plant node use this module, so they agree by construction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

__all__ = ["CRC_ALGORITHMS", "AliveCheck", "AliveVerdict", "crc8_sae_j1850"]


def _table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850 = _table(0x1D)


def crc8_sae_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850 of ``data``."""
    crc = 0xFF
    for byte in data:
        crc = _J1850[crc ^ byte]
    return crc ^ 0xFF


#: CRC algorithms a message's ``crc`` option may name.
CRC_ALGORITHMS: dict[str, Callable[[bytes | bytearray], int]] = {"sae-j1850": crc8_sae_j1850}


class AliveVerdict(str, Enum):
    FIRST = "first"  # nothing to compare with yet: accepted
    OK = "ok"
    REPEAT = "repeat"
    JUMP = "jump"


@dataclass
class AliveCheck:
    """Receiver side of one message's alive counter (modulo ``modulus``)."""

    modulus: int
    last: int | None = None

    def check(self, counter: int) -> tuple[AliveVerdict, str]:
        """Compare with the previous frame's counter; returns the verdict and a status detail."""
        previous, self.last = self.last, counter
        if previous is None:
            return AliveVerdict.FIRST, ""
        expected = (previous + 1) % self.modulus
        if counter == expected:
            return AliveVerdict.OK, ""
        if counter == previous:
            return AliveVerdict.REPEAT, f"alive counter repeated ({counter})"
        lost = (counter - expected) % self.modulus
        return AliveVerdict.JUMP, f"alive counter jumped {previous} -> {counter} ({lost} frames lost)"

    def reset(self) -> None:
        """Forget the last counter (after the bus came back: the sender may have restarted)."""
        self.last = None
