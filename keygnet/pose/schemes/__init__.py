"""The voting schemes, one registry: `get_scheme(name)` -> `Scheme`, `SCHEMES` (name -> Scheme, registration order).

A scheme is one file (a `Scheme` subclass, see `base`) and one `register_scheme(...)` line below; see docs/pose.md
"Adding a voting scheme". Unknown names raise keygnet.errors.ConfigError listing the registered ones.
"""

from __future__ import annotations

from ...errors import ConfigError
from .base import Displacements, KeypointErrors, PoseFit, Scheme, SegmentFrame, VoteErrorParts
from .offset import OffsetScheme
from .radial import RadialScheme
from .vector import VectorScheme

#: the registry: name -> scheme, in registration order (the order of CLI choices, tables and plots)
SCHEMES: dict[str, Scheme] = {}


def register_scheme(scheme: Scheme, replace: bool = False) -> Scheme:
    """Add a scheme to the registry under scheme.name (ConfigError when the name is taken, unless replace)."""
    name = getattr(scheme, "name", None)
    if not isinstance(scheme, Scheme) or not isinstance(name, str) or not name:
        raise ConfigError(f"a voting scheme must be a keygnet.pose.schemes.Scheme with a name; got {scheme!r}")
    if name in SCHEMES and not replace:
        raise ConfigError(f"voting scheme {name!r} is already registered")
    SCHEMES[name] = scheme
    return scheme


def unregister_scheme(name: str) -> None:
    """Remove a scheme from the registry (tests that register a toy scheme)."""
    SCHEMES.pop(name, None)


def get_scheme(name: str | Scheme) -> Scheme:
    """The registered scheme of a name (a Scheme passes through); ConfigError naming the registered ones."""
    if isinstance(name, Scheme):
        return name
    try:
        return SCHEMES[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown voting scheme {name!r}; expected one of {', '.join(SCHEMES)}") from None


def scheme_names() -> tuple[str, ...]:
    """The registered scheme names, in registration order (CLI choices)."""
    return tuple(SCHEMES)


register_scheme(RadialScheme())
register_scheme(OffsetScheme())
register_scheme(VectorScheme())

__all__ = ["SCHEMES", "Displacements", "KeypointErrors", "OffsetScheme", "PoseFit", "RadialScheme", "Scheme",
           "SegmentFrame", "VectorScheme", "VoteErrorParts", "get_scheme", "register_scheme", "scheme_names",
           "unregister_scheme"]
