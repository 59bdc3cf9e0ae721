"""Loading a shot: YAML with line tracking, ``-D`` overrides (applied to the file's data, in its
schema version), the upgrade to the current version, validation with located errors."""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from leafpipe.errors import ConfigError
from leafpipe.config.base import StrictModel
from leafpipe.config.assets import check_emitter_assets
from leafpipe.config.resources import check_resources
from leafpipe import __version__
from leafpipe.config.schema import Shot
from leafpipe.config.versions import SCHEMA_VERSION, removed_in, upgrade

# ----------------------------------------------------------------------------- loading
class LoadedShot:
    """A validated shot plus where it came from (for located errors and relative paths)."""

    def __init__(self, shot: Shot, path: Path | None, raw: dict, overrides: list[str],
                 lines: dict | None = None):
        self.shot, self.path, self.raw, self.overrides = shot, path, raw, list(overrides)
        self.lines = lines or {}

    def line_of(self, *key) -> int | None:
        return _locate(self.lines, tuple(key))

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path else Path.cwd()

    def resolve(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else self.base_dir / p

    def config_hash(self) -> str:
        """sha256 of the validated shot (canonical JSON of the shot upgraded to the current schema,
        less ``version`` and ``outputs.preview``), and of the contents of every file it names
        (:meth:`asset_files`): equal shots and assets, equal hash, so re-exporting a tree or
        repainting a scan re-renders the frames that used it. The schema version is the file's
        format, not the shot: a file of version 1 and its version-2 twin hash alike, and a later
        version bump alone re-renders nothing. The preview's view settings change no pixel of a
        frame or sample of a cache, so changing them keeps complete frames and layers (a kept
        frame's header keeps the preview settings it was rendered with; ``leafpipe preview
        --exposure/--view`` override them)."""
        data = self.shot.model_dump(mode="json")
        data.pop("version")
        data.get("outputs", {}).pop("preview", None)
        data["_asset_sha256"] = {key: _file_sha256(self.resolve(f)) for key, f in self.asset_files()}
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def asset_files(self) -> list[tuple[str, str]]:
        """(key, file as written) of every file the shot names: set meshes, from_mesh assets, leaf
        textures, the environment map, a motion dataset and a USD camera."""
        s = self.shot
        out = [(f"set[{i}].file", x.file) for i, x in enumerate(s.set)]
        out += [(f"emitters[{i}].from_mesh.file", e.from_mesh.file) for i, e in enumerate(s.emitters)
                if e.from_mesh is not None]
        out += [(f"ground.{k}.file", t.file) for k in ("mesh", "heightmap") if (t := getattr(s.ground, k)) is not None]
        for i, sp in enumerate(s.leaves.species):
            tx = getattr(sp, "textures", None)
            out += [(f"leaves.species[{i}].textures.{r}", getattr(tx, r)) for r in ("albedo", "opacity", "translucency")
                    if tx is not None and getattr(tx, r, None)]
        out += [(k, f) for k, f in (("lighting.envmap", s.lighting.envmap), ("simulation.dataset", s.simulation.dataset))
                if f]
        if s.camera.usd is not None:
            out.append(("camera.usd.file", s.camera.usd.file))
        return out


def _file_sha256(path: Path) -> str | None:
    """sha256 of a file's bytes, cached by (path, size, mtime); None for a file that cannot be read
    (the asset checks refuse it where it matters)."""
    try:
        st = path.stat()
    except OSError:
        return None
    return _sha256_cached(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _sha256_cached(path: str, size: int, mtime_ns: int) -> str | None:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    return h.hexdigest()


class _Loader(yaml.SafeLoader):
    """Safe loader that rejects duplicate keys."""


def _refuse_aliases(text: str, file: str) -> None:
    """YAML anchors and aliases are refused (an "alias bomb" of nested aliases expands exponentially);
    the event scan is linear in the file, so a hostile file is rejected at once."""
    for event in yaml.parse(text, Loader=_Loader):
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None):
            raise ConfigError("YAML anchors and aliases (&name, *name) are not allowed in shot files",
                              file=file, line=event.start_mark.line + 1)


def _compose(text: str, file: str):
    try:
        _refuse_aliases(text, file)
        return yaml.compose(text, Loader=_Loader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        line = mark.line + 1 if mark else None
        raise ConfigError(f"YAML syntax error: {e.problem or e}", file=file, line=line) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"YAML error: {e}", file=file) from None


def _to_python(node, file: str, path: tuple, lines: dict):
    """Convert a composed YAML node into plain Python, recording each key path's line."""
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        out = {}
        for knode, vnode in node.value:
            if not isinstance(knode, yaml.ScalarNode):
                raise ConfigError("mapping keys must be plain strings", file=file,
                                  line=knode.start_mark.line + 1, key=_dotted(path))
            key = knode.value
            if key in out:
                raise ConfigError(f"duplicate key {key!r}", file=file, line=knode.start_mark.line + 1,
                                  key=_dotted(path + (key,)))
            out[key] = _to_python(vnode, file, path + (key,), lines)
            lines[path + (key,)] = knode.start_mark.line + 1
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_to_python(v, file, path + (i,), lines) for i, v in enumerate(node.value)]
    if node.tag.startswith("!") and not node.tag.startswith("tag:yaml.org"):
        raise ConfigError(f"YAML tags are not allowed ({node.tag})", file=file, line=node.start_mark.line + 1,
                          key=_dotted(path))
    try:
        return _construct_scalar(node)
    except yaml.YAMLError as e:
        raise ConfigError(f"bad value: {e}", file=file, line=node.start_mark.line + 1, key=_dotted(path)) from None


def _construct_scalar(node):
    loader = _Loader("")
    try:
        return loader.construct_object(node, deep=True)
    finally:
        loader.dispose()


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def parse_override(text: str) -> tuple[tuple, Any]:
    """Parse ``key.path=value`` (value as YAML; list items as ``emitters.0.center``)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key.path=value", file="-D")
    key, _, value = text.partition("=")
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r} has no key", file="-D")
    try:
        parsed = yaml.load(value, Loader=_Loader) if value.strip() else ""
    except yaml.YAMLError:
        parsed = value
    parts = tuple(int(p) if p.isdigit() else p for p in key.split("."))
    return parts, parsed


def _apply_override(raw: dict, parts: tuple, value, text: str):
    node = raw
    for i, p in enumerate(parts[:-1]):
        if isinstance(node, list):
            if not isinstance(p, int) or p >= len(node):
                raise ConfigError(f"override {text!r}: no list item {p}", file="-D", key=_dotted(parts[:i + 1]))
            node = node[p]
        else:
            if p not in node or not isinstance(node[p], (dict, list)):
                node[p] = {}
            node = node[p]
    last = parts[-1]
    if isinstance(node, list):
        if not isinstance(last, int) or last >= len(node):
            raise ConfigError(f"override {text!r}: no list item {last}", file="-D", key=_dotted(parts))
    node[last] = value


def _expected(err: dict) -> str | None:
    t = err.get("type", "")
    ctx = err.get("ctx") or {}
    table = {
        "int_parsing": "an integer", "int_type": "an integer", "int_from_float": "an integer",
        "float_parsing": "a number", "float_type": "a number", "bool_parsing": "true or false",
        "bool_type": "true or false", "string_type": "a string", "dict_type": "a mapping",
        "list_type": "a list", "tuple_type": "a list", "model_type": "a mapping",
        "missing": "a value", "extra_forbidden": "one of the known keys",
    }
    if t in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[t]
        bound = next(iter(ctx.values())) if ctx else "?"
        return f"a value {op} {bound}"
    if t in ("literal_error", "value_error"):
        return ctx.get("expected")
    if t in ("too_short", "too_long"):
        return f"{ctx.get('min_length', ctx.get('max_length', '?'))} items" if t == "too_short" else \
            f"at most {ctx.get('max_length')} items"
    if t == "string_pattern_mismatch":
        return f"a string matching {ctx.get('pattern')}"
    return table.get(t)


def _first_error(errors: Sequence[Any]) -> Any:
    """The error to report: an unknown key first (a typo such as ``emiters:`` also makes the key it
    meant "missing"; the typo is the cause), else pydantic's first."""
    return next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])


def _unknown_key(loc: tuple, known: list[str]) -> tuple[str, str | None]:
    """(message, expected) for an unknown key, with a "did you mean" for a near miss."""
    import difflib

    close = difflib.get_close_matches(str(loc[-1]), known, n=1, cutoff=0.6) if loc else []
    msg = f"unknown key (did you mean {close[0]!r}?)" if close else "unknown key"
    return msg, (f"one of: {', '.join(known)}" if known else None)


def _known_keys(model, loc: tuple) -> list[str]:
    """Names of the fields valid at the mapping that holds ``loc[-1]``."""
    cur = model
    for p in loc[:-1]:
        if isinstance(p, int):
            continue
        f = getattr(cur, "model_fields", {}).get(p)
        if f is None:
            return []
        ann = f.annotation
        cur = _model_of(ann)
        if cur is None:
            return []
    return sorted(getattr(cur, "model_fields", {}).keys())


def _model_of(ann):
    import typing

    if isinstance(ann, type) and issubclass(ann, StrictModel):
        return ann
    for a in typing.get_args(ann):
        m = _model_of(a)
        if m is not None:
            return m
    return None


def _locate(lines: dict, loc: tuple) -> int | None:
    for n in range(len(loc), -1, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def validate_dict(raw: Any, *, file: str, lines: dict | None = None,
                  override_paths: dict | None = None) -> Shot:
    """Validate plain data of any known schema version as a Shot (upgraded to the current
    version, :mod:`.versions`), raising the first error as a located ConfigError."""
    lines = lines or {}
    override_paths = override_paths or {}
    if not isinstance(raw, dict):
        raise ConfigError("a shot file must be a YAML mapping", file=file, line=1,
                          got=type(raw).__name__, expected=f"a mapping with version: {SCHEMA_VERSION}")
    if "version" not in raw:
        raise ConfigError("missing schema version", file=file, line=1, key="version", expected=f"version: {SCHEMA_VERSION}")
    version = raw["version"]
    where_file, where_line = _where(file, lines, override_paths, ("version",))
    if type(version) is not int or version < 1:
        raise ConfigError("unsupported schema version", file=where_file, line=where_line, key="version",
                          got=version, expected=f"an integer 1..{SCHEMA_VERSION}")
    if version > SCHEMA_VERSION:
        raise ConfigError(f"schema version {version} is newer than this leafpipe ({__version__}) reads: "
                          "upgrade leafpipe", file=where_file, line=where_line, key="version", got=version,
                          expected=f"at most {SCHEMA_VERSION}")
    for gone in removed_in(raw, version):
        where_file, where_line = _where(file, lines, override_paths, gone.path)
        raise ConfigError(f"removed in schema version {gone.version}: {gone.replaced_by}", file=where_file,
                          line=where_line, key=gone.dotted)
    raw = upgrade(raw, version)
    try:
        shot = Shot.model_validate(raw)
    except ValidationError as exc:
        err = _first_error(exc.errors(include_url=False))
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith(("function-", "tagged-"))))
        # pydantic appends the union member name to locs of union-typed fields: drop those not in data
        full_loc = loc
        loc = _trim_loc(raw, loc)
        key = _dotted(loc)
        msg = err["msg"]
        if err["type"] == "missing" and len(full_loc) > len(loc) and isinstance(full_loc[len(loc)], int):
            n = _node_at(raw, loc)
            err = {"type": "too_short", "input": n, "ctx": {}}
            msg = "too few items"
            expected_override = f"at least {full_loc[len(loc)] + 1} items"
        else:
            expected_override = None
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        expected = expected_override or _expected(err)
        if err["type"] == "extra_forbidden":
            msg, expected = _unknown_key(loc, _known_keys(Shot, loc))
        where_file, where_line = _where(file, lines, override_paths, loc)
        has_got = err["type"] != "missing" and "input" in err
        got = err.get("input") if has_got else None
        if isinstance(got, dict):
            got, has_got = None, False     # a check of a whole section: its message says what is wrong
        elif isinstance(got, list) and len(repr(got)) > 60:
            got = f"a list of {len(got)} items"
        raise ConfigError(msg, file=where_file, line=where_line, key=key or None, got=got,
                          expected=expected, has_got=has_got) from None
    return shot


def _where(file: str, lines: dict, override_paths: dict, loc: tuple) -> tuple[str, int | None]:
    """(file, line) of the value at ``loc``: its ``-D`` override (no line) if one set it, else its line."""
    for opath, otext in override_paths.items():
        if loc[:len(opath)] == opath or opath[:len(loc)] == loc:
            return f"{file} (-D {otext})", None
    return file, _locate(lines, loc)


def _node_at(raw, loc):
    node = raw
    for p in loc:
        node = node[p]
    return node


def _trim_loc(raw, loc):
    out, node = [], raw
    for p in loc:
        if isinstance(node, dict) and p in node:
            out.append(p)
            node = node[p]
        elif isinstance(node, list) and isinstance(p, int) and p < len(node):
            out.append(p)
            node = node[p]
        elif isinstance(node, (dict,)) and isinstance(p, str):
            out.append(p)  # missing or unknown key
            break
        else:
            break
    return tuple(out)


def load_shot(path: str | os.PathLike, overrides: Sequence[str] = (), workload: str = "render",
              memory_bytes: int | None = None) -> LoadedShot:
    """Load, override and validate a shot file; raise ConfigError with file/line/key on any problem
    (including a leaf count that ``workload``, see :data:`WORKLOADS`, cannot hold in memory: this
    machine's, or ``memory_bytes`` for the machine the work will run on)."""
    path = Path(path)
    file = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("shot file not found", file=file) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read shot file: {e}", file=file) from None
    node = _compose(text, file)
    if node is None:
        raise ConfigError("shot file is empty", file=file, line=1, expected=f"a mapping with version: {SCHEMA_VERSION}")
    lines: dict = {}
    raw = _to_python(node, file, (), lines)
    override_paths = {}
    for text_ov in overrides:
        parts, value = parse_override(text_ov)
        if isinstance(raw, dict):
            _apply_override(raw, parts, value, text_ov)
        override_paths[parts] = text_ov
    shot = validate_dict(raw, file=file, lines=lines, override_paths=override_paths)
    loaded = LoadedShot(shot, path, raw, list(overrides), lines)
    check_emitter_assets(loaded)
    check_resources(loaded, workload, memory_bytes)
    return loaded
