"""Rerun views of whole-body touch: a recorded episode (`univlat viz`) or a live loop
(`univlat sim eval --viz`, `univlat deploy --viz`), the skin drawn as a body map.

rerun-sdk comes with the `viz` extra, in the range LeRobot 0.6's own `viz` extra also accepts
(so both install into one environment); without it `require_rerun` says what to install.
"""

from __future__ import annotations

from typing import Any

RERUN_RANGE = ">=0.32,<0.34"


def require_rerun() -> Any:
    """The `rerun` module, or an ImportError that names the extra to install."""
    try:
        import rerun
    except ImportError as err:
        raise ImportError(
            "the rerun views need rerun-sdk: pip install 'univlat[viz]' (rerun-sdk "
            f"{RERUN_RANGE}, the range LeRobot 0.6's viz extra accepts too)") from err
    return rerun
