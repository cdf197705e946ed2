"""GR00T's LeRobot schema: `meta/modality.json` names slices of the concatenated columns.

LeRobot's policies read the action from one `action` column and the proprioception from
`observation.state`; GR00T addresses parts of them by modality keys (`action.motion_token`,
`state.left_arm`) that `meta/modality.json` maps to `{start, end}` slices, and its cameras by
`video.<name>` keys mapped to `original_key`s. We write that schema, so LeRobot's and GR00T's
tools read our datasets, and read it (and the older layout with a separate
`action.motion_token` column) alike. The skin is declared under its own `tactile` modality:
`tactile.<device>` -> `observation.tactile.<device>`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

#: the paper's G1 under SONIC: the 46-dim proprio in these groups, the 64-dim motion token
SONIC_STATE_GROUPS = (("left_leg", 6), ("right_leg", 6), ("waist", 3), ("left_arm", 7),
                      ("right_arm", 7), ("left_hand", 7), ("right_hand", 7),
                      ("projected_gravity", 3))
SONIC_ACTION_GROUPS = (("motion_token", 64),)
LANGUAGE_KEY = "annotation.human.task_description"
#: modality -> the column its slices cut
SLICED_COLUMNS = {"state": "observation.state", "action": "action"}
MODALITY_FILE = "meta/modality.json"


class ModalityError(ValueError):
    """meta/modality.json is malformed or disagrees with info.json; the message names the key."""


@dataclass(frozen=True)
class Slice:
    column: str
    start: int
    end: int

    @property
    def width(self) -> int:
        return self.end - self.start


def slices(groups: Sequence[tuple[str, int]]) -> dict[str, dict[str, int]]:
    """[(name, width), ...] laid end to end -> {name: {"start", "end"}}."""
    out, at = {}, 0
    for name, width in groups:
        out[name] = {"start": at, "end": at + width}
        at += width
    return out


def g1_modality(views: Sequence[str], tactile_devices: Sequence[str],
                state_groups: Sequence[tuple[str, int]] = SONIC_STATE_GROUPS,
                action_groups: Sequence[tuple[str, int]] = SONIC_ACTION_GROUPS) -> dict:
    """modality.json of a G1 skin recording: state and action slices, cameras, skin, language
    (the task text through `task_index`, as the episodes' tasks)."""
    return {
        "state": slices(state_groups),
        "action": slices(action_groups),
        "video": {v: {"original_key": f"observation.images.{v}"} for v in views},
        "tactile": {d: {"original_key": f"observation.tactile.{d}"} for d in tactile_devices},
        "annotation": {LANGUAGE_KEY.removeprefix("annotation."): {"original_key": "task_index"}},
    }


def check_modality(modality: dict, features: dict[str, dict], where: str) -> None:
    """Every slice inside its column, every original_key a feature: a clear error otherwise."""
    if not isinstance(modality, dict):
        raise ModalityError(f"{where}: expected a JSON object, got {type(modality).__name__}")
    for kind, column in SLICED_COLUMNS.items():
        entries = modality.get(kind, {})
        if not entries:
            continue
        feat = features.get(column)
        if feat is None:
            raise ModalityError(f"{where}: {kind!r} slices need the feature {column!r}, which "
                                f"info.json does not declare")
        width = int(feat.get("shape", [0])[0])
        for name, span in entries.items():
            start, end = span.get("start"), span.get("end")
            if not (isinstance(start, int) and isinstance(end, int) and 0 <= start < end <= width):
                raise ModalityError(f"{where}: {kind}.{name}: expected 0 <= start < end <= "
                                    f"{width} (the width of {column!r}), got start={start}, "
                                    f"end={end}")
    for kind in ("video", "tactile"):
        for name, entry in modality.get(kind, {}).items():
            original = (entry or {}).get("original_key", f"{kind}.{name}")
            if original not in features:
                raise ModalityError(f"{where}: {kind}.{name}: original_key {original!r} is not "
                                    "a feature of info.json")


def read_modality(root: Path, features: dict[str, dict]) -> dict:
    """The dataset's modality.json, checked against its features; {} when it has none."""
    path = Path(root) / MODALITY_FILE
    if not path.is_file():
        return {}
    try:
        modality = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ModalityError(f"{path}: not valid JSON ({err})") from err
    check_modality(modality, features, str(path))
    return modality


def modality_slice(modality: dict, key: str) -> Slice | None:
    """`action.motion_token` / `state.left_arm` -> the column slice it names, or None."""
    kind, _, name = key.partition(".")
    span = modality.get(kind, {}).get(name) if kind in SLICED_COLUMNS else None
    return None if span is None else Slice(SLICED_COLUMNS[kind], span["start"], span["end"])
