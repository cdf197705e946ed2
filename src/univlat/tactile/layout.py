"""Skin layouts: which raw device channels are wired, and how they map onto body regions.

A layout file (JSON, or YAML when PyYAML is installed) lists devices (raw channel count each)
and regions. A region names its device, a grid (rows, cols), its `kind`, and the 0-based raw
channel of every grid cell in row-major order. `patch` regions feed every taxel to the encoder;
`sleeve` regions are (axial x circumferential) grids pooled around the circumference, so only
the axial profile reaches the encoder and a rotated sleeve gives the same features.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

KINDS = ("patch", "sleeve")


class LayoutError(ValueError):
    """A layout file is inconsistent; the message names the region or device and the value."""


@dataclass(frozen=True)
class Device:
    name: str
    channels: int


@dataclass(frozen=True)
class Region:
    name: str
    device: str
    kind: str
    grid: tuple[int, int]
    channels: tuple[int, ...]

    @property
    def feature_dim(self) -> int:
        """Encoder input width: every taxel of a patch, the axial profile of a sleeve."""
        return self.grid[0] if self.kind == "sleeve" else self.grid[0] * self.grid[1]


@dataclass(frozen=True)
class SkinLayout:
    name: str
    devices: tuple[Device, ...]
    regions: tuple[Region, ...]
    adc_max: int = 255

    def __post_init__(self) -> None:
        self.validate()

    @property
    def region_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.regions)

    @property
    def feature_dims(self) -> tuple[int, ...]:
        return tuple(r.feature_dim for r in self.regions)

    @property
    def device_names(self) -> tuple[str, ...]:
        return tuple(d.name for d in self.devices)

    @property
    def num_valid(self) -> int:
        return sum(len(r.channels) for r in self.regions)

    def device(self, name: str) -> Device:
        for d in self.devices:
            if d.name == name:
                return d
        raise LayoutError(f"layout {self.name!r}: no device {name!r}; have {self.device_names}")

    def valid_channels(self, device: str) -> tuple[int, ...]:
        """Raw channels of `device` that belong to some region, sorted."""
        return tuple(sorted(c for r in self.regions if r.device == device for c in r.channels))

    def validate(self) -> None:
        names = [d.name for d in self.devices]
        if len(set(names)) != len(names):
            raise LayoutError(f"layout {self.name!r}: duplicate device names {names}")
        regions = [r.name for r in self.regions]
        if len(set(regions)) != len(regions):
            raise LayoutError(f"layout {self.name!r}: duplicate region names {regions}")
        used: dict[str, dict[int, str]] = {n: {} for n in names}
        for r in self.regions:
            where = f"layout {self.name!r}, region {r.name!r}"
            if r.device not in used:
                raise LayoutError(f"{where}: device {r.device!r} is not one of {names}")
            if r.kind not in KINDS:
                raise LayoutError(f"{where}: kind expected one of {KINDS}, got {r.kind!r}")
            rows, cols = r.grid
            if rows < 1 or cols < 1 or len(r.channels) != rows * cols:
                raise LayoutError(f"{where}: grid {rows} x {cols} needs {rows * cols} channels, "
                                  f"got {len(r.channels)}")
            size = self.device(r.device).channels
            for c in r.channels:
                if not 0 <= c < size:
                    raise LayoutError(f"{where}: channel {c} outside device {r.device!r} "
                                      f"range [0, {size})")
                if c in used[r.device]:
                    raise LayoutError(f"{where}: channel {c} of {r.device!r} is already used by "
                                      f"region {used[r.device][c]!r}")
                used[r.device][c] = r.name

    # -- files -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "adc_max": self.adc_max,
                "devices": [{"name": d.name, "channels": d.channels} for d in self.devices],
                "regions": [{"name": r.name, "device": r.device, "kind": r.kind,
                             "grid": list(r.grid), "channels": list(r.channels)}
                            for r in self.regions]}

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "layout") -> SkinLayout:
        for key in ("name", "devices", "regions"):
            if key not in data:
                raise LayoutError(f"{source}: missing key {key!r}")
        try:
            devices = tuple(Device(str(d["name"]), int(d["channels"])) for d in data["devices"])
            regions = tuple(Region(str(r["name"]), str(r["device"]), str(r.get("kind", "patch")),
                                   (int(r["grid"][0]), int(r["grid"][1])),
                                   tuple(int(c) for c in r["channels"]))
                            for r in data["regions"])
        except (KeyError, TypeError, IndexError, ValueError) as err:
            raise LayoutError(f"{source}: malformed device or region entry ({err!r})") from err
        return cls(str(data["name"]), devices, regions, int(data.get("adc_max", 255)))

    @classmethod
    def load(cls, path: str | Path) -> SkinLayout:
        path = Path(path)
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError as err:
                raise ImportError(f"{path}: reading YAML layouts needs PyYAML") from err
            data = yaml.safe_load(text)
        else:
            try:
                data = json.loads(text)
            except json.JSONDecodeError as err:
                raise LayoutError(f"{path}: not valid JSON ({err})") from err
        return cls.from_dict(data, str(path))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict()) + "\n")


def jq_garment() -> SkinLayout:
    """The paper's skin: torso garment (112 taxels in 6 patches) + two 16 x 16 sleeves."""
    text = resources.files("univlat.tactile").joinpath("layouts/jq_garment.json").read_text()
    return SkinLayout.from_dict(json.loads(text), "jq_garment.json")


def load_layout(spec: str | Path | None) -> SkinLayout:
    """`None` or 'jq_garment' -> the default; anything else is a layout file path."""
    if spec is None or str(spec) == "jq_garment":
        return jq_garment()
    return SkinLayout.load(spec)
