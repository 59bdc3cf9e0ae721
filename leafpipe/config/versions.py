"""Versions of the shot schema and the upgrades between them (OpenTimelineIO's pattern).

A shot file says which version of the schema it is written in (``version: N``). Each version that
is no longer the current one has one small upgrade function, registered with :func:`upgrade_from`
by the version it upgrades *from*, which turns plain data of version N into plain data of version
N + 1; :func:`upgrade` chains them, so every stage sees the current schema only and old files keep
loading. A version newer than :data:`SCHEMA_VERSION` is refused (an older leafpipe cannot know what
its keys mean).

A key that leaves the schema is listed in :data:`REMOVED_KEYS`: the upgrade drops it (when it was
already ignored) or moves its value to what replaced it; a file of the version that removed it, or
a later one, is refused at the key with what replaced it. Upgrades change no key path they do not
remove or rename, so errors in upgraded data are still located at the file's lines.

History:
    1 -> 2: ``render.aov_spp`` removed (ignored since the AOVs and Cryptomatte come from the
    beauty's own samples); nothing else changed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

SCHEMA_VERSION = 2


@dataclass(frozen=True)
class RemovedKey:
    """A key that left the schema: its path, the first version without it, and what replaced it."""

    path: tuple[str, ...]
    version: int
    replaced_by: str

    @property
    def dotted(self) -> str:
        return ".".join(self.path)


REMOVED_KEYS: tuple[RemovedKey, ...] = (
    RemovedKey(("render", "aov_spp"), 2, "the AOVs and Cryptomatte come from the beauty's own samples "
               "(render.spp); delete the key"),
)

_UPGRADES: dict[int, Callable[[dict], dict]] = {}


def upgrade_from(version: int):
    """Register the function that upgrades plain shot data of schema ``version`` to ``version + 1``."""

    def register(fn: Callable[[dict], dict]) -> Callable[[dict], dict]:
        if version in _UPGRADES:
            raise RuntimeError(f"two upgrade functions from schema version {version}")
        _UPGRADES[version] = fn
        return fn

    return register


def upgrade(raw: dict, version: int) -> dict:
    """Plain shot data of schema ``version`` (1 .. :data:`SCHEMA_VERSION`) as data of the current
    version (a new dict; ``raw`` is not changed)."""
    for v in range(version, SCHEMA_VERSION):
        raw = _UPGRADES[v](raw)
    return {**raw, "version": SCHEMA_VERSION}


def history() -> list[tuple[int, str]]:
    """(version it upgrades from, what the upgrade does: its docstring) of every registered upgrade."""
    return [(v, " ".join((_UPGRADES[v].__doc__ or "").split())) for v in sorted(_UPGRADES)]


def removed_in(raw: dict, version: int) -> list[RemovedKey]:
    """The keys of :data:`REMOVED_KEYS` that ``raw``, written in schema ``version``, still has though
    its version no longer knows them."""
    return [k for k in REMOVED_KEYS if version >= k.version and _has(raw, k.path)]


def _has(raw, path: tuple[str, ...]) -> bool:
    for p in path:
        if not isinstance(raw, dict) or p not in raw:
            return False
        raw = raw[p]
    return True


def _without(raw: dict, path: tuple[str, ...]) -> dict:
    """``raw`` less the key at ``path`` (copies along the path only)."""
    head, *rest = path
    if head not in raw:
        return raw
    if not rest:
        return {k: v for k, v in raw.items() if k != head}
    if not isinstance(raw[head], dict):
        return raw
    return {**raw, head: _without(raw[head], tuple(rest))}


# ----------------------------------------------------------------------------- upgrades
@upgrade_from(1)
def _v1(raw: dict) -> dict:
    """``render.aov_spp`` is dropped (version 1 already ignored it: the AOVs and Cryptomatte come
    from the beauty's own samples)."""
    return _without(raw, ("render", "aov_spp"))
