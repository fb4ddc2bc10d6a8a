"""Typed configuration with lightfall's one-line messages (pydantic v2).

The scene file (:mod:`lightfall.scene.schema`) and the wind settings (:mod:`lightfall.shot.wind`) are
pydantic models built from :class:`Config`; the motion, launch, orientation-model and database
parameters are frozen dataclasses made by :func:`config_dataclass` on the same settings. Their
fields hold every default and range once (``Field(gt=..., ge=..., le=...)``, ``Literal``
choices). The value types here add what pydantic's lax mode does not check (a bool or a string
is not a number, a whole float is an integer). Every table words its own problems where they
arise (a wrap validator), and :func:`problems` joins the key path, one line per problem::

    <source>: <key path>: <value> <what is allowed>

where the key path numbers list items (``emitter[1].thickness``), an unknown key gets a
"did you mean" suggestion from the table's own keys, and a key that another kind of the same
table uses (a disc's ``radius`` in a box region) says so.
"""

from __future__ import annotations

import difflib
import functools
import math
import types
import typing
from dataclasses import dataclass
from typing import Annotated, Literal

import annotated_types
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, PlainValidator, ValidationError, model_validator
from pydantic.dataclasses import dataclass as pydantic_dataclass
from pydantic_core import PydanticCustomError

from lightfall.errors import LightfallError

__all__ = ["Config", "config_dataclass", "Number", "Integer", "StrictInteger", "FLOAT32_MAX", "Text", "Vector", "Range", "Variation", "choice", "fail", "fmt",
           "problems", "real", "vector_check"]


def config_dataclass(prefix: str):
    """Make a class a frozen dataclass validated by pydantic on :class:`Config`'s settings (an
    unknown field is an error). Its validators raise :func:`fail`; a bad value makes the
    constructor (and :func:`dataclasses.replace`) raise :class:`LightfallError` with the first
    problem in one line, ``<prefix><field>: <message>``."""

    def wrap(cls):
        cls._table_problems = model_validator(mode="wrap")(classmethod(_table_problems))
        cls = pydantic_dataclass(frozen=True, config=ConfigDict(extra="forbid"))(cls)
        init = cls.__init__

        @functools.wraps(init)
        def __init__(self, *args, **kwargs):
            try:
                init(self, *args, **kwargs)
            except ValidationError as e:
                raise LightfallError(problems(e, cls, prefix=prefix)[0]) from None

        cls.__init__ = __init__
        return cls

    return wrap


def fmt(value) -> str:
    """A value as the user wrote it (TOML-ish): numbers plain, strings quoted."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and abs(value) >= 10**24:  # hundreds of digits say no more than this
        return f"{float(value):.6g}" if abs(value) < 10**308 else f"an integer of {len(str(abs(value)))} digits"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        if value.is_integer() and abs(value) < 1e16:
            return str(int(value))
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(fmt(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {fmt(v)}" for k, v in value.items()) + "}"
    return repr(value)


def fail(message: str, at: str | None = None) -> PydanticCustomError:
    """An error to raise from a validator: ``message`` is the text after the key path; ``at``
    (a key, or a dotted path) extends the path of the failing value (for model validators)."""
    return PydanticCustomError("lightfall", "{message}", {"message": message, "at": at})


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


#: The largest float32 (about 3.4e38): the simulator and the USD output hold numbers as float32,
#: so every number field of a configuration has bounds within it (its own, from physics: tests
#: check that no float field of the scene is unbounded).
FLOAT32_MAX = 3.4028234663852886e38


def _as_finite(v, shown: str) -> float:
    """A number ``v`` as a finite float, or :func:`fail` naming it as ``shown``."""
    try:
        x = float(v)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise fail(f"{shown} is not a finite number; a finite real number is required")
    return x


def _finite(v) -> float:
    if not _is_number(v):
        raise fail(f"{fmt(v)} is not a number; a finite real number is required")
    return _as_finite(v, fmt(v))


def real(value, *, positive: bool = False) -> float:
    """``value`` (a Python or NumPy real) as a float, or :func:`fail` if it is not a finite
    real number (or not > 0 where ``positive``); the value is shown as Python writes it."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise fail(f"{value!r} is not a number; a finite real number is required")
    x = _as_finite(value, repr(value))
    if positive and x <= 0.0:
        raise fail(f"{value!r} must be > 0")
    return x


def _whole(v):
    if isinstance(v, float) and math.isfinite(v) and v.is_integer() and abs(v) <= 2**53:  # exactly that integer
        return int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise PydanticCustomError("lightfall_integer", "not an integer", {"value": fmt(v)})
    return v


def _strict_int(v):
    if isinstance(v, bool) or not isinstance(v, int):
        raise PydanticCustomError("lightfall_integer", "not an integer", {"value": repr(v) if isinstance(v, float)
                                                                          else fmt(v)})
    return v


def _text(v):
    if not isinstance(v, str):
        raise fail(f"{fmt(v)} is not a string; a string is required")
    return v.strip()


#: A finite real number (an int is accepted, a bool or a string is not).
Number = Annotated[float, BeforeValidator(_finite)]
#: An integer (a whole float such as 3.0 is accepted).
Integer = Annotated[int, BeforeValidator(_whole)]
#: An integer written as one (a seed: 3.0 is refused, a float cannot hold every 64-bit seed).
StrictInteger = Annotated[int, BeforeValidator(_strict_int)]
#: A string, stripped.
Text = Annotated[str, BeforeValidator(_text)]


def choice(*values: str, case=str.lower):
    """One of ``values``, matched after stripping and ``case`` (lower or upper)."""
    canon = {case(v): v for v in values}

    def norm(v):
        return canon.get(case(v.strip()), v) if isinstance(v, str) else v

    return Annotated[Literal[values], BeforeValidator(norm)]


def vector_check(n: int, *, gt=None, ge=None, le=None):
    """The check of a list of ``n`` finite numbers, each within the bounds: a function from the
    value to a tuple of floats that raises :func:`fail` naming what is wrong."""

    def check(v):
        if isinstance(v, tuple):
            v = list(v)
        if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
            raise fail(f"{fmt(v)} is not a list of {n} numbers; a list of {n} finite numbers is required")
        if not all(math.isfinite(float(x)) for x in v):
            raise fail(f"{fmt(v)} contains a non-finite number; finite real numbers are required")
        for op, bound, ok in ((">", gt, lambda x: x > gt), (">=", ge, lambda x: x >= ge), ("<=", le, lambda x: x <= le)):
            if bound is not None and not all(ok(float(x)) for x in v):
                raise fail(f"{fmt(v)}: every element must be {op} {fmt(bound)}")
        return tuple(float(x) for x in v)

    return check


def Vector(n: int, *, gt=None, ge=None, le=None):  # noqa: N802 (a type factory)
    """A list of ``n`` finite numbers (a tuple of floats), each within the bounds."""
    return Annotated[tuple[(float,) * n], BeforeValidator(vector_check(n, gt=gt, ge=ge, le=le))]


@dataclass(frozen=True)
class Variation:
    """A per-body quantity: each body draws ``lo + u (hi - lo)`` with u uniform in [0, 1)."""

    #: Smallest value (SI unit of the quantity).
    lo: float
    #: Largest value; equal to ``lo`` for a constant.
    hi: float

    @property
    def nominal(self) -> float:
        """The middle of the range: the emitter's representative value."""
        return 0.5 * (self.lo + self.hi)

    @property
    def is_constant(self) -> bool:
        return self.lo == self.hi

    def scaled(self, factor: float) -> "Variation":
        return Variation(self.lo * factor, self.hi * factor)


def _variation(v, ge: float, le: float, unit: str) -> Variation:
    if isinstance(v, Variation):
        return v
    allowed = f"must be in {fmt(ge)} .. {fmt(le)}{unit}"
    if isinstance(v, list):
        if len(v) != 2 or not all(_is_number(x) for x in v):
            raise fail(f"{fmt(v)} is not a number or a [min, max] range of two numbers")
        try:
            lo, hi = float(v[0]), float(v[1])
        except OverflowError:
            lo = hi = math.inf
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise fail(f"{fmt(v)} contains a non-finite number; finite real numbers are required")
        if not (ge <= lo <= le and ge <= hi <= le):
            raise fail(f"{fmt(v)} {allowed} (both ends of the range)")
        if lo > hi:
            raise fail(f"{fmt(v)} is not a range; [min, max] with min <= max is required")
        return Variation(lo, hi)
    x = _finite(v)
    if not ge <= x <= le:
        raise fail(f"{fmt(v)} {allowed}")
    return Variation(x, x)


def Range(ge: float, le: float, unit: str = ""):  # noqa: N802 (a type factory)
    """A number in [ge, le] (ge > 0) or a ``[min, max]`` range of them, as a :class:`Variation`;
    ``unit`` (" m", " kg") is named in messages."""
    if not 0 < ge <= le <= FLOAT32_MAX:
        raise ValueError(f"Range bounds {ge}, {le} must satisfy 0 < ge <= le <= FLOAT32_MAX")
    return Annotated[Variation, PlainValidator(lambda v: _variation(v, ge, le, unit))]


# ----------------------------------------------------------------------------------------------
# Problems in words where they arise: every table (a Config model, a config_dataclass) words
# its own missing and unknown keys and its fields' problems in a wrap validator; a table below
# has worded its own, and problems() only joins the key path.


def _strip(tp):
    """The model, list or union of models behind an annotation (Annotated and Optional removed)."""
    while typing.get_origin(tp) is Annotated:
        tp = typing.get_args(tp)[0]
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [_strip(a) for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else tuple(args)
    return tp


def _fields(model) -> dict:
    """The keys a model (or a pydantic dataclass) accepts (aliases where given) -> FieldInfo."""
    return {(f.alias or name): f for name, f in getattr(model, "__pydantic_fields__", {}).items()}


def _is_union(tp) -> bool:
    return isinstance(tp, tuple) and all(isinstance(m, type) and issubclass(m, BaseModel) for m in tp)


def _tag_field(members) -> str | None:
    """The discriminator key of a union of models (the field that is a Literal in every member)."""
    for name in _fields(members[0]):
        if all(name in _fields(m) and typing.get_origin(_fields(m)[name].annotation) is Literal for m in members):
            return name
    return None


def _tags(members) -> dict:
    """A union's tags -> its members."""
    key = _tag_field(members)
    return {t: m for m in members for t in typing.get_args(_fields(m)[key].annotation)}


def _constraints(tp):
    """The annotated_types constraints inside an annotation (through Annotated and Optional)."""
    if typing.get_origin(tp) is Annotated:
        head, *meta = typing.get_args(tp)
        for m in meta:
            yield from getattr(m, "metadata", (m,))
        yield from _constraints(head)
    elif typing.get_origin(tp) in (typing.Union, types.UnionType):
        for a in typing.get_args(tp):
            yield from _constraints(a)


def _bound(info, kind, name):
    for m in (*info.metadata, *_constraints(info.annotation)):
        if isinstance(m, kind):
            return getattr(m, name)
    return None


def _allowed_text(info) -> str:
    """What a missing value should be: the field's own ``json_schema_extra={"missing": ...}``
    text, else from its type."""
    extra = info.json_schema_extra or {}
    if "missing" in extra:
        return extra["missing"]
    tp = _strip(info.annotation)
    if typing.get_origin(tp) is Literal:
        return "allowed: " + ", ".join(typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        items = typing.get_args(tp)
        if Ellipsis in items or not all(t is float for t in items):
            return "a list is required"
        return f"a list of {len(items)} numbers is required"
    if tp is float:
        return "a number is required"
    if tp is int:
        return "an integer is required"
    if isinstance(tp, tuple) or (isinstance(tp, type) and issubclass(tp, BaseModel)):
        return "a table is required"
    return "a value is required"


def _limits(value, info, kind: str, bound) -> str:
    """A number out of ``bound`` (the one it broke): the field's whole range where it has both ends."""
    op = {"greater_than": ">", "greater_than_equal": ">=", "less_than_equal": "<="}[kind]
    gt, ge, le = (_bound(info, annotated_types.Gt, "gt"), _bound(info, annotated_types.Ge, "ge"),
                  _bound(info, annotated_types.Le, "le"))
    why = (info.json_schema_extra or {}).get("why")
    why = f" ({why})" if why and op == "<=" else ""
    if le is not None and (gt is not None or ge is not None):
        return f"{fmt(value)} must be " + (f"> {fmt(gt)} and <= {fmt(le)}" if gt is not None else
                                           f"in {fmt(ge)} .. {fmt(le)}") + why
    return f"{fmt(value)} must be {op} {fmt(bound)}{why}"


def _choice(value, allowed) -> str:
    close = difflib.get_close_matches(value, allowed, n=1, cutoff=0.6) if isinstance(value, str) else []
    return f"{fmt(value)} is not allowed" + (f" (did you mean {close[0]!r}?)" if close else "") + \
        f"; allowed: {', '.join(allowed)}"


def _field_text(err: dict, info, cursor) -> tuple[tuple, str]:
    """pydantic's error inside a field, in words: (key path to add, text)."""
    kind, value, ctx = err["type"], err.get("input"), err.get("ctx") or {}
    if kind == "lightfall_integer":
        ge, le = _bound(info, annotated_types.Ge, "ge"), _bound(info, annotated_types.Le, "le")
        allowed = f" in {ge} .. {le}" if ge is not None and le is not None else f" >= {ge}" if ge is not None else ""
        return (), f"{ctx['value']} is not an integer; an integer{allowed} is required"
    if kind in ("greater_than", "greater_than_equal", "less_than_equal"):
        return (), _limits(value, info, kind, next(iter(ctx.values())))
    if kind == "literal_error":
        return (), _choice(value, typing.get_args(_strip(info.annotation)))
    if kind == "union_tag_invalid" and _is_union(cursor):
        tag = _tag_field(cursor)
        return (tag,), _choice(value.get(tag) if isinstance(value, dict) else ctx.get("tag"), list(_tags(cursor)))
    if kind == "too_short":
        return (), f"{fmt(value)} has {ctx.get('actual_length')} items; at least {ctx.get('min_length')} are required"
    if kind in ("list_type", "tuple_type"):
        return (), f"{fmt(value)} is not a list; a list [...] is required"
    if kind == "bool_type":
        return (), f"{fmt(value)} is not allowed; allowed: true, false"
    return (), f"{fmt(value)}: {err['msg']}"


def _said(message: str, loc, value, **ctx) -> dict:
    """A worded problem at ``loc`` (pydantic's InitErrorDetails)."""
    return {"type": PydanticCustomError("lightfall", "{message}", {"message": message, "at": None, **ctx}),
            "loc": tuple(loc), "input": value}


def _in_field(err: dict, name: str, info) -> dict:
    """An error raised inside the field ``name`` (``err``'s key path starts there): pydantic's
    own in words from the field's type and bounds; one a table below worded loses the tag
    pydantic puts in the path of a union member, and an unknown key that another member of the
    union takes says so."""
    loc, cursor, union = [], _strip(info.annotation), None
    parts = list(err["loc"])
    while parts:
        part = parts[0]
        if isinstance(part, int) and typing.get_origin(cursor) in (list, tuple):
            cursor = _strip(typing.get_args(cursor)[0])
        elif typing.get_origin(cursor) is dict:
            cursor = _strip(typing.get_args(cursor)[1])
        elif _is_union(cursor) and part in _tags(cursor):
            union, cursor = cursor, _tags(cursor)[part]
            parts.pop(0)
            continue
        else:
            break
        loc.append(parts.pop(0))
    ctx = err.get("ctx") or {}
    if err["type"] != "lightfall":
        extra, text = _field_text(err, info, cursor)
        return _said(text, (*loc, *parts, *extra), err.get("input"))
    if union is not None and parts == [ctx.get("unknown")] and any(parts[0] in _fields(m) for m in union):
        holder, tag = _fields(cursor), _tag_field(union)
        users = [m for m in union if parts[0] in _fields(m)]  # the kinds that take the key
        wants = [k for k in holder if not all(k in _fields(m) for m in users)]
        kind = typing.get_args(holder[tag].annotation)[0]
        give = f"give {' or '.join(wants)}" if wants else f"a {kind} takes only {', '.join(holder)}"
        return _said(f"not used by {info.alias or name} {tag} {kind!r}; {give}", (*loc, *parts), err.get("input"),
                     unknown=parts[0])
    return {"type": PydanticCustomError("lightfall", "{message}", ctx), "loc": (*loc, *parts), "input": err.get("input")}


def _in_table(err: dict, model) -> dict:
    """An error of the table ``model``: its missing and unknown keys in words (unknown keys with
    a "did you mean" from its own keys), a default's problem under the key the user writes."""
    loc, value = list(err["loc"]), err.get("input")
    fields = {**getattr(model, "__pydantic_fields__", {}), **_fields(model)}  # by name and by alias
    if loc and loc[0] in fields:
        info = fields[loc[0]]
        loc[0] = info.alias or loc[0]
        if len(loc) > 1 or err["type"] not in ("missing", "extra_forbidden", "unexpected_keyword_argument"):
            inner = _in_field({**err, "loc": loc[1:]}, loc[0], info)
            return {**inner, "loc": (loc[0], *inner["loc"])}
    if err["type"] == "lightfall":
        return {"type": PydanticCustomError("lightfall", "{message}", err["ctx"]), "loc": tuple(loc), "input": value}
    if err["type"] in ("extra_forbidden", "unexpected_keyword_argument") and len(loc) == 1:
        close = difflib.get_close_matches(str(loc[0]), list(_fields(model)), n=1, cutoff=0.6)
        text = f"unknown key; did you mean {close[0]!r}?" if close else f"unknown key; allowed: {', '.join(_fields(model))}"
        return _said(text, loc, value, unknown=str(loc[0]))
    if err["type"] == "missing" and len(loc) == 1:
        return _said(f"missing; {_allowed_text(fields[loc[0]])}", loc, value)
    if err["type"] in ("model_type", "dataclass_type") and not loc:
        return _said(f"{fmt(value)} is not a table; a table {{...}} of keys is required", loc, value)
    return _said(f"{fmt(value)}: {err['msg']}", loc, value)


def _table_problems(cls, data, handler):
    """The table's problems in words (:func:`_in_table`), its unknown keys first."""
    try:
        return handler(data)
    except ValidationError as e:
        errors = sorted(e.errors(), key=lambda err: err["type"] not in ("extra_forbidden", "unexpected_keyword_argument"))
        raise ValidationError.from_exception_data(cls.__name__, [_in_table(err, cls) for err in errors]) from None


class Config(BaseModel):
    """Base of every configuration table: unknown keys are errors; every problem is worded
    where it arises (one line naming the key, the value and what is allowed)."""

    model_config = ConfigDict(extra="forbid")

    _table_problems = model_validator(mode="wrap")(classmethod(_table_problems))


def problems(error: ValidationError, root, source: str = "", overridden=(), prefix: str = "") -> list[str]:
    """One line per problem of ``error`` (raised validating ``root``, a Config model or a
    config_dataclass): ``<source>: <prefix><key path>: <message>``; ``overridden`` key paths
    (a set, or a dict naming how each was given) are marked."""
    lines = []
    for err in error.errors():
        ctx = err.get("ctx") or {}
        if ctx.get("lines"):
            lines += [f"{source}: {line}" if source else line for line in ctx["lines"]]
            continue
        path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]).lstrip(".")
        path = ".".join(p for p in (path, ctx.get("at")) if p)
        where = prefix + path if path else prefix.rstrip(".")
        text = ctx.get("message", err["msg"])
        if len(err["loc"]) > 1 and ctx.get("unknown") in _fields(root):
            text = (f"unknown key; {ctx['unknown']!r} is a top-level key: in TOML every key after a [{err['loc'][0]}] "
                    "header belongs to that table, so write it before the first [table] header (or as its own [table])")
        note = f" (given as {overridden[where] if isinstance(overridden, dict) else 'an override'})" if where in overridden else ""
        lines.append(": ".join(p for p in (source, where) if p) + f": {text}{note}")
    return lines
