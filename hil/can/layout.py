"""The wire layout of the magnetometer front end's CAN frames: the five frames of a sample, their signals
and scaling, the STATUS bits, the check against the interface definition ``magnav.dbc`` and the
frame CRC.

The encoder and the checking decoder (:mod:`hil.can.codec`) use integer bit operations on the
layout in :data:`FRAMES` rather than cantools per frame (too slow for ≥ 2,000 frames/s with the rest
of the service); :func:`verify_dbc_layout` checks :data:`FRAMES` against the DBC signal by signal
(start bit, length, sign, scale, offset).

Frame layout (all signals little-endian / Intel; byte 0 = COUNTER, byte 7 = CRC in every frame)::

    ID     name                 bytes 1-3        bytes 4-6
    0x101  MAG_TIME             T_UNIX_UTC  u48, 1 ms LSB (bytes 1-6)
    0x102  MAG_FIELD_XY         B_BODY_X  i24    B_BODY_Y  i24        0.01 nT LSB
    0x103  MAG_FIELD_Z_STATUS   B_BODY_Z  i24    STATUS u16, SPARE u8
    0x104  MAG_QUAT_A           Q0 i24           Q1 i24               2**-22 LSB
    0x105  MAG_QUAT_B           Q2 i24           Q3 i24

CRC: CRC-8/SAE-J1850 (polynomial 0x1D, init 0xFF, final XOR 0xFF, not reflected; check value of
``b"123456789"`` is 0x4B) over the arbitration ID as two big-endian bytes followed by data bytes
0..6; the result goes in byte 7.  Including the ID means a frame whose ID was corrupted into
another valid ID fails its CRC.
"""

from __future__ import annotations

import enum
import functools
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from hil.errors import DataError

if TYPE_CHECKING:
    import cantools.database

__all__ = [
    "CRC8_INIT", "CRC8_POLY", "CRC8_XOROUT", "DBC_PATH", "FIELD_LSB_NT", "FRAMES", "FRAME_IDS",
    "FRAMES_PER_SAMPLE", "FRAME_SPACING_S", "QUAT_LSB", "TIME_LSB_S", "FrameDef", "SignalDef", "Status",
    "crc8", "frame_crc", "load_dbc", "verify_dbc_layout",
]

DBC_PATH = Path(__file__).with_name("magnav.dbc")

#: Field quantisation step [nT]; i24 → range ±83,886.07 nT (Earth's surface field ≤ ~66,000 nT).
FIELD_LSB_NT = 0.01
#: Quaternion component quantisation step (2**-22 ≈ 2.4e-7; range ±2, so ±1 never clips).
QUAT_LSB = 2.0 ** -22
#: Time tag quantisation step [s]; u48 ms spans 8,900 years from 1970.
TIME_LSB_S = 1e-3


class Status(enum.IntFlag):
    """Bits of the STATUS word (MAG_FIELD_Z_STATUS bytes 4–5). Bits 7–15 are reserved (sent 0)."""

    SENSOR_SATURATED = 1 << 0
    ATTITUDE_INVALID = 1 << 1
    TIME_NOT_SYNCED = 1 << 2
    SENSOR_FAULT = 1 << 3
    ATTITUDE_DEGRADED = 1 << 4
    TEMPERATURE_OUT_OF_RANGE = 1 << 5
    CALIBRATION_INVALID = 1 << 6


# --------------------------------------------------------------------------------------------
# Layout: the fast path's view of the DBC (checked against it by verify_dbc_layout)
# --------------------------------------------------------------------------------------------


class SignalDef(NamedTuple):
    """One signal: Intel start bit (LSB position in the little-endian 64-bit word) and length."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float


class FrameDef(NamedTuple):
    """One frame: its DBC name, 11-bit arbitration ID and signals (COUNTER first, CRC last)."""

    name: str
    arbitration_id: int
    signals: tuple[SignalDef, ...]


_COUNTER = SignalDef("COUNTER", 0, 8, False, 1.0)
_CRC = SignalDef("CRC", 56, 8, False, 1.0)

#: The five frames of one sample, in sending order (= slot index in the assembler).
FRAMES: tuple[FrameDef, ...] = (
    FrameDef("MAG_TIME", 0x101, (_COUNTER, SignalDef("T_UNIX_UTC", 8, 48, False, TIME_LSB_S), _CRC)),
    FrameDef("MAG_FIELD_XY", 0x102, (_COUNTER, SignalDef("B_BODY_X", 8, 24, True, FIELD_LSB_NT),
                                     SignalDef("B_BODY_Y", 32, 24, True, FIELD_LSB_NT), _CRC)),
    FrameDef("MAG_FIELD_Z_STATUS", 0x103, (_COUNTER, SignalDef("B_BODY_Z", 8, 24, True, FIELD_LSB_NT),
                                           SignalDef("STATUS", 32, 16, False, 1.0),
                                           SignalDef("SPARE", 48, 8, False, 1.0), _CRC)),
    FrameDef("MAG_QUAT_A", 0x104, (_COUNTER, SignalDef("Q0", 8, 24, True, QUAT_LSB),
                                   SignalDef("Q1", 32, 24, True, QUAT_LSB), _CRC)),
    FrameDef("MAG_QUAT_B", 0x105, (_COUNTER, SignalDef("Q2", 8, 24, True, QUAT_LSB),
                                   SignalDef("Q3", 32, 24, True, QUAT_LSB), _CRC)),
)
FRAME_IDS: tuple[int, ...] = tuple(f.arbitration_id for f in FRAMES)
FRAMES_PER_SAMPLE = len(FRAMES)
_SLOT_OF_ID: dict[int, int] = {fid: i for i, fid in enumerate(FRAME_IDS)}
#: Spacing of the frames of one sample in a recording [s] (≈ one 8-byte frame at 500 kbit/s).
FRAME_SPACING_S = 250e-6


@functools.lru_cache(maxsize=4)
def load_dbc(path: str | Path = DBC_PATH) -> cantools.database.can.Database:
    """Load ``magnav.dbc`` with cantools (strict) and check it against :data:`FRAMES`.

    Cached per path (the file is read-only package data).  Raises :class:`hil.errors.DataError`
    when the DBC and the fast-path layout disagree.
    """
    import cantools

    db = cantools.database.load_file(str(path), strict=True)
    verify_dbc_layout(db)
    return db  # type: ignore[return-value]


def verify_dbc_layout(db: Any) -> None:
    """Check every frame and signal of :data:`FRAMES` against a cantools database.

    Compared: frame ID, DLC 8, standard ID, the set of signal names, and per signal start bit,
    length, byte order (little-endian), signedness, scale and offset 0.
    """
    problems: list[str] = []
    for fdef in FRAMES:
        try:
            msg = db.get_message_by_frame_id(fdef.arbitration_id)
        except KeyError:
            problems.append(f"frame 0x{fdef.arbitration_id:03X} missing from the DBC")
            continue
        if msg.name != fdef.name or msg.length != 8 or msg.is_extended_frame:
            problems.append(f"0x{fdef.arbitration_id:03X}: name/length/ID type differ: "
                            f"{msg.name} {msg.length} ext={msg.is_extended_frame}")
        dbc_sigs = {s.name: s for s in msg.signals}
        if set(dbc_sigs) != {s.name for s in fdef.signals}:
            problems.append(f"{fdef.name}: signals {sorted(dbc_sigs)} != {[s.name for s in fdef.signals]}")
            continue
        for sd in fdef.signals:
            s = dbc_sigs[sd.name]
            got = (s.start, s.length, s.byte_order, bool(s.is_signed), float(s.scale), float(s.offset))
            want = (sd.start, sd.length, "little_endian", sd.signed, sd.scale, 0.0)
            if got != want:
                problems.append(f"{fdef.name}.{sd.name}: DBC {got} != codec {want}")
    if problems:
        raise DataError("magnav.dbc and hil.can.codec disagree:\n  " + "\n  ".join(problems))


# --------------------------------------------------------------------------------------------
# CRC-8/SAE-J1850
# --------------------------------------------------------------------------------------------

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table(CRC8_POLY)


def crc8(data: bytes | bytearray | memoryview, init: int = CRC8_INIT, xorout: int = CRC8_XOROUT) -> int:
    """CRC-8/SAE-J1850 of ``data`` (table driven, 256 entries): ``crc8(b"123456789") == 0x4B``."""
    crc = init
    table = _CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xorout


def frame_crc(arbitration_id: int, data: bytes | bytearray | memoryview) -> int:
    """CRC of a frame: over ID (2 bytes big-endian) + data bytes 0..6."""
    table = _CRC8_TABLE
    crc = table[CRC8_INIT ^ ((arbitration_id >> 8) & 0xFF)]
    crc = table[crc ^ (arbitration_id & 0xFF)]
    for i in range(7):
        crc = table[crc ^ data[i]]
    return crc ^ CRC8_XOROUT

