"""Per-model tables for the Velodyne sensors this driver decodes.

Every supported model uses the same 1206-byte data packet (12 blocks of 32 laser
records, then a timestamp, a return-mode byte and a product byte), but the models
differ in what the 32 records of a block are and when they were fired:

- VLP-16, Puck LITE, Puck Hi-Res: a block holds two firing sequences of 16 lasers
  (records 0-15 and 16-31 are laser ids 0-15 twice), 2.304 us between lasers and
  55.296 us per sequence, 2 mm distance unit (VLP-16 User Manual 63-9243 Rev D).
- VLP-32C: a block is one firing of all 32 lasers, fired in pairs every 2.304 us
  (55.296 us per block), 4 mm distance unit, and each laser has an azimuth offset.
- HDL-32E: a block is one firing of all 32 lasers, 1.152 us apart (46.08 us per
  block), 2 mm distance unit.

The elevation tables are the manufacturer's nominal angles (the same numbers the
ROS driver and velodyne_decoder ship as default calibrations). Rings are numbered
by ascending elevation, ring 0 = lowest, as ROS does.

The per-slot arrays (one value per record of a packet, 12 x 32 = 384) are computed
once per model here, so that decoding is only array arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import numpy.typing as npt

__all__ = [
    "BLOCKS_PER_PACKET",
    "DATA_PACKET_SIZE",
    "HDL_32E",
    "MODELS",
    "POINTS_PER_PACKET",
    "PRODUCT_IDS",
    "PUCK_HI_RES",
    "PUCK_LITE",
    "RECORDS_PER_BLOCK",
    "VLP_16",
    "VLP_32C",
    "ModelSpec",
    "get_model",
    "model_for_product_id",
]

DATA_PACKET_SIZE = 1206
BLOCKS_PER_PACKET = 12
RECORDS_PER_BLOCK = 32
POINTS_PER_PACKET = BLOCKS_PER_PACKET * RECORDS_PER_BLOCK

# Byte 1205 of a data packet (VLP-16 manual, "Factory Bytes"). Only the ids of the
# models decoded here map to a model; the others are named for error messages.
PRODUCT_IDS: dict[int, str] = {
    0x21: "HDL-32E",
    0x22: "VLP-16 / Puck LITE",
    0x23: "VLP-32A/B",
    0x24: "Puck Hi-Res",
    0x28: "VLP-32C",
    0x31: "Velarray",
    0xA1: "VLS-128",
}

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class ModelSpec:
    """Everything the decoder needs to know about one sensor model.

    Per-laser tables are indexed by laser id (the firing order within a sequence);
    per-slot tables are indexed by the record's position in the packet
    (``block * 32 + record``), for single-return (index 0) and dual-return
    (index 1) layouts.
    """

    name: str
    product_id: int
    n_lasers: int
    distance_unit: float  # m per raw count
    elevation_deg: tuple[float, ...]  # by laser id
    azimuth_offset_deg: tuple[float, ...]  # by laser id, added to the rotor azimuth
    laser_spacing_us: float  # between consecutive firings within a sequence
    lasers_per_firing: int  # lasers fired together (VLP-32C: 2)
    sequence_us: float  # one firing sequence of all lasers, idle time included
    sequences_per_block: int  # 2 for the 16-laser models, 1 for the 32-laser ones
    aliases: tuple[str, ...] = ()

    # Derived tables, filled in __post_init__.
    ring_of_laser: IntArray = field(init=False, repr=False)
    laser_of_ring: IntArray = field(init=False, repr=False)
    slot_laser: IntArray = field(init=False, repr=False)
    slot_ring: IntArray = field(init=False, repr=False)
    slot_elevation: FloatArray = field(init=False, repr=False)
    slot_cos_el: FloatArray = field(init=False, repr=False)
    slot_sin_el: FloatArray = field(init=False, repr=False)
    slot_az_offset_cdeg: FloatArray = field(init=False, repr=False)
    slot_time_s: FloatArray = field(init=False, repr=False)  # shape (2, 384)
    slot_gap_fraction: FloatArray = field(init=False, repr=False)  # shape (384,)

    def __post_init__(self) -> None:
        if len(self.elevation_deg) != self.n_lasers or len(self.azimuth_offset_deg) != (
            self.n_lasers
        ):
            raise ValueError(f"{self.name}: tables must have {self.n_lasers} entries")
        elev = np.asarray(self.elevation_deg, dtype=np.float64)
        # Stable sort: ring 0 = lowest elevation.
        laser_of_ring = np.argsort(elev, kind="stable").astype(np.int64)
        ring_of_laser = np.empty_like(laser_of_ring)
        ring_of_laser[laser_of_ring] = np.arange(self.n_lasers)

        record = np.arange(RECORDS_PER_BLOCK)
        block = np.repeat(np.arange(BLOCKS_PER_PACKET), RECORDS_PER_BLOCK)
        rec = np.tile(record, BLOCKS_PER_PACKET)
        slot_laser = rec % self.n_lasers
        sequence_in_block = rec // self.n_lasers
        firing = slot_laser // self.lasers_per_firing
        # Time of a record after its block's first firing.
        t_in_block_us = sequence_in_block * self.sequence_us + firing * self.laser_spacing_us
        block_us = self.block_us
        # Single return: block b starts at b * block_us. Dual return: block pairs
        # (2k, 2k+1) hold the two returns of the same firings, starting at k * block_us.
        t_single = block * block_us + t_in_block_us
        t_dual = (block // 2) * block_us + t_in_block_us
        set_ = object.__setattr__  # frozen dataclass: derived fields are set once here
        set_(self, "ring_of_laser", ring_of_laser)
        set_(self, "laser_of_ring", laser_of_ring)
        set_(self, "slot_laser", slot_laser.astype(np.int64))
        set_(self, "slot_ring", ring_of_laser[slot_laser])
        slot_el = np.radians(elev[slot_laser])
        set_(self, "slot_elevation", slot_el)
        set_(self, "slot_cos_el", np.cos(slot_el))
        set_(self, "slot_sin_el", np.sin(slot_el))
        offsets = np.asarray(self.azimuth_offset_deg, dtype=np.float64)
        set_(self, "slot_az_offset_cdeg", offsets[slot_laser] * 100.0)
        set_(self, "slot_time_s", np.stack([t_single, t_dual]) * 1e-6)
        # The rotor turns by one block-to-block azimuth gap per block_us, so a record
        # fired t_in_block after the block's azimuth was taken sits this far into it.
        set_(self, "slot_gap_fraction", t_in_block_us / block_us)
        for arr in (
            self.ring_of_laser,
            self.laser_of_ring,
            self.slot_laser,
            self.slot_ring,
            self.slot_elevation,
            self.slot_cos_el,
            self.slot_sin_el,
            self.slot_az_offset_cdeg,
            self.slot_time_s,
            self.slot_gap_fraction,
        ):
            arr.setflags(write=False)

    @property
    def block_us(self) -> float:
        """Duration of one block's firings (us)."""
        return self.sequence_us * self.sequences_per_block

    def packet_duration_s(self, dual: bool = False) -> float:
        """Time covered by one data packet (s): the nominal packet period."""
        blocks = BLOCKS_PER_PACKET // 2 if dual else BLOCKS_PER_PACKET
        return blocks * self.block_us * 1e-6

    def packet_rate_hz(self, dual: bool = False) -> float:
        """Nominal data packets per second."""
        return 1.0 / self.packet_duration_s(dual)

    @cached_property
    def horizontal_ring(self) -> int:
        """The ring nearest horizontal; on a tie (VLP-16: -1 and +1 deg) the upper one, as ROS."""
        elev = np.asarray(self.elevation_deg)[self.laser_of_ring]
        best = np.abs(elev)
        candidates = np.flatnonzero(best == best.min())
        return int(candidates[-1])

    @cached_property
    def max_azimuth_offset(self) -> float:
        """Largest per-laser azimuth offset (rad)."""
        return math.radians(max(abs(a) for a in self.azimuth_offset_deg))


VLP_16 = ModelSpec(
    name="VLP-16",
    product_id=0x22,
    n_lasers=16,
    distance_unit=0.002,
    elevation_deg=(-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15),
    azimuth_offset_deg=(0.0,) * 16,
    laser_spacing_us=2.304,
    lasers_per_firing=1,
    sequence_us=55.296,
    sequences_per_block=2,
    aliases=("VLP16", "PUCK"),
)

# Puck LITE: the VLP-16's layout, angles and product byte (0x22), lighter housing.
PUCK_LITE = replace(VLP_16, name="Puck LITE", aliases=("PUCKLITE", "VLP16LITE"))

# Puck Hi-Res: the VLP-16 layout with a +-10 deg field of view in 1.33 deg steps.
PUCK_HI_RES = ModelSpec(
    name="Puck Hi-Res",
    product_id=0x24,
    n_lasers=16,
    distance_unit=0.002,
    elevation_deg=(
        -10.0,
        0.667,
        -8.667,
        2.0,
        -7.333,
        3.333,
        -6.0,
        4.667,
        -4.667,
        6.0,
        -3.333,
        7.333,
        -2.0,
        8.667,
        -0.667,
        10.0,
    ),
    azimuth_offset_deg=(0.0,) * 16,
    laser_spacing_us=2.304,
    lasers_per_firing=1,
    sequence_us=55.296,
    sequences_per_block=2,
    aliases=("PUCKHIRES", "VLP16HIRES", "HIRES"),
)

VLP_32C = ModelSpec(
    name="VLP-32C",
    product_id=0x28,
    n_lasers=32,
    distance_unit=0.004,
    # VLP-32C User Manual, vertical angle and azimuth offset per laser id.
    elevation_deg=(
        -25.0,
        -1.0,
        -1.667,
        -15.639,
        -11.31,
        0.0,
        -0.667,
        -8.843,
        -7.254,
        0.333,
        -0.333,
        -6.148,
        -5.333,
        1.333,
        0.667,
        -4.0,
        -4.667,
        1.667,
        1.0,
        -3.667,
        -3.333,
        3.333,
        2.333,
        -2.667,
        -3.0,
        7.0,
        4.667,
        -2.333,
        -2.0,
        15.0,
        10.333,
        -1.333,
    ),
    azimuth_offset_deg=(
        1.4,
        -4.2,
        1.4,
        -1.4,
        1.4,
        -1.4,
        4.2,
        -1.4,
        1.4,
        -4.2,
        1.4,
        -1.4,
        4.2,
        -1.4,
        4.2,
        -1.4,
        1.4,
        -4.2,
        1.4,
        -4.2,
        4.2,
        -1.4,
        1.4,
        -1.4,
        1.4,
        -1.4,
        1.4,
        -4.2,
        4.2,
        -1.4,
        1.4,
        -1.4,
    ),
    laser_spacing_us=2.304,
    lasers_per_firing=2,
    sequence_us=55.296,
    sequences_per_block=1,
    aliases=("VLP32C", "ULTRAPUCK"),
)

HDL_32E = ModelSpec(
    name="HDL-32E",
    product_id=0x21,
    n_lasers=32,
    distance_unit=0.002,
    # Interleaved: even ids -30.67..-10.67, odd ids -9.33..+10.67 (HDL-32E manual).
    elevation_deg=(
        -30.67,
        -9.33,
        -29.33,
        -8.0,
        -28.0,
        -6.67,
        -26.67,
        -5.33,
        -25.33,
        -4.0,
        -24.0,
        -2.67,
        -22.67,
        -1.33,
        -21.33,
        0.0,
        -20.0,
        1.33,
        -18.67,
        2.67,
        -17.33,
        4.0,
        -16.0,
        5.33,
        -14.67,
        6.67,
        -13.33,
        8.0,
        -12.0,
        9.33,
        -10.67,
        10.67,
    ),
    azimuth_offset_deg=(0.0,) * 32,
    laser_spacing_us=1.152,
    lasers_per_firing=1,
    sequence_us=46.08,
    sequences_per_block=1,
    aliases=("HDL32E", "HDL32"),
)

MODELS: dict[str, ModelSpec] = {
    m.name: m for m in (VLP_16, PUCK_LITE, PUCK_HI_RES, VLP_32C, HDL_32E)
}


def _key(name: str) -> str:
    return "".join(ch for ch in name.upper() if ch.isalnum())


_LOOKUP: dict[str, ModelSpec] = {}
for _m in MODELS.values():
    for _alias in (_m.name, *_m.aliases):
        _LOOKUP[_key(_alias)] = _m

# The product byte names the model when none is configured. 0x22 is shared by
# VLP-16 and Puck LITE, whose tables are identical, so it maps to VLP-16.
_BY_PRODUCT: dict[int, ModelSpec] = {
    0x21: HDL_32E,
    0x22: VLP_16,
    0x24: PUCK_HI_RES,
    0x28: VLP_32C,
}


def get_model(name: str | ModelSpec) -> ModelSpec:
    """The model named ``name`` (case, spaces and dashes ignored: "vlp16" works).

    Raises ``ValueError`` naming the known models for an unknown name.
    """
    if isinstance(name, ModelSpec):
        return name
    spec = _LOOKUP.get(_key(name))
    if spec is None:
        raise ValueError(f"unknown Velodyne model {name!r}; known: {', '.join(MODELS)}")
    return spec


def model_for_product_id(product_id: int) -> ModelSpec | None:
    """The model a packet's product byte stands for, or None if this driver has no table."""
    return _BY_PRODUCT.get(product_id)
