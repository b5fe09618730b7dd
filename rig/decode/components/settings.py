"""The thresholds of the anchoring of components (:func:`~rig.decode.components.anchor_components`)."""

from __future__ import annotations

from typing import NamedTuple

from rig.decode.errors import DecodeError

__all__ = ["AnchorSettings"]


class AnchorSettings(NamedTuple):
    """Thresholds of :func:`anchor_components`.

    Attributes
    ----------
    max_gap : int, pixels; longest gap between two components that a path crosses
    max_jump : float, rad; largest wrapped step chained through a surface gap
    linear_tolerance : float, rad; largest difference between the chained phase across a surface
        gap and the straight continuation of the slopes on both sides
    shadow_min_dn : float, DN; smallest average intensity of a shadow pixel (it sees a surface under
        the room light; darker pixels may see nothing)
    shadow_ratio : float; largest ``B / A`` of a shadow pixel, relative to the smaller ``B / A`` of the
        two ends
    tolerance : float, fringes; an estimate votes for the nearest integer when it is this close
    min_votes : int; fewest votes of an accepted offset
    max_dissent : float; largest votes of any other offset, as a fraction of the winner's
    use_columns : bool; also cross surface gaps along image columns
    sharp_ratio : float; at the shadowed surface's end of a shadow, ``B / A`` of the last usable pixel
        over that two pixels further from the shadow must be at least this (a cast shadow's edge is
        sharp; the fading edge of grazing light is not)
    min_shadow_px : int, pixels; shortest shadow (a pixel or two without fringes at an edge are mixed
        pixels more often than a shadow)
    min_shadow_votes : int; fewest shadow votes of an offset accepted from shadows alone
    min_enclosure : float; surface gaps link two components only when one is an island in the other:
        at least this fraction of its exits (the ends of its runs along rows and columns) meet the other
        within ``max_gap``
    """

    max_gap: int = 48
    max_jump: float = 2.0
    linear_tolerance: float = 1.0
    shadow_min_dn: float = 3.0
    shadow_ratio: float = 0.35
    tolerance: float = 0.2
    min_votes: int = 12
    max_dissent: float = 0.1
    use_columns: bool = True
    sharp_ratio: float = 0.75
    min_shadow_px: int = 3
    min_shadow_votes: int = 8
    min_enclosure: float = 0.9


def _check(settings: AnchorSettings) -> None:
    if settings.max_gap < 1:
        raise DecodeError(f"max_gap: expected at least 1 pixel, got {settings.max_gap}")
    if not 0 < settings.tolerance < 0.5:
        raise DecodeError(f"tolerance: expected a value in (0, 0.5) fringes, got {settings.tolerance}")
    if settings.min_votes < 1:
        raise DecodeError(f"min_votes: expected at least 1, got {settings.min_votes}")
    if not 0 <= settings.max_dissent < 1:
        raise DecodeError(f"max_dissent: expected a value in [0, 1), got {settings.max_dissent}")
