"""One way to configure: frozen dataclasses with typed overrides that fail loudly.

Every configuration in raymvs (the pipeline's stages, the model, training, the loss weights) is a
frozen dataclass deriving from :class:`Settings`, so all of them share one override mechanism:

    cfg.with_overrides(max_size=800)           # typed Python values; unknown names raise
    cfg.with_settings(["max_size=800"])         # KEY=VALUE texts (``--set``), parsed by field type
    type(cfg).from_dict(json.loads(text))       # a saved config (lists become tuples)

Errors are ``ValueError`` with one line that names the class and lists the valid keys, which the
commands turn into one-line usage errors. Nothing here is ever ``eval``-ed.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
import typing
from collections.abc import Iterable
from typing import Any

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")
_KIND_TEXT = {"bool": "true or false", "int": "an integer", "float": "a finite number"}


def parse_setting(text: str) -> tuple[str, str]:
    """``"KEY=VALUE"`` -> (key, raw value); ``-`` in keys reads as ``_``."""
    key, sep, raw = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or not key:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return key, raw.strip()


def _kinds(annotation: Any) -> list[str]:
    """Type names of an annotation (a string such as ``'float | None'`` under
    ``from __future__ import annotations``, or a type)."""
    if isinstance(annotation, type):
        return [annotation.__name__]
    text = str(annotation)
    return [k.strip() for k in text.split("|")]


def parse_value(key: str, raw: str, annotation: Any) -> Any:
    """``raw`` read as a value of a field annotated ``annotation``.

    bool: true / false (also 1 / 0, yes / no, on / off); int; float (finite); str (non-empty);
    ``none`` where the annotation allows None; ``tuple[X, ...]``: comma-separated X values.
    """
    kinds = _kinds(annotation)
    if "None" in kinds and raw.lower() in ("none", "null"):
        return None
    kind = next(k for k in kinds if k != "None")
    if kind.startswith("tuple["):
        inner = kind[len("tuple[") : -1].split(",")[0].strip()
        items = [p.strip() for p in raw.split(",") if p.strip()]
        return tuple(parse_value(key, p, inner) for p in items)
    word = raw.lower()
    try:
        if kind == "bool":
            if word not in _TRUE + _FALSE:
                raise ValueError
            return word in _TRUE
        if kind == "int":
            return int(raw)
        if kind == "float":
            value = float(raw)
            if value != value or value in (float("inf"), float("-inf")):
                raise ValueError
            return value
    except ValueError:
        none = " or none" if "None" in kinds else ""
        raise ValueError(f"{key} must be {_KIND_TEXT[kind]}{none}, got {raw!r}") from None
    if not raw:
        raise ValueError(f"{key} must not be empty")
    return raw


def _resolved_types(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - fall back to the annotation strings
        return {f.name: f.type for f in dataclasses.fields(cls)}


class Settings:
    """Mixin for frozen dataclasses: ``with_overrides``, ``with_settings``, ``from_dict``,
    ``to_dict``. Subclasses validate their values in ``__post_init__`` (ValueError)."""

    @classmethod
    def option_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]

    @classmethod
    def _reject_unknown(cls, keys: Iterable[str]) -> None:
        unknown = sorted(set(keys) - set(cls.option_names()))
        if unknown:
            raise ValueError(
                f"{cls.__name__}: unknown option(s) {', '.join(unknown)}; "
                f"valid options: {', '.join(cls.option_names())}"
            )

    def with_overrides(self, **overrides: Any):
        """A copy with these fields replaced (ValueError naming the valid ones on a typo)."""
        self._reject_unknown(overrides)
        return dataclasses.replace(self, **overrides)  # type: ignore[type-var]

    def with_settings(self, settings: Iterable[str]):
        """``with_overrides`` from ``KEY=VALUE`` texts, each value read as its field's type."""
        annotations = {f.name: f.type for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        overrides: dict[str, Any] = {}
        for text in settings:
            key, raw = parse_setting(text)
            self._reject_unknown([key])
            overrides[key] = parse_value(key, raw, annotations[key])
        return self.with_overrides(**overrides)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        """The config saved by :meth:`to_dict` (JSON / TOML): unknown keys raise, lists become
        tuples where the field is a tuple, nested Settings are rebuilt."""
        cls._reject_unknown(data)
        hints = _resolved_types(cls)
        values: dict[str, Any] = {}
        for name, value in data.items():
            hint = hints.get(name)
            base = typing.get_origin(hint) or hint
            if isinstance(value, list) and _allows_tuple(hint):
                value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
            elif isinstance(value, dict) and isinstance(base, type) and issubclass(base, Settings):
                value = base.from_dict(value)
            values[name] = value
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists, nested Settings as dicts)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, Settings):
                value = value.to_dict()
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out


def _allows_tuple(hint: Any) -> bool:
    if hint is None:
        return False
    if typing.get_origin(hint) is tuple or hint is tuple:
        return True
    return any(_allows_tuple(a) for a in typing.get_args(hint) if a is not type(None))


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field name: its docstring}`` of a dataclass whose fields are documented the way
    raymvs documents them: a string literal right after each field (read from the source, as
    Python keeps no such docstrings at run time). Fields without one map to ""."""
    docs = {f.name: "" for f in dataclasses.fields(cls)}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):  # no source (a frozen app): no docstrings
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in zip(body, body[1:] + [None], strict=True):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def type_text(annotation: Any) -> str:
    """A field's type as users read it: ``int``, ``float | None``, ``tuple[int, ...]``."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
    return str(text or annotation).replace("typing.", "")
