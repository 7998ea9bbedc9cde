"""Strict YAML configuration loading with line-accurate error reporting.

This module is generic: it knows nothing about gatewayd's own schema. It

* parses YAML with *safe* semantics only (no arbitrary Python tags),
* rejects duplicate mapping keys at any depth,
* remembers the 1-based line of every mapping key and sequence item, keyed by
  the location tuple of that value in the loaded data (``LineMap``), and
* validates the data against a pydantic model, turning every validation error
  into a ``FILE:LINE: message`` problem collected in a single ``ConfigError``.

Typical use::

    cfg = load_model("arm7.yaml", GatewayConfig)

Model validators can point at a precise sub-location by raising
``LocatedError(("nodes", 3, "node_id"), "duplicate node id 5")``; the location
is relative to the location of the model (or field) being validated.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from .errors import ConfigError, LocatedError  # noqa: F401  (re-exported: the loader's errors)

__all__ = [
    "ConfigError",
    "LineMap",
    "LocatedError",
    "Loc",
    "format_loc",
    "format_problem",
    "load_model",
    "load_model_text",
    "load_text",
    "load_yaml",
    "problems_from_validation_error",
    "validate_model",
]

Loc = tuple[Any, ...]
"""A location in loaded data: mapping keys and sequence indices, outermost first."""

M = TypeVar("M", bound=BaseModel)

try:  # libyaml-backed parser when available (much faster); same safe semantics.
    _BaseLoader: type[yaml.SafeLoader] = yaml.CSafeLoader  # type: ignore[assignment]
except AttributeError:  # pragma: no cover - depends on how PyYAML was built
    _BaseLoader = yaml.SafeLoader

_MERGE_TAG = "tag:yaml.org,2002:merge"


class _StrictSafeLoader(_BaseLoader):  # type: ignore[misc, valid-type]
    """SafeLoader (no custom constructors added: unknown tags are refused). A standard tag whose
    value it cannot hold (``!!int x``, ``!!timestamp 2020-13-45``, ``!!bool maybe``) is refused at
    its node's line, like an unknown tag, instead of escaping as a bare ValueError/KeyError."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except yaml.YAMLError:
            raise
        except (ValueError, KeyError, TypeError, OverflowError, IndexError) as e:
            tag = node.tag.replace("tag:yaml.org,2002:", "!!")
            detail = f": {e}" if not isinstance(e, KeyError) else ""
            raise yaml.constructor.ConstructorError(
                None, None, f"{tag} cannot hold {node.value!r}{detail}", node.start_mark) from None


# --------------------------------------------------------------------------- errors


def format_problem(file: str | Path, line: int, message: str) -> str:
    """Format one problem as ``FILE:LINE: message``."""
    return f"{file}:{line}: {message}"


# --------------------------------------------------------------------------- line map


class LineMap(Mapping[Loc, int]):
    """Maps data locations (tuples of keys/indices) to 1-based source lines."""

    __slots__ = ("_lines",)

    def __init__(self, lines: dict[Loc, int] | None = None) -> None:
        self._lines: dict[Loc, int] = lines if lines is not None else {}

    def __getitem__(self, loc: Loc) -> int:
        return self._lines[tuple(loc)]

    def __iter__(self) -> Iterator[Loc]:
        return iter(self._lines)

    def __len__(self) -> int:
        return len(self._lines)

    def __repr__(self) -> str:
        return f"LineMap({len(self._lines)} entries)"

    def _child(self, prefix: Loc, seg: Any) -> Loc | None:
        """Return ``prefix + (seg,)`` if known, tolerating int/str key spelling."""
        cand = prefix + (seg,)
        try:
            if cand in self._lines:
                return cand
        except TypeError:  # unhashable segment
            return None
        alt: Any = None
        if isinstance(seg, str) and seg.lstrip("-").isdigit():
            alt = int(seg)
        elif isinstance(seg, int) and not isinstance(seg, bool):
            alt = str(seg)
        if alt is not None and prefix + (alt,) in self._lines:
            return prefix + (alt,)
        return None

    def line_for(self, loc: Loc) -> int:
        """Line of the longest existing prefix of ``loc`` (1 for the empty prefix)."""
        prefix: Loc = ()
        line = 1
        for seg in tuple(loc):
            nxt = self._child(prefix, seg)
            if nxt is None:
                break
            prefix = nxt
            line = self._lines[prefix]
        return line

    def resolve(self, loc: Loc) -> tuple[Loc, int]:
        """Like :meth:`line_for`, but skip pydantic-only segments (union member labels).

        Returns ``(data_loc, line)`` where ``data_loc`` is ``loc`` without the
        segments that were skipped because they do not exist in the data while
        the following segment does (e.g. ``('src', 0, 'CanSource', 'bus')``).
        """
        loc = tuple(loc)
        out: list[Any] = []
        prefix: Loc = ()
        line = 1
        i = 0
        matching = True
        while i < len(loc):
            seg = loc[i]
            if matching:
                nxt = self._child(prefix, seg)
                if nxt is None and isinstance(seg, str) and i + 1 < len(loc):
                    skip = self._child(prefix, loc[i + 1])
                    if skip is not None:  # `seg` is a label pydantic inserted
                        prefix, line = skip, self._lines[skip]
                        out.append(loc[i + 1])
                        i += 2
                        continue
                if nxt is None:
                    matching = False
                else:
                    prefix, line = nxt, self._lines[nxt]
            out.append(seg)
            i += 1
        return tuple(out), line


# --------------------------------------------------------------------------- YAML


def _yaml_problem(filename: str, text: str, err: yaml.YAMLError) -> str:
    """Turn a PyYAML exception into a ``FILE:LINE: message`` problem."""
    if isinstance(err, yaml.MarkedYAMLError):
        mark = err.problem_mark or err.context_mark
        line = mark.line + 1 if mark is not None else 1
        msg = err.problem or err.context or "invalid YAML"
        if err.context and err.problem:
            ctx_line = f" at line {err.context_mark.line + 1}" if err.context_mark else ""
            msg = f"{msg} ({err.context}{ctx_line})"
        prefix = "refused YAML" if isinstance(err, yaml.constructor.ConstructorError) else "invalid YAML"
        return format_problem(filename, line, f"{prefix}: {msg}")
    if isinstance(err, yaml.reader.ReaderError):
        line = text.count("\n", 0, max(err.position, 0)) + 1
        return format_problem(filename, line, f"invalid YAML: {err.reason}")
    return format_problem(filename, 1, f"invalid YAML: {err}")


def _walk(
    loader: Any,
    node: yaml.Node,
    loc: Loc,
    lines: dict[Loc, int],
    dups: list[tuple[int, str]],
    seen: set[int],
) -> None:
    """Record lines below ``node`` and collect duplicate keys (each node once)."""
    if id(node) in seen:  # alias of an already walked node (also stops recursion)
        return
    seen.add(id(node))
    if isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            sub = loc + (i,)
            lines[sub] = item.start_mark.line + 1
            _walk(loader, item, sub, lines, dups, seen)
    elif isinstance(node, yaml.MappingNode):
        explicit = {id(k) for k, _ in node.value if k.tag != _MERGE_TAG}
        loader.flatten_mapping(node)  # resolves `<<` merges in place
        first: dict[Any, int] = {}
        children: dict[Any, tuple[yaml.Node, yaml.Node]] = {}
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                continue  # the constructor reports unhashable keys itself
            key_line = key_node.start_mark.line + 1
            if id(key_node) in explicit:
                if key in first:
                    dups.append(
                        (key_line, f"duplicate key {key!r} (first defined at line {first[key]})")
                    )
                else:
                    first[key] = key_line
            children[key] = (key_node, value_node)  # explicit keys override merged
        for key, (key_node, value_node) in children.items():
            sub = loc + (key,)
            lines[sub] = key_node.start_mark.line + 1
            _walk(loader, value_node, sub, lines, dups, seen)


def load_text(text: str, filename: str) -> tuple[Any, LineMap]:
    """Parse YAML ``text`` (shown as ``filename`` in problems); see :func:`load_yaml`."""
    loader = _StrictSafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None, LineMap()
        lines: dict[Loc, int] = {}
        dups: list[tuple[int, str]] = []
        _walk(loader, node, (), lines, dups, set())
        if dups:
            dups.sort(key=lambda d: d[0])
            raise ConfigError([format_problem(filename, ln, msg) for ln, msg in dups])
        data = loader.construct_document(node)
    except yaml.YAMLError as err:
        raise ConfigError([_yaml_problem(filename, text, err)]) from None
    finally:
        loader.dispose()
    return data, LineMap(lines)


def _read(path: str | Path) -> tuple[str, str]:
    """Read a config file as text; returns ``(display_name, text)``."""
    name = str(path)
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        raise ConfigError([format_problem(name, 1, "file not found")]) from None
    except OSError as err:
        raise ConfigError([format_problem(name, 1, f"cannot read file: {err.strerror or err}")]) from None
    try:
        return name, raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise ConfigError([format_problem(name, line, "file is not valid UTF-8")]) from None


def load_yaml(path: str | Path) -> tuple[Any, LineMap]:
    """Load a YAML file safely, rejecting duplicate keys; return ``(data, lines)``.

    Raises :class:`ConfigError` for unreadable files, YAML syntax errors,
    refused tags and duplicate keys. An empty document yields ``None``.
    """
    name, text = _read(path)
    return load_text(text, name)


# --------------------------------------------------------------------------- pydantic


def format_loc(loc: Loc) -> str:
    """Render a location as ``sources[0].nodes[1].node_id``."""
    out: list[str] = []
    for seg in loc:
        if isinstance(seg, int) and not isinstance(seg, bool):
            out.append(f"[{seg}]")
        elif isinstance(seg, str) and seg.startswith("["):
            out.append(seg)  # pydantic markers such as '[key]'
        elif isinstance(seg, str) and seg and not any(c in seg for c in ".[] \t"):
            out.append(f".{seg}" if out else seg)
        else:
            out.append(f"[{seg!r}]")
    return "".join(out)


def _prefixed(loc: Loc, message: str) -> str:
    where = format_loc(loc)
    return f"{where}: {message}" if where else message


def problems_from_validation_error(
    err: ValidationError, lines: LineMap, filename: str, prefix: Loc = ()
) -> list[str]:
    """Convert every error of ``err`` into ``FILE:LINE: message``, sorted by line.

    ``prefix`` is the location of the validated value inside the file's data (for a part of the
    file validated on its own, e.g. one plugin's parameters).
    """
    found: list[tuple[int, int, str]] = []
    for idx, e in enumerate(err.errors()):
        loc: Loc = tuple(prefix) + tuple(e.get("loc", ()))
        kind = e.get("type", "")
        msg = e.get("msg", "")
        original = (e.get("ctx") or {}).get("error")
        if kind == "value_error" and isinstance(original, LocatedError):
            loc = loc + original.loc
            msg = original.message
        data_loc, line = lines.resolve(loc)
        if kind == "extra_forbidden" and data_loc:
            text = _prefixed(data_loc[:-1], f"unknown key {data_loc[-1]!r}")
        elif kind == "missing" and data_loc:
            last = data_loc[-1]
            what = f"item {last}" if isinstance(last, int) else f"required key {last!r}"
            text = _prefixed(data_loc[:-1], f"missing {what}")
        else:
            text = _prefixed(data_loc, msg)
        found.append((line, idx, format_problem(filename, line, text)))
    found.sort()
    return [p for _, _, p in found]


def validate_model(
    data: Any,
    lines: LineMap,
    model_cls: type[M],
    *,
    filename: str,
    context: dict[str, Any] | None = None,
) -> M:
    """Validate loaded ``data`` against ``model_cls``; raise :class:`ConfigError`."""
    if data is None:
        raise ConfigError([format_problem(filename, 1, "file is empty")])
    if not isinstance(data, dict):
        kind = {list: "a sequence"}.get(type(data), f"a {type(data).__name__}")
        raise ConfigError(
            [format_problem(filename, 1, f"top level must be a mapping, got {kind}")]
        )
    try:
        return model_cls.model_validate(data, context=context)
    except ValidationError as err:
        raise ConfigError(problems_from_validation_error(err, lines, filename)) from None


def load_model(
    path: str | Path, model_cls: type[M], *, context: dict[str, Any] | None = None
) -> M:
    """Load a YAML file and validate it against ``model_cls`` (see module docs)."""
    data, lines = load_yaml(path)
    return validate_model(data, lines, model_cls, filename=str(path), context=context)


def load_model_text(
    text: str,
    filename: str,
    model_cls: type[M],
    *,
    context: dict[str, Any] | None = None,
) -> M:
    """Like :func:`load_model`, from a string shown as ``filename``."""
    data, lines = load_text(text, filename)
    return validate_model(data, lines, model_cls, filename=filename, context=context)


def write_estimators_fragment(entries: list[dict[str, Any]], header: str, out: str | None) -> None:
    """A config fragment ``estimators: [entries]`` after the comment line(s) ``header``: to the file
    ``out`` (saying so on stderr), or to stdout when ``out`` is None (the calibration commands)."""
    import sys
    text = header + yaml.safe_dump({"estimators": entries}, sort_keys=False, default_flow_style=None)
    if out:
        with open(out, "w") as fh:
            fh.write(text)
        print(f"wrote {out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
